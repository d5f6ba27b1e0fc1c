"""Voxel visual hulls: dense and coarse-to-fine carving, surface points, volume and height.

Convention:
    - World frame Z up, metres, floor at z = 0. Voxel ``(i, j, k)`` of a :class:`VoxelGrid` has its
      centre at ``bounds_min + (index + 0.5) * voxel_size`` and spans ``voxel_size`` on each axis.
    - Masks are ``(B, C, H, W)`` bool (non-zero = foreground), camera-major in the rig's order, padded
      to the largest camera (``H = max height``, ``W = max width``); camera ``c`` only uses the top-left
      ``rig.sizes[c]`` = ``(width, height)`` area.
    - A voxel centre is looked up at its **nearest pixel**: ``(floor(u + 0.5), floor(v + 0.5))`` of its
      distorted projection (:meth:`CameraRig.project`'s model).

The carving rule (dense and coarse-to-fine, identical at the finest level):
    For voxel centre p and camera c of frame b, the camera's verdict is

    - *unknown* if p is behind the camera (depth <= 0), its nearest pixel lies outside the camera's
      ``sizes[c]`` image, or ``camera_valid[b, c]`` is False (no data for that camera in that frame);
    - *foreground* if the mask is set at the nearest pixel, *background* otherwise.

    The voxel is **kept** iff at most ``max_background`` cameras say background (default 0: none)
    **and** at least ``min_views`` cameras say foreground. Unknown views neither carve nor vote, so a
    subject near the edge of the volume, seen by only some cameras, is kept as long as ``min_views``
    of them see it. ``max_background = 1`` is the k-of-n carve (k = n - 1): a hole in one camera's
    mask no longer carves the body away in every camera, at the price of the phantom volume that
    n - 1 cameras leave (docs/hull.md has the measurements).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Sequence

import torch

from .cameras import CameraRig
from .carve import _carve_levels, _default_levels, _Kept, _nearest, _pixels, _rule, _setup, _tables
from .errors import ConfigError, ShapeError

__all__ = [
    "VoxelGrid",
    "carve_dense",
    "carve_coarse_to_fine",
    "carve_reference",
    "pad_masks",
    "surface_points",
    "SurfacePoints",
    "hull_stats",
    "HullStats",
    "hull_mesh",
    "camera_vetoes",
]


# ---------------------------------------------------------------------------------------- grid
@dataclass
class VoxelGrid:
    """An axis-aligned voxel grid in the world frame, optionally holding carved occupancies.

    Attributes:
        bounds_min: the (x, y, z) of the grid's lower corner, metres.
        voxel_size: the voxel edge length, metres.
        shape: (X, Y, Z) voxels per axis.
        occupancy: (B, X, Y, Z) bool once carved, else None.
        valid: (B,) bool once carved: False for a frame whose hull is empty (missing frame).
        warnings: human-readable notes from the carve (empty frames, cameras without data, a hull
            touching the volume's faces).
    """

    bounds_min: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int]
    occupancy: torch.Tensor | None = None
    valid: torch.Tensor | None = None
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.bounds_min = tuple(float(v) for v in self.bounds_min)
        self.voxel_size = float(self.voxel_size)
        self.shape = tuple(int(s) for s in self.shape)
        if len(self.bounds_min) != 3 or len(self.shape) != 3:
            raise ConfigError(f"VoxelGrid: bounds_min and shape need 3 entries, got {self.bounds_min}, {self.shape}")
        if not (self.voxel_size > 0 and math.isfinite(self.voxel_size)):
            raise ConfigError(f"VoxelGrid: voxel_size must be a positive number of metres, got {self.voxel_size}")
        if min(self.shape) < 1:
            raise ConfigError(f"VoxelGrid: shape must be positive on every axis, got {self.shape}")
        if self.occupancy is not None and tuple(self.occupancy.shape[1:]) != self.shape:
            raise ShapeError(f"VoxelGrid: occupancy must be (B, {', '.join(map(str, self.shape))}), "
                             f"got {tuple(self.occupancy.shape)}")

    @classmethod
    def from_bounds(cls, bounds_min: Sequence[float], bounds_max: Sequence[float], voxel_size: float) -> "VoxelGrid":
        """A grid covering the box ``[bounds_min, bounds_max]`` (rounded up to whole voxels).

        Example: ``VoxelGrid.from_bounds((-1.25, -1.25, 0), (1.25, 1.25, 2.2), 0.01)`` has shape
        (250, 250, 220).
        """
        lo = [float(v) for v in bounds_min]
        hi = [float(v) for v in bounds_max]
        if len(lo) != 3 or len(hi) != 3:
            raise ConfigError(f"VoxelGrid.from_bounds: bounds need 3 values each, got {lo} and {hi}")
        if any(h <= l for l, h in zip(lo, hi)):
            raise ConfigError(f"VoxelGrid.from_bounds: bounds_max {hi} must exceed bounds_min {lo} on every axis")
        if not voxel_size > 0:
            raise ConfigError(f"VoxelGrid.from_bounds: voxel_size must be positive, got {voxel_size}")
        shape = tuple(max(1, math.ceil((h - l) / voxel_size - 1e-6)) for l, h in zip(lo, hi))
        return cls(tuple(lo), voxel_size, shape)

    @property
    def bounds_max(self) -> tuple[float, float, float]:
        """Upper corner of the grid, ``bounds_min + shape * voxel_size``."""
        return tuple(l + s * self.voxel_size for l, s in zip(self.bounds_min, self.shape))

    @property
    def num_voxels(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def voxel_volume(self) -> float:
        return self.voxel_size ** 3

    def axis_centers(self, dtype: torch.dtype | None = None, device=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Voxel-centre coordinates along each axis: (X,), (Y,), (Z,)."""
        dtype = dtype or torch.get_default_dtype()
        return tuple(
            lo + (torch.arange(n, device=device).to(dtype) + 0.5) * self.voxel_size
            for lo, n in zip(self.bounds_min, self.shape)
        )

    def centers(self, dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
        """All voxel centres, (X, Y, Z, 3). Dense: use on small grids only."""
        xs, ys, zs = self.axis_centers(dtype, device)
        return torch.stack(torch.meshgrid(xs, ys, zs, indexing="ij"), -1)

    def with_occupancy(self, occupancy: torch.Tensor, valid: torch.Tensor | None = None,
                       warnings: list[str] | None = None) -> "VoxelGrid":
        """A copy of this grid holding ``occupancy`` (B, X, Y, Z) bool."""
        if valid is None:
            valid = occupancy.flatten(1).any(1)
        return replace(self, occupancy=occupancy, valid=valid, warnings=list(warnings or []))


# ---------------------------------------------------------------------------------------- input checks
def pad_masks(masks: Sequence[torch.Tensor], rig: CameraRig) -> torch.Tensor:
    """Stack per-camera masks of different sizes into one padded (B, C, H, W) bool tensor.

    Args:
        masks: C tensors, camera ``c`` of shape (B, h_c, w_c) or (h_c, w_c), with
            ``(w_c, h_c) = rig.sizes[c]``.
        rig: the cameras.

    Returns:
        (B, C, H, W) bool with H, W the largest camera height and width, zero-padded.

    Raises:
        ShapeError: naming the camera whose mask does not match its calibrated size.
    """
    if len(masks) != len(rig):
        raise ShapeError(f"pad_masks: got {len(masks)} masks for the {len(rig)} cameras {rig.names}")
    W = int(rig.sizes[:, 0].max())
    H = int(rig.sizes[:, 1].max())
    ms = [m if m.dim() == 3 else m.unsqueeze(0) for m in masks]
    B = ms[0].shape[0]
    out = torch.zeros(B, len(rig), H, W, dtype=torch.bool, device=ms[0].device)
    for c, m in enumerate(ms):
        w, h = int(rig.sizes[c, 0]), int(rig.sizes[c, 1])
        if m.dim() != 3 or tuple(m.shape[-2:]) != (h, w) or m.shape[0] != B:
            raise ShapeError(
                f"pad_masks: camera {rig.names[c]!r}: expected a mask ({B}, {h}, {w}) (frames, height, width) "
                f"from its calibrated size {w}x{h}, got {tuple(m.shape)}"
            )
        out[:, c, :h, :w] = m != 0
    return out


def _check_inputs(masks: torch.Tensor, rig: CameraRig, camera_valid: torch.Tensor | None,
                  min_views: int, max_background: int = 0) -> tuple[torch.Tensor, CameraRig, torch.Tensor]:
    if not isinstance(masks, torch.Tensor):
        raise ShapeError(f"masks: expected a (B, C, H, W) tensor, got {type(masks).__name__}; "
                         "use pad_masks() for per-camera masks of different sizes")
    if masks.dim() == 3:
        masks = masks.unsqueeze(0)
    C = len(rig)
    if masks.dim() != 4 or masks.shape[1] != C:
        raise ShapeError(f"masks: expected (B, C={C}, H, W) for cameras {rig.names}, got {tuple(masks.shape)}")
    B, _, H, W = masks.shape
    Wmax, Hmax = int(rig.sizes[:, 0].max()), int(rig.sizes[:, 1].max())
    if (H, W) != (Hmax, Wmax):
        bad = [f"{n!r} is {int(rig.sizes[c, 0])}x{int(rig.sizes[c, 1])}" for c, n in enumerate(rig.names)
               if int(rig.sizes[c, 0]) > W or int(rig.sizes[c, 1]) > H]
        which = ("; camera " + ", ".join(bad)) if bad else f"; the largest camera is {Wmax}x{Hmax}"
        raise ShapeError(
            f"masks: the images are {W}x{H} (width x height) but must be padded to the largest camera size "
            f"{Wmax}x{Hmax}{which}"
        )
    if masks.dtype != torch.bool:
        masks = masks != 0
    if rig.device != masks.device:
        rig = rig.to(device=masks.device)
    if rig.dtype not in (torch.float32, torch.float64):
        rig = rig.to(dtype=torch.float32)
    if camera_valid is None:
        camera_valid = torch.ones(B, C, dtype=torch.bool, device=masks.device)
    else:
        camera_valid = torch.as_tensor(camera_valid, device=masks.device)
        if tuple(camera_valid.shape) != (B, C):
            raise ShapeError(f"camera_valid: expected ({B}, {C}) (frames, cameras), got {tuple(camera_valid.shape)}")
        camera_valid = camera_valid.to(torch.bool)
    if isinstance(min_views, bool) or not isinstance(min_views, int) or min_views < 1:
        raise ConfigError(f"min_views must be an integer >= 1, got {min_views!r}")
    if isinstance(max_background, bool) or not isinstance(max_background, int) or max_background < 0:
        raise ConfigError(f"max_background must be an integer >= 0, got {max_background!r}")
    return masks, rig, camera_valid


# ---------------------------------------------------------------------------------------- dense carve
def carve_dense(masks: torch.Tensor, rig: CameraRig, grid: VoxelGrid, min_views: int = 2,
                camera_valid: torch.Tensor | None = None, chunk_voxels: int = 1 << 17,
                frame_ids: Sequence[int] | None = None, max_background: int = 0) -> VoxelGrid:
    """Carve every voxel of ``grid`` against every camera (batched over frames).

    Args:
        masks: (B, C, H, W) bool silhouettes (or (C, H, W) for one frame), padded to the largest camera.
        rig: the C cameras (its dtype sets the projection precision).
        grid: the voxel grid (its occupancy, if any, is ignored).
        min_views: the fewest cameras that must see a kept voxel as foreground (see the module rule).
        camera_valid: (B, C) bool, False where a camera has no data for a frame (treated as unknown).
        chunk_voxels: voxels projected at once (memory about ``chunk_voxels * C * (60 + 2 B)`` bytes).
        frame_ids: B numbers naming the frames in the warnings (e.g. the capture's frame indices);
            default 0 .. B-1.
        max_background: the most cameras that may call a kept voxel background (see the module rule).

    Returns:
        a copy of ``grid`` with ``occupancy`` (B, X, Y, Z), ``valid`` (B,) and ``warnings``.
    """
    masks, rig, camera_valid = _check_inputs(masks, rig, camera_valid, min_views, max_background)
    B, C, H, W = masks.shape
    X, Y, Z = grid.shape
    tab = _tables(grid, rig)
    flat = masks.reshape(B, C * H * W)
    occ = torch.zeros(B, X, Y, Z, dtype=torch.bool, device=masks.device)
    nx = max(1, chunk_voxels // (Y * Z))
    cv = camera_valid.unsqueeze(1)  # (B, 1, C)
    coff = torch.arange(C, device=masks.device) * (H * W)
    for i0 in range(0, X, nx):
        i1 = min(X, i0 + nx)
        cam = (tab.ax[i0:i1, None, None] + tab.ay[None, :, None]) + tab.az[None, None, :]
        cam = cam.reshape(-1, 3, C)
        u, v = _pixels(cam[:, 0], cam[:, 1], cam[:, 2], rig)
        pix, inview = _nearest(u, v, cam[:, 2], rig, W)
        pix = pix + coff  # (n, C)
        n = pix.shape[0]
        seen = inview.unsqueeze(0) & cv  # (B, n, C)
        fg = flat.index_select(1, pix.view(-1)).view(B, n, C) & seen
        occ[:, i0:i1] = _rule(fg, seen, min_views, max_background).reshape(B, i1 - i0, Y, Z)
    return _finish(grid, occ, camera_valid, rig, frame_ids=frame_ids)


def carve_reference(masks: torch.Tensor, rig: CameraRig, grid: VoxelGrid, min_views: int = 2,
                    camera_valid: torch.Tensor | None = None, max_background: int = 0) -> torch.Tensor:
    """The same rule as :func:`carve_dense` written as a plain per-frame, per-camera loop.

    Uses :meth:`CameraRig.project` and :meth:`CameraRig.in_view` directly. It is the test reference
    and the benchmark baseline, not for production (slow and memory-hungry on large grids).

    Args:
        masks: (B, C, H, W) bool silhouettes, padded to the largest camera.
        rig: the C cameras.
        grid: the voxel grid.
        min_views: see the module rule.
        camera_valid: (B, C) bool, False where a camera has no data for a frame.
        max_background: see the module rule.

    Returns:
        occupancy (B, X, Y, Z) bool.
    """
    masks, rig, camera_valid = _check_inputs(masks, rig, camera_valid, min_views, max_background)
    B, C, H, W = masks.shape
    pts = grid.centers(rig.dtype, rig.device).reshape(-1, 3)
    out = []
    for b in range(B):
        nbg = torch.zeros(pts.shape[0], dtype=torch.long, device=pts.device)
        nfg = torch.zeros(pts.shape[0], dtype=torch.long, device=pts.device)
        for c in range(C):
            if not bool(camera_valid[b, c]):
                continue
            one = rig.select([c])
            uv, z = one.project(pts)
            seen = one.in_view(uv, z)[0]
            ui = torch.floor(uv[0, :, 0] + 0.5).long().clamp(0, W - 1)
            vi = torch.floor(uv[0, :, 1] + 0.5).long().clamp(0, H - 1)
            f = masks[b, c][vi, ui]
            nbg += (seen & ~f).long()
            nfg += (seen & f).long()
        out.append(((nbg <= max_background) & (nfg >= min_views)).reshape(grid.shape))
    return torch.stack(out)


# ---------------------------------------------------------------------------------------- coarse to fine
def carve_coarse_to_fine(masks: torch.Tensor, rig: CameraRig, grid: VoxelGrid, levels: int | None = None,
                         min_views: int = 2, camera_valid: torch.Tensor | None = None,
                         distortion_margin_px: float = 0.25, distortion_guard: float = 0.25,
                         frame_ids: Sequence[int] | None = None, max_background: int = 0) -> VoxelGrid:
    """Carve coarse to fine with summed-area tables; equal voxel for voxel to :func:`carve_dense`.

    Level ``l`` (0 = coarsest) has cells of ``s = 2**(levels-1-l)`` finest voxels per side (cells at
    the far faces are clipped to the grid). A cell is tested on the box spanned by the **finest voxel
    centres** it contains (not its faces), for each camera:

    - the box's camera-frame extent is exact: middle ``m`` and half-extents ``rho = |R| @ half``;
      if ``m_z + rho_z <= 0`` every centre is behind the camera (*unknown*); if ``m_z - rho_z <= 0``
      the box straddles the camera plane and the camera is *undetermined* for the cell;
    - otherwise every centre's pinhole pixel lies in the rectangle ``m_uv ± d_uv`` with
      ``|Δ(x/z)| <= (m_z rho_x + |m_x| rho_z) / (m_z (m_z - rho_z))`` (and likewise for y), a rigorous
      bound for every point of the box, padded by a rounding margin (0.05 px in float32, 1e-6 px in
      float64);
    - with distortion (any non-zero coefficient) that pinhole rectangle is exact, and the distortion's
      image of it has its extremes on its boundary where the distortion's Jacobian determinant is
      positive (checked once per camera over the guard region: the image enlarged by
      ``distortion_guard`` of its size on each side); the boundary is sampled with a step ``D``,
      distorted, and the bounding box is padded by ``kappa * D**2 / 8``, which bounds how far the
      distorted boundary bulges between samples (``kappa`` bounds the Hessian of the distortion
      over the guard region, see :func:`torchmocap.carve._distortion_bounds`); ``D`` is chosen so
      that this pad is ``distortion_margin_px`` (at most 64 samples per edge; the pad grows if that is
      not enough).
      Rectangles leaving the guard region leave the camera undetermined. The masks are **not**
      undistorted.

    Every centre's nearest pixel then lies in the integer range ``floor(rect + 0.5)``; a summed-area
    table gives the foreground count of that range clipped to the image in O(1). Per camera the cell
    is *all background* (range inside the image, no foreground), *all foreground* (inside, all
    foreground), *possibly background* / *possibly foreground* (the clipped range has a background /
    foreground pixel) or all unknown (outside the image, behind, or no data). The cell is **empty** if
    more than ``max_background`` cameras are all background or fewer than ``min_views`` cameras are
    possibly foreground; **full** if at most ``max_background`` cameras are possibly background and
    at least ``min_views`` are all foreground;
    otherwise **mixed** and split into its (up to) 8 children. Both verdicts hold for every finest
    centre of the cell under the module's rule, so the result equals the dense carve. At the finest
    level (s = 1) the centre is tested exactly as :func:`carve_dense` tests it (the same elementwise
    projection code, hence the same floating-point pixels), against only the cameras whose verdict
    the parent 2-cell left open (a camera all foreground or all unknown on the cell says the same
    for each of its voxels).

    Args:
        masks: (B, C, H, W) bool silhouettes (or (C, H, W)), padded to the largest camera.
        rig: the C cameras.
        grid: the voxel grid.
        levels: number of levels; default makes the coarsest grid about 16 cells per side.
        min_views: see the module rule.
        camera_valid: (B, C) bool, False where a camera has no data for a frame.
        distortion_margin_px: target pad of the distorted footprint (sets the sampling step), pixels.
        distortion_guard: the guard region's border, as a fraction of the image size.
        frame_ids: B numbers naming the frames in the warnings; default 0 .. B-1.
        max_background: see the module rule.

    Returns:
        a copy of ``grid`` with ``occupancy`` (B, X, Y, Z) bool, ``valid`` (B,) and ``warnings``.
    """
    masks, rig, camera_valid = _check_inputs(masks, rig, camera_valid, min_views, max_background)
    L = _default_levels(grid) if levels is None else int(levels)
    if L < 1:
        raise ConfigError(f"levels must be >= 1, got {levels}")
    st = _setup(masks, rig, grid, camera_valid, min_views, distortion_margin_px, distortion_guard, max_background)
    kept = _Kept(masks.shape[0], grid.shape, masks.device)
    _carve_levels(st, kept, L)
    return _finish(grid, kept.occ, camera_valid, rig, st.warnings, valid=kept.count > 0, faces=kept.touch > 0,
                   frame_ids=frame_ids)


# ---------------------------------------------------------------------------------------- vetoes
def camera_vetoes(carved: VoxelGrid, masks: torch.Tensor, rig: CameraRig, camera_valid: torch.Tensor | None = None,
                  chunk: int = 1 << 18) -> tuple[torch.Tensor, torch.Tensor]:
    """Which kept voxels of a (k-of-n) carve each camera calls background.

    Each kept voxel centre is looked up in every camera exactly as the carve looks it up (the same
    projection code, nearest pixel), so the voxels no camera vetoes are exactly the strict carve
    (``max_background=0``) of the same masks.

    Args:
        carved: a carved :class:`VoxelGrid` (e.g. ``max_background=1``).
        masks: its (B, C, H, W) bool masks.
        rig: the C cameras.
        camera_valid: (B, C) bool, False where a camera has no data.
        chunk: voxels projected at once.

    Returns:
        ``vetoes`` (B, C) long, the kept voxels each camera calls background per frame, and
        ``strict`` (B, X, Y, Z) bool, the kept voxels no camera calls background.
    """
    occ, grid = _occ_of(carved, None)
    masks, rig, camera_valid = _check_inputs(masks, rig, camera_valid, 1)
    B, C, H, W = masks.shape
    tab = _tables(grid, rig)
    idx = occ.nonzero()  # (N, 4): frame, i, j, k
    vetoes = torch.zeros(B, C, dtype=torch.long, device=occ.device)
    strict = occ.clone()
    flat = masks.reshape(-1)
    cam_ar = torch.arange(C, device=occ.device)
    for s0 in range(0, idx.shape[0], chunk):
        e = idx[s0:s0 + chunk]
        cam = (tab.ax.index_select(0, e[:, 1]) + tab.ay.index_select(0, e[:, 2])) + tab.az.index_select(0, e[:, 3])
        u, v = _pixels(cam[:, 0], cam[:, 1], cam[:, 2], rig)
        pix, inview = _nearest(u, v, cam[:, 2], rig, W)  # (n, C)
        seen = inview & camera_valid.index_select(0, e[:, 0])
        off = (e[:, 0:1] * C + cam_ar) * (H * W)
        bg = seen & ~flat.index_select(0, (pix + off).view(-1)).view(pix.shape)
        vetoes.index_put_((e[:, 0:1].expand_as(bg)[bg], cam_ar.expand_as(bg)[bg]),
                          torch.ones(int(bg.sum()), dtype=torch.long, device=occ.device), accumulate=True)
        hit = bg.any(1)
        h = e[hit]
        strict[h[:, 0], h[:, 1], h[:, 2], h[:, 3]] = False
    return vetoes, strict


# ---------------------------------------------------------------------------------------- finishing
_FACES = ["-x", "+x", "-y", "+y", "-z (floor)", "+z"]


def _finish(grid: VoxelGrid, occ: torch.Tensor, camera_valid: torch.Tensor, rig: CameraRig,
            warnings: list[str] | None = None, valid: torch.Tensor | None = None,
            faces: torch.Tensor | None = None, frame_ids: Sequence[int] | None = None) -> VoxelGrid:
    warnings = list(warnings or [])
    ids = list(range(occ.shape[0])) if frame_ids is None else [int(i) for i in frame_ids]
    if len(ids) != occ.shape[0]:
        raise ShapeError(f"frame_ids: expected {occ.shape[0]} frame ids for the batch, got {len(ids)}")
    if valid is None:
        valid = occ.flatten(1).any(1)
    if faces is None:
        faces = torch.stack([occ[:, 0].flatten(1).any(1), occ[:, -1].flatten(1).any(1),
                             occ[:, :, 0].flatten(1).any(1), occ[:, :, -1].flatten(1).any(1),
                             occ[:, :, :, 0].flatten(1).any(1), occ[:, :, :, -1].flatten(1).any(1)], 1)
    faces = faces.cpu()
    cv = camera_valid.cpu()
    val = valid.cpu()
    for f in range(occ.shape[0]):
        missing = [rig.names[c] for c in range(len(rig)) if not bool(cv[f, c])]
        if missing:
            warnings.append(f"frame {ids[f]}: no data from camera(s) {missing}; treated as unknown")
        if not bool(val[f]):
            warnings.append(f"frame {ids[f]}: empty hull (no voxel kept); frame marked missing")
            continue
        touch = [_FACES[i] for i in range(6) if bool(faces[f, i]) and i != 4]
        if touch:
            warnings.append(f"frame {ids[f]}: the hull touches the volume's {', '.join(touch)} face(s); "
                            "the subject may be cut off")
    return grid.with_occupancy(occ, valid, warnings)


def _occ_of(grid_or_occ, grid: VoxelGrid | None) -> tuple[torch.Tensor, VoxelGrid]:
    if grid is not None and not isinstance(grid, VoxelGrid):
        raise ShapeError(f"the second argument must be the VoxelGrid of a bare occupancy, got {grid!r} "
                         "(to pick a frame, pass frame=...)")
    if isinstance(grid_or_occ, VoxelGrid):
        if grid is not None:
            raise ShapeError("a carved VoxelGrid carries its own grid; pass no second grid")
        if grid_or_occ.occupancy is None:
            raise ShapeError("the VoxelGrid has no occupancy yet; carve it first")
        return grid_or_occ.occupancy, grid_or_occ
    if grid is None:
        raise ShapeError("pass a carved VoxelGrid, or an occupancy tensor together with its grid")
    occ = grid_or_occ
    if occ.dim() == 3:
        occ = occ.unsqueeze(0)
    if occ.dim() != 4 or tuple(occ.shape[1:]) != grid.shape:
        raise ShapeError(f"occupancy: expected (B, {', '.join(map(str, grid.shape))}), got {tuple(occ.shape)}")
    return occ.to(torch.bool), grid


def _crop_union(occ: torch.Tensor) -> tuple[torch.Tensor | None, tuple[int, int, int]]:
    """The occupancy (B, X, Y, Z) cropped to the bounding box of all frames' kept voxels, and the
    crop's offset (i0, j0, k0); None for an all-empty batch. Reductions are done as uint8 maxima."""
    u8 = occ.view(torch.uint8)
    xy = u8.amax(-1).amax(0)  # (X, Y)
    xs = xy.amax(1).nonzero()
    if xs.numel() == 0:
        return None, (0, 0, 0)
    ys = xy.amax(0).nonzero()
    x0, x1, y0, y1 = int(xs[0]), int(xs[-1]) + 1, int(ys[0]), int(ys[-1]) + 1
    c = occ[:, x0:x1, y0:y1]
    zs = c.reshape(-1, c.shape[-1]).view(torch.uint8).amax(0).nonzero()
    z0, z1 = int(zs[0]), int(zs[-1]) + 1
    return c[..., z0:z1], (x0, y0, z0)


# ---------------------------------------------------------------------------------------- surface points
class SurfacePoints(NamedTuple):
    """Boundary voxels of each frame's hull, padded (PyTorch3D style).

    Attributes:
        points: (B, N, 3) voxel centres, zero beyond ``lengths``.
        normals: (B, N, 3) outward unit normals, zero beyond ``lengths``.
        lengths: (B,) number of valid points per frame.
    """

    points: torch.Tensor
    normals: torch.Tensor
    lengths: torch.Tensor


def surface_points(grid_or_occ: VoxelGrid | torch.Tensor, grid: VoxelGrid | None = None,
                   normal_radius: int = 2, max_points: int | None = None,
                   dtype: torch.dtype | None = None) -> SurfacePoints:
    """Boundary voxels (occupied with an empty 6-neighbour; outside the grid counts as empty).

    Normals are the negated gradient of the occupancy box-smoothed over a (2r+1)^3 cube, i.e.
    ``n ∝ -Σ_o o · occ(p + o)`` over offsets ``o`` with ``|o|_∞ <= r``, normalised; where that sum
    vanishes (thin or symmetric spots) the sum of the empty 6-neighbour directions is used, and
    +z as a last resort, so no normal is NaN.

    Args:
        grid_or_occ: a carved :class:`VoxelGrid`, or an occupancy (B, X, Y, Z) / (X, Y, Z) with ``grid``.
        grid: the grid of a bare occupancy tensor.
        normal_radius: r above.
        max_points: keep at most this many points per frame, evenly spaced in voxel order.
        dtype: floating dtype of the result (default torch's default dtype).

    Returns:
        :class:`SurfacePoints` with points/normals (B, N, 3) and lengths (B,).
    """
    occ, grid = _occ_of(grid_or_occ, grid)
    dtype = dtype or torch.get_default_dtype()
    B = occ.shape[0]
    dev = occ.device
    occ, offset = _crop_union(occ)
    if occ is None:
        empty = torch.zeros(B, 0, 3, dtype=dtype, device=dev)
        return SurfacePoints(empty, empty.clone(), torch.zeros(B, dtype=torch.long, device=dev))
    _, X, Y, Z = occ.shape
    r = int(normal_radius)
    p = max(r, 1)
    pad = torch.nn.functional.pad(occ.to(torch.uint8), (p, p, p, p, p, p))  # (B, X+2p, Y+2p, Z+2p)
    c = pad[:, p:-p, p:-p, p:-p]
    interior = (pad[:, p - 1:-p - 1, p:-p, p:-p] & pad[:, p + 1:X + p + 1, p:-p, p:-p]
                & pad[:, p:-p, p - 1:-p - 1, p:-p] & pad[:, p:-p, p + 1:Y + p + 1, p:-p]
                & pad[:, p:-p, p:-p, p - 1:-p - 1] & pad[:, p:-p, p:-p, p + 1:Z + p + 1])
    boundary = (c & (1 - interior)).bool()
    idx = boundary.nonzero()  # (K, 4) sorted by frame
    fb = idx[:, 0]
    lengths = torch.bincount(fb, minlength=B)
    if max_points is not None and int(lengths.max()) > max_points:
        starts = torch.cumsum(lengths, 0) - lengths
        keep = []
        for f in range(B):
            n = int(lengths[f])
            m = min(n, max_points)
            if m:
                keep.append(starts[f] + torch.linspace(0, n - 1, m, device=dev).round().long())
        idx = idx[torch.cat(keep)] if keep else idx[:0]
        fb = idx[:, 0]
        lengths = torch.bincount(fb, minlength=B)
    dims = (X + 2 * p, Y + 2 * p, Z + 2 * p)
    padf = pad.reshape(-1)
    base = ((idx[:, 0] * dims[0] + idx[:, 1] + p) * dims[1] + idx[:, 2] + p) * dims[2] + idx[:, 3] + p
    grad = torch.zeros(idx.shape[0], 3, dtype=dtype, device=dev)
    rng = range(-r, r + 1)
    for di in rng:
        for dj in rng:
            for dk in rng:
                if di == dj == dk == 0:
                    continue
                val = padf[base + (di * dims[1] + dj) * dims[2] + dk].to(dtype)
                grad += val.unsqueeze(1) * torch.tensor([di, dj, dk], dtype=dtype, device=dev)
    six = torch.zeros_like(grad)
    for a, (di, dj, dk) in enumerate([(1, 0, 0), (0, 1, 0), (0, 0, 1)]):
        plus = padf[base + (di * dims[1] + dj) * dims[2] + dk].to(dtype)
        minus = padf[base - ((di * dims[1] + dj) * dims[2] + dk)].to(dtype)
        six[:, a] = minus - plus  # empty side minus occupied side
    n = -grad
    weak = n.norm(dim=1) < 1e-6
    n = torch.where(weak.unsqueeze(1), six, n)
    weak = n.norm(dim=1) < 1e-6
    n = torch.where(weak.unsqueeze(1), torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=dev), n)
    n = torch.nn.functional.normalize(n, dim=1)
    lo = torch.tensor(grid.bounds_min, dtype=dtype, device=dev)
    ijk = idx[:, 1:] + torch.tensor(offset, device=dev)
    pts = lo + (ijk.to(dtype) + 0.5) * grid.voxel_size
    N = int(lengths.max()) if B else 0
    starts = torch.cumsum(lengths, 0) - lengths
    slot = torch.arange(idx.shape[0], device=dev) - starts[fb]
    P = torch.zeros(B, N, 3, dtype=dtype, device=dev)
    Nn = torch.zeros(B, N, 3, dtype=dtype, device=dev)
    P[fb, slot] = pts
    Nn[fb, slot] = n
    return SurfacePoints(P, Nn, lengths)


# ---------------------------------------------------------------------------------------- statistics
class HullStats(NamedTuple):
    """Per-frame hull measurements (zeros where ``valid`` is False; never NaN).

    Attributes:
        volume: (B,) m³ (voxel count times voxel volume).
        top: (B,) height of the hull's top face above the floor z = 0, metres.
        height: (B,) vertical extent, top minus bottom face, metres.
        center: (B, 3) centre of volume (mean of kept voxel centres), metres.
        bbox_min: (B, 3) lower corner of the kept voxels' faces, metres.
        bbox_max: (B, 3) upper corner of the kept voxels' faces, metres.
        voxels: (B,) number of kept voxels.
        valid: (B,) bool, False for an empty hull.
    """

    volume: torch.Tensor
    top: torch.Tensor
    height: torch.Tensor
    center: torch.Tensor
    bbox_min: torch.Tensor
    bbox_max: torch.Tensor
    voxels: torch.Tensor
    valid: torch.Tensor


def hull_stats(grid_or_occ: VoxelGrid | torch.Tensor, grid: VoxelGrid | None = None,
               dtype: torch.dtype | None = None) -> HullStats:
    """Volume, height, centre of volume and bounding box of each frame's hull.

    Args:
        grid_or_occ: a carved :class:`VoxelGrid`, or an occupancy (B, X, Y, Z) with ``grid``.
        grid: the grid of a bare occupancy tensor.
        dtype: floating dtype of the results (default torch's default dtype).

    Returns:
        :class:`HullStats`, every field with a leading B.
    """
    occ, grid = _occ_of(grid_or_occ, grid)
    dtype = dtype or torch.get_default_dtype()
    B = occ.shape[0]
    dev = occ.device
    vs = grid.voxel_size
    crop, offset = _crop_union(occ)
    if crop is None:
        zero3 = torch.zeros(B, 3, dtype=dtype, device=dev)
        count = torch.zeros(B, dtype=torch.long, device=dev)
        return HullStats(zero3[:, 0].clone(), zero3[:, 0].clone(), zero3[:, 0].clone(), zero3, zero3.clone(),
                         zero3.clone(), count, count > 0)
    # per-axis profiles of the cropped occupancy: voxel counts per slice (B, n_a)
    prof = [crop.sum(dim=red, dtype=torch.long) for red in ((2, 3), (1, 3), (1, 2))]
    count = prof[0].sum(1)
    valid = count > 0
    center, lo, hi = [], [], []
    for a in range(3):
        n = prof[a].shape[1]
        idx = torch.arange(n, device=dev) + offset[a]
        ctr = grid.bounds_min[a] + (idx.to(dtype) + 0.5) * vs  # slice centres (n,)
        center.append((prof[a].to(dtype) * ctr).sum(1) / count.clamp(min=1).to(dtype))
        has = prof[a] > 0
        first = torch.where(has, torch.arange(n, device=dev), n).amin(1).clamp(max=n - 1)
        last = torch.where(has, torch.arange(n, device=dev), -1).amax(1).clamp(min=0)
        lo.append(ctr[first] - 0.5 * vs)
        hi.append(ctr[last] + 0.5 * vs)
    vmask = valid.unsqueeze(1)
    center = torch.where(vmask, torch.stack(center, 1), 0.0)
    bmin = torch.where(vmask, torch.stack(lo, 1), 0.0)
    bmax = torch.where(vmask, torch.stack(hi, 1), 0.0)
    z = torch.zeros(B, dtype=dtype, device=dev)
    top = torch.where(valid, bmax[:, 2], z)
    height = torch.where(valid, bmax[:, 2] - bmin[:, 2], z)
    volume = count.to(dtype) * grid.voxel_volume
    return HullStats(volume, top, height, center, bmin, bmax, count, valid)


# ---------------------------------------------------------------------------------------- mesh
def hull_mesh(grid_or_occ: VoxelGrid | torch.Tensor, grid: VoxelGrid | None = None, frame: int = 0,
              smooth_sigma: float = 0.0):
    """A marching-cubes mesh of one frame's hull (for viewing and export).

    Args:
        grid_or_occ: a carved :class:`VoxelGrid`, or an occupancy (B, X, Y, Z) / (X, Y, Z) with ``grid``.
        grid: the grid of a bare occupancy tensor.
        frame: which frame.
        smooth_sigma: Gaussian smoothing of the occupancy before meshing, in voxels (0 = none).

    Returns:
        a ``trimesh.Trimesh`` in world metres with outward-facing triangles (empty for an empty hull).
    """
    import numpy as np
    import trimesh
    from skimage.measure import marching_cubes

    occ, grid = _occ_of(grid_or_occ, grid)
    if not 0 <= frame < occ.shape[0]:
        raise ShapeError(f"hull_mesh: frame {frame} out of range for {occ.shape[0]} frames")
    o = occ[frame]
    if not bool(o.any()):
        return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64))
    nz = o.nonzero()
    a = nz.amin(0).cpu().numpy()
    b = nz.amax(0).cpu().numpy() + 1
    vol = o[a[0]:b[0], a[1]:b[1], a[2]:b[2]].cpu().numpy().astype(np.float32)
    vol = np.pad(vol, 2)
    if smooth_sigma > 0:
        from scipy.ndimage import gaussian_filter

        vol = gaussian_filter(vol, smooth_sigma)
    verts, faces, _, _ = marching_cubes(vol, level=0.5, spacing=(grid.voxel_size,) * 3)
    origin = np.asarray(grid.bounds_min) + (a - 2 + 0.5) * grid.voxel_size
    mesh = trimesh.Trimesh(vertices=verts + origin, faces=faces, process=True)
    if mesh.is_volume and mesh.volume < 0:
        mesh.invert()
    elif mesh.volume < 0:
        mesh.invert()
    return mesh
