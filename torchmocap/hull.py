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

    The voxel is **kept** iff no camera says background **and** at least ``min_views`` cameras say
    foreground. Unknown views neither carve nor vote, so a subject near the edge of the volume, seen
    by only some cameras, is kept as long as ``min_views`` of them see it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Sequence

import torch
from kornia.geometry.calibration import distort_points

from .cameras import CameraRig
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
                  min_views: int) -> tuple[torch.Tensor, CameraRig, torch.Tensor]:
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
    return masks, rig, camera_valid


# ---------------------------------------------------------------------------------------- projection
class _Tables(NamedTuple):
    """Per-axis partial camera coordinates, camera-last for fast row gathers.

    ``cam(i, j, k) = (ax[i] + ay[j]) + az[k]``, each (3, C); the translation is folded into ``az``.
    """

    ax: torch.Tensor  # (X, 3, C)
    ay: torch.Tensor  # (Y, 3, C)
    az: torch.Tensor  # (Z, 3, C)


def _tables(grid: VoxelGrid, rig: CameraRig) -> _Tables:
    xs, ys, zs = grid.axis_centers(rig.dtype, rig.device)
    Rt = rig.R.permute(1, 2, 0)  # (3 rows, 3 cols, C)
    ax = xs[:, None, None] * Rt[:, 0]
    ay = ys[:, None, None] * Rt[:, 1]
    az = zs[:, None, None] * Rt[:, 2] + rig.t.T
    return _Tables(ax.contiguous(), ay.contiguous(), az.contiguous())


def _distorted(rig: CameraRig) -> bool:
    return bool((rig.dist != 0).any())


def _pixels(xc: torch.Tensor, yc: torch.Tensor, zc: torch.Tensor, rig: CameraRig,
            distorted: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera coordinates (N, C) each -> distorted pixels u, v (N, C), as :meth:`CameraRig.project`.

    Elementwise only, so a point gets bitwise the same pixel whatever batch it is projected in.
    ``distorted`` (default: any coefficient of ``rig`` is non-zero) selects the distortion step; pass
    the whole rig's flag when ``rig`` holds a subset of its cameras, so they take the same path.
    """
    x = xc / zc  # depth <= 0 gives garbage (or inf / nan) that _nearest marks out of view
    y = yc / zc
    K = rig.K
    u = K[:, 0, 0] * x + K[:, 0, 1] * y + K[:, 0, 2]
    v = K[:, 1, 1] * y + K[:, 1, 2]
    if _distorted(rig) if distorted is None else distorted:
        uv = distort_points(torch.stack([u.T, v.T], -1), K, rig.dist)  # (C, N, 2)
        u, v = uv[..., 0].T, uv[..., 1].T
    return u, v


def _nearest(u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor, rig: CameraRig, W: int,
             index_dtype: torch.dtype = torch.long):
    """Nearest pixel of each centre as a flat index ``v * W + u`` (N, C) of ``index_dtype`` (0 where
    out of view), and whether the centre is in view of each camera (N, C) bool.

    In view: depth > 0 and ``floor(u + 0.5)``, ``floor(v + 0.5)`` inside the camera's own size
    (NaN and inf compare false).
    """
    uf = torch.floor(u + 0.5)
    vf = torch.floor(v + 0.5)
    wmax = (rig.sizes[:, 0] - 1).to(u.dtype)
    hmax = (rig.sizes[:, 1] - 1).to(u.dtype)
    inview = (depth > 0) & (uf >= 0) & (uf <= wmax) & (vf >= 0) & (vf <= hmax)
    if u.dtype == torch.float64 or W * int(rig.sizes[:, 1].max()) < 2 ** 24:  # v * W + u exact in float
        pix = torch.where(inview, vf * W + uf, 0.0).to(index_dtype)
    else:
        pix = torch.where(inview, vf, 0.0).long() * W + torch.where(inview, uf, 0.0).long()
    return pix, inview


def _rule(fg: torch.Tensor, seen: torch.Tensor, min_views: int) -> torch.Tensor:
    """The keep rule on (..., N, C) foreground / seen flags (``fg`` implies ``seen``) -> (..., N).

    No camera says background iff as many cameras see the centre as call it foreground.
    """
    n_fg = fg.view(torch.uint8).sum(-1, dtype=torch.int32)
    n_seen = seen.view(torch.uint8).sum(-1, dtype=torch.int32)
    return (n_seen == n_fg) & (n_fg >= min_views)


def _centre_verdict(tab: _Tables, ijk: torch.Tensor, pc: torch.Tensor, pb: torch.Tensor, flat: torch.Tensor,
                    rig: CameraRig, camera_valid: torch.Tensor, W: int, min_views: int) -> torch.Tensor:
    """Keep flags (P,) of the voxel centres ``ijk[pc]`` in frames ``pb``: the finest-level test.

    The same computation as :func:`carve_dense`, done once per distinct voxel ``ijk`` (N, 3);
    ``pc``, ``pb`` (P,) are the (voxel, frame) pairs to decide; ``flat`` is the masks as
    (B * C * H * W,) bool.
    """
    cam = (tab.ax.index_select(0, ijk[:, 0]) + tab.ay.index_select(0, ijk[:, 1])) + tab.az.index_select(0, ijk[:, 2])
    u, v = _pixels(cam[:, 0], cam[:, 1], cam[:, 2], rig)
    B, C = camera_valid.shape
    HW = flat.numel() // (B * C)
    idt = torch.int32 if flat.numel() < 2 ** 31 else torch.long
    pix, inview = _nearest(u, v, cam[:, 2], rig, W, idt)  # (N, C)
    if B > 1:  # with one frame the pairs are exactly the cells, in order
        pix, inview = pix.index_select(0, pc), inview.index_select(0, pc)
    seen = inview & camera_valid.index_select(0, pb)  # (P, C)
    off = (pb.to(idt).unsqueeze(1) * C + torch.arange(C, device=ijk.device, dtype=idt)) * HW
    fg = flat.index_select(0, (pix + off).view(-1)).view(pix.shape) & seen
    return _rule(fg, seen, min_views)


class _OneCam(NamedTuple):
    """The intrinsics of one camera of a rig, shaped as a one-camera rig for :func:`_pixels`."""

    K: torch.Tensor  # (1, 3, 3)
    dist: torch.Tensor  # (1, n)
    sizes: torch.Tensor  # (1, 2)


def _children_verdict(tab: _Tables, pijk: torch.Tensor, pb: torch.Tensor, need: torch.Tensor, n_fg: torch.Tensor,
                      flat: torch.Tensor, rig: CameraRig, camera_valid: torch.Tensor, W: int, min_views: int,
                      dims: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The finest-level test of the (up to) 8 voxels of mixed 2-cells, only against undecided cameras.

    ``pijk`` (P, 3) are the 2-cells of the (cell, frame) pairs, ``pb`` (P,) their frames, ``need``
    (P, C) bool the cameras whose verdict on the cell is not known; every other camera is known to
    say foreground for every voxel of the cell (``n_fg`` (P,) of them) or to be unknown. The needed
    (voxel, camera) entries are projected camera by camera with the same elementwise code as
    :func:`carve_dense`, so they get bitwise the same pixels.

    Returns:
        the voxels (8 P, 3) (child ``k`` of pair ``p`` at ``8 p + k``), their frames (8 P,) and keep
        flags (8 P,) bool (False for a child outside the grid).
    """
    B, C = camera_valid.shape
    dev = pijk.device
    HW = flat.numel() // (B * C)
    idt = torch.int32 if flat.numel() < 2 ** 31 else torch.long
    distorted = _distorted(rig)
    child = (pijk.unsqueeze(1) * 2 + torch.tensor(_CHILD, device=dev)).reshape(-1, 3)  # (8 P, 3)
    inside = (child < dims).all(-1)
    cb = pb.repeat_interleave(8)
    clamped = torch.minimum(child, dims - 1)  # the gathers of children outside the grid stay in range
    gi, gj, gk = (clamped[:, a].contiguous() for a in range(3))
    n_fg = n_fg.to(torch.int32).repeat_interleave(8)
    n_bg = torch.zeros_like(n_fg)
    cam_c, par = need.T.contiguous().nonzero(as_tuple=True)  # (parent pair, camera) entries by camera
    per_cam = torch.bincount(cam_c, minlength=C).tolist()
    ax, ay, az = (t.permute(2, 0, 1).contiguous() for t in tab)  # camera-major (C, n, 3)
    ar8 = torch.arange(8, device=dev)
    start = 0
    for c in range(C):
        m = per_cam[c]
        if m == 0:
            continue
        e = (par[start:start + m].unsqueeze(1) * 8 + ar8).reshape(-1)  # child pairs (8 m,)
        start += m
        cam = (ax[c].index_select(0, gi.index_select(0, e)) + ay[c].index_select(0, gj.index_select(0, e))) \
            + az[c].index_select(0, gk.index_select(0, e))  # (8 m, 3)
        one = _OneCam(rig.K[c:c + 1], rig.dist[c:c + 1], rig.sizes[c:c + 1])
        u, v = _pixels(cam[:, 0:1], cam[:, 1:2], cam[:, 2:3], one, distorted)
        pix, inview = _nearest(u, v, cam[:, 2:3], one, W, idt)  # (8 m, 1)
        f = cb.index_select(0, e)
        seen = inview[:, 0] & camera_valid[:, c].index_select(0, f)
        fg = flat.index_select(0, (f.to(idt) * C + c) * HW + pix[:, 0]) & seen
        n_fg.index_add_(0, e, fg.to(torch.int32))
        n_bg.index_add_(0, e, (seen & ~fg).to(torch.int32))
    return child, cb, inside & (n_bg == 0) & (n_fg >= min_views)


# ---------------------------------------------------------------------------------------- dense carve
def carve_dense(masks: torch.Tensor, rig: CameraRig, grid: VoxelGrid, min_views: int = 2,
                camera_valid: torch.Tensor | None = None, chunk_voxels: int = 1 << 17,
                frame_ids: Sequence[int] | None = None) -> VoxelGrid:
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

    Returns:
        a copy of ``grid`` with ``occupancy`` (B, X, Y, Z), ``valid`` (B,) and ``warnings``.
    """
    masks, rig, camera_valid = _check_inputs(masks, rig, camera_valid, min_views)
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
        occ[:, i0:i1] = _rule(fg, seen, min_views).reshape(B, i1 - i0, Y, Z)
    return _finish(grid, occ, camera_valid, rig, frame_ids=frame_ids)


def carve_reference(masks: torch.Tensor, rig: CameraRig, grid: VoxelGrid, min_views: int = 2,
                    camera_valid: torch.Tensor | None = None) -> torch.Tensor:
    """The same rule as :func:`carve_dense` written as a plain per-frame, per-camera loop.

    Uses :meth:`CameraRig.project` and :meth:`CameraRig.in_view` directly. It is the test reference
    and the benchmark baseline, not for production (slow and memory-hungry on large grids).

    Args:
        masks: (B, C, H, W) bool silhouettes, padded to the largest camera.
        rig: the C cameras.
        grid: the voxel grid.
        min_views: see the module rule.
        camera_valid: (B, C) bool, False where a camera has no data for a frame.

    Returns:
        occupancy (B, X, Y, Z) bool.
    """
    masks, rig, camera_valid = _check_inputs(masks, rig, camera_valid, min_views)
    B, C, H, W = masks.shape
    pts = grid.centers(rig.dtype, rig.device).reshape(-1, 3)
    out = []
    for b in range(B):
        bg = torch.zeros(pts.shape[0], dtype=torch.bool, device=pts.device)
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
            bg |= seen & ~f
            nfg += (seen & f).long()
        out.append((~bg & (nfg >= min_views)).reshape(grid.shape))
    return torch.stack(out)


# ---------------------------------------------------------------------------------------- coarse to fine
def _default_levels(grid: VoxelGrid, coarse_cells: int = 16) -> int:
    n = max(grid.shape)
    return max(1, math.ceil(math.log2(n / coarse_cells)) + 1) if n > coarse_cells else 1


def _sat(masks: torch.Tensor) -> torch.Tensor:
    """Summed-area tables (B * C * (H+1) * (W+1),) int32 of (B, C, H, W) bool masks.

    ``S[y, x]`` is the number of foreground pixels in rows < y and columns < x (OpenCV's layout);
    computed by ``cv2.integral`` on the CPU and by two cumulative sums elsewhere.
    """
    B, C, H, W = masks.shape
    if masks.device.type == "cpu":
        import cv2
        import numpy as np

        m = masks.reshape(B * C, H, W).contiguous().numpy().view(np.uint8)
        s = np.empty((B * C, H + 1, W + 1), dtype=np.int32)
        for i in range(B * C):
            s[i] = cv2.integral(m[i], sdepth=cv2.CV_32S)
        return torch.from_numpy(s).reshape(-1)
    s = torch.zeros(B * C, H + 1, W + 1, dtype=torch.int32, device=masks.device)
    s[:, 1:, 1:] = masks.reshape(B * C, H, W).to(torch.int32).cumsum(-1, dtype=torch.int32).cumsum(-2, dtype=torch.int32)
    return s.reshape(-1)


def _distortion_bounds(rig: CameraRig, guard: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per camera: whether the distortion is regular over the guard region, and its curvature bound.

    Returns ``ok`` (C,) bool: the Jacobian determinant of the pinhole-to-distorted pixel map is
    positive over the guard region (the image enlarged by ``guard`` of its size on each side), so
    the extremes of the distorted coordinates over any pinhole rectangle inside it lie on the
    rectangle's boundary (an interior extreme needs a singular Jacobian); and ``kappa`` (C,), 1.5
    times the largest Frobenius norm of the Hessians of u_d and v_d (pixels^-1) there. Both are
    evaluated in float64 on a 65 x 65 lattice with finite differences.
    """
    r = rig.to(dtype=torch.float64)
    C = len(r)
    n = 65
    w = r.sizes[:, 0].to(torch.float64)
    h = r.sizes[:, 1].to(torch.float64)
    s = torch.linspace(0, 1, n, dtype=torch.float64, device=r.device)
    gu = (-guard * w)[:, None] + s[None] * ((1 + 2 * guard) * w)[:, None]  # (C, n)
    gv = (-guard * h)[:, None] + s[None] * ((1 + 2 * guard) * h)[:, None]
    U = gu[:, :, None].expand(C, n, n).reshape(C, -1)
    V = gv[:, None, :].expand(C, n, n).reshape(C, -1)
    e = 2.0

    def d(du, dv):
        return distort_points(torch.stack([U + du, V + dv], -1), r.K, r.dist)

    d0 = d(0, 0)
    up, um, vp, vm = d(e, 0), d(-e, 0), d(0, e), d(0, -e)
    ju = (up - um) / (2 * e)
    jv = (vp - vm) / (2 * e)
    det = ju[..., 0] * jv[..., 1] - ju[..., 1] * jv[..., 0]
    huu = (up - 2 * d0 + um) / e ** 2
    hvv = (vp - 2 * d0 + vm) / e ** 2
    huv = (d(e, e) - d(e, -e) - d(-e, e) + d(-e, -e)) / (4 * e ** 2)
    fro = (huu ** 2 + hvv ** 2 + 2 * huv ** 2).sqrt()  # (C, n*n, 2): per output coordinate
    kappa = 1.5 * fro.amax(dim=(-1, -2))
    return (det > 0.05).all(-1), kappa.to(rig.dtype)


_CHILD = [[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]


def _zeros_bool(shape: tuple[int, ...], device: torch.device) -> torch.Tensor:
    """A zero bool tensor. On the CPU it comes from ``calloc`` (via numpy), whose large blocks are
    zero pages mapped on first touch: a sparse hull never pays for clearing the whole grid."""
    if device.type == "cpu":
        import numpy as np

        return torch.from_numpy(np.zeros(shape, dtype=np.bool_))
    return torch.zeros(shape, dtype=torch.bool, device=device)


def carve_coarse_to_fine(masks: torch.Tensor, rig: CameraRig, grid: VoxelGrid, levels: int | None = None,
                         min_views: int = 2, camera_valid: torch.Tensor | None = None,
                         distortion_margin_px: float = 0.25, distortion_guard: float = 0.25,
                         frame_ids: Sequence[int] | None = None) -> VoxelGrid:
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
      over the guard region, see :func:`_distortion_bounds`); ``D`` is chosen so that this pad is
      ``distortion_margin_px`` (at most 64 samples per edge; the pad grows if that is not enough).
      Rectangles leaving the guard region leave the camera undetermined. The masks are **not**
      undistorted.

    Every centre's nearest pixel then lies in the integer range ``floor(rect + 0.5)``; a summed-area
    table gives the foreground count of that range clipped to the image in O(1). Per camera the cell
    is *all background* (range inside the image, no foreground), *all foreground* (inside, all
    foreground), *possibly background* / *possibly foreground* (the clipped range has a background /
    foreground pixel) or all unknown (outside the image, behind, or no data). The cell is **empty** if
    some camera is all background or fewer than ``min_views`` cameras are possibly foreground;
    **full** if no camera is possibly background and at least ``min_views`` are all foreground;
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

    Returns:
        a copy of ``grid`` with ``occupancy`` (B, X, Y, Z) bool, ``valid`` (B,) and ``warnings``.
    """
    masks, rig, camera_valid = _check_inputs(masks, rig, camera_valid, min_views)
    B, C, H, W = masks.shape
    X, Y, Z = grid.shape
    dev = masks.device
    L = _default_levels(grid) if levels is None else int(levels)
    if L < 1:
        raise ConfigError(f"levels must be >= 1, got {levels}")
    tab = _tables(grid, rig)
    flat = masks.reshape(-1)
    sat = _sat(masks).to(dev)
    W1 = W + 1
    dims = torch.tensor([X, Y, Z], device=dev)
    wmax = (rig.sizes[:, 0] - 1).to(torch.int32)  # (C,)
    hmax = (rig.sizes[:, 1] - 1).to(torch.int32)
    zero_c = torch.zeros_like(hmax)
    cam_ar = torch.arange(C, device=dev)
    absR = rig.R.abs()
    K = rig.K
    fx, sk, ppx, fy, ppy = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2]
    distorted = _distorted(rig)
    eps = 0.05 if rig.dtype == torch.float32 else 1e-6
    warnings: list[str] = []
    if distorted:
        cam_dist = (rig.dist != 0).any(-1)  # (C,)
        jac_ok, kappa = _distortion_bounds(rig, distortion_guard)
        jac_ok = jac_ok | ~cam_dist
        kmax = float(kappa[cam_dist].max())
        for c in torch.nonzero(~jac_ok).flatten().tolist():
            warnings.append(f"camera {rig.names[c]!r}: distortion folds over within the guard region; "
                            "its coarse footprints are undetermined (slower, still exact)")
        gw = distortion_guard * rig.sizes[:, 0].to(rig.dtype)
        gh = distortion_guard * rig.sizes[:, 1].to(rig.dtype)

    occ = _zeros_bool((B, X, Y, Z), dev)
    occ_flat = occ.view(-1)
    count = torch.zeros(B, dtype=torch.long, device=dev)
    touch = torch.zeros(B, 6, dtype=torch.long, device=dev)  # kept voxels on each face of the volume

    def fill(b, ijk, s):  # mark all finest voxels of the cells ijk (N, 3) of side s in frames b (N,) as kept
        if b.numel() == 0:
            return
        lo = ijk * s  # (N, 3)
        hi = torch.minimum(lo + s, dims) - 1
        count.index_add_(0, b, (hi - lo + 1).prod(1))
        touch.index_add_(0, b, torch.stack([lo == 0, hi == dims - 1], -1).reshape(-1, 6).long())
        if s == 1:
            occ_flat[((b * X + lo[:, 0]) * Y + lo[:, 1]) * Z + lo[:, 2]] = True
            return
        o = torch.arange(s, device=dev)
        gi, gj, gk = lo[:, 0:1] + o, lo[:, 1:2] + o, lo[:, 2:3] + o
        ok = (gi[:, :, None, None] < X) & (gj[:, None, :, None] < Y) & (gk[:, None, None, :] < Z)
        lin = ((b[:, None, None, None] * X + gi[:, :, None, None]) * Y + gj[:, None, :, None]) * Z + gk[:, None, None, :]
        occ_flat[lin[ok]] = True

    # A level holds its distinct cells ``ijk`` (N, 3) and the (cell, frame) pairs still undecided,
    # ``pc`` (P,) cell index and ``pb`` (P,) frame: the geometry (projections, pixel ranges) is
    # computed once per cell, the mask lookups once per pair.
    s0 = 2 ** (L - 1)
    nc = [(n + s0 - 1) // s0 for n in (X, Y, Z)]
    ijk = torch.stack(torch.meshgrid(*[torch.arange(n, device=dev) for n in nc], indexing="ij"), -1).reshape(-1, 3)
    N0 = ijk.shape[0]
    pc = torch.arange(N0, device=dev).repeat(B)
    pb = torch.arange(B, device=dev).repeat_interleave(N0)
    child_off = torch.tensor(_CHILD, device=dev)
    idx_dtype = torch.int32 if sat.numel() < 2 ** 31 else torch.long
    frame_off = ((torch.arange(B, device=dev).unsqueeze(1) * C + cam_ar) * ((H + 1) * W1)).to(idx_dtype)  # (B, C)
    all_valid = bool(camera_valid.all())
    for level in range(L):
        s = 2 ** (L - 1 - level)
        if pc.numel() == 0:
            break
        if s == 1:
            keep = _centre_verdict(tab, ijk, pc, pb, flat, rig, camera_valid, W, min_views)  # a one-level carve
            fill(pb[keep], ijk.index_select(0, pc[keep]), 1)
            break
        # the box spanned by the cell's finest centres: camera coordinates of its middle and its exact
        # half-extents along the camera axes (rho = |R| @ half), summed from per-axis tables (N, 6, C)
        tx, ty, tz = _level_tables(tab, absR, grid, s)
        box = (tx.index_select(0, ijk[:, 0]) + ty.index_select(0, ijk[:, 1])) + tz.index_select(0, ijk[:, 2])
        mid, rho = box[:, :3], box[:, 3:]
        mx, my, mz = mid[:, 0], mid[:, 1], mid[:, 2]
        rx, ry, rz = rho[:, 0], rho[:, 1], rho[:, 2]
        zlo = mz - rz
        front = zlo > 0  # (N, C): every centre of the cell in front of the camera
        behind = (mz + rz) <= 0  # every centre behind it
        zs = torch.where(front, mz, 1.0)
        den = zs * torch.where(front, zlo, 1.0)
        dx = (zs * rx + mx.abs() * rz) / den
        dy = (zs * ry + my.abs() * rz) / den
        xn = mx / zs
        yn = my / zs
        pu = fx * xn + sk * yn + ppx
        pv = fy * yn + ppy
        du = fx.abs() * dx + sk.abs() * dy
        dv = fy.abs() * dy
        umin, umax = pu - du, pu + du
        vmin, vmax = pv - dv, pv + dv
        determined = front
        if distorted:
            inguard = ((umin >= -gw) & (umax <= wmax + 1 + gw) & (vmin >= -gh) & (vmax <= hmax + 1 + gh)
                       & jac_ok) | ~cam_dist
            determined = front & inguard
            ext = torch.maximum(umax - umin, vmax - vmin)[determined]
            ext = float(ext.max()) if ext.numel() else 1.0
            step = math.sqrt(8 * distortion_margin_px / max(kmax, 1e-12))
            n_edge = int(min(64, max(2, math.ceil(ext / step) + 1)))
            used = ext / (n_edge - 1)
            margin = torch.where(cam_dist, torch.clamp(kappa * used ** 2 / 8, min=distortion_margin_px) + eps,
                                 torch.full_like(kappa, eps))
            tt = torch.linspace(0, 1, n_edge, dtype=rig.dtype, device=dev)
            big = 1e6
            uu, UU = umin.clamp(-big, big).T.unsqueeze(-1), umax.clamp(-big, big).T.unsqueeze(-1)  # (C, N, 1)
            vv, VV = vmin.clamp(-big, big).T.unsqueeze(-1), vmax.clamp(-big, big).T.unsqueeze(-1)
            eu = uu + tt * (UU - uu)
            ev = vv + tt * (VV - vv)
            bu = torch.cat([eu, eu, uu.expand_as(ev), UU.expand_as(ev)], -1)  # (C, N, 4 n_edge)
            bv = torch.cat([vv.expand_as(eu), VV.expand_as(eu), ev, ev], -1)
            Nc = bu.shape[1]
            d = distort_points(torch.stack([bu, bv], -1).reshape(C, -1, 2), K, rig.dist).reshape(C, Nc, -1, 2)
            umin = (d[..., 0].amin(-1).T - margin)
            umax = (d[..., 0].amax(-1).T + margin)
            vmin = (d[..., 1].amin(-1).T - margin)
            vmax = (d[..., 1].amax(-1).T + margin)
            rect = torch.stack([umin, umax, vmin, vmax]).add_(0.5)
        else:  # the rounding margin folded into the nearest-pixel shift
            rect = torch.stack([umin, umax, vmin, vmax]).add_(torch.tensor([0.5 - eps, 0.5 + eps, 0.5 - eps, 0.5 + eps],
                                                                           dtype=umin.dtype, device=dev)[:, None, None])
        lim = 1e7
        iu0, iu1, iv0, iv1 = rect.clamp_(-lim, lim).floor_().int()  # |values| <= 1e7: exact in int32
        full_in = (iu0 >= 0) & (iu1 <= wmax) & (iv0 >= 0) & (iv1 <= hmax)
        out = (iu1 < 0) | (iu0 > wmax) | (iv1 < 0) | (iv0 > hmax)
        cu0, cu1 = torch.clamp(iu0, zero_c, wmax), torch.clamp(iu1, zero_c, wmax)
        cv0, cv1 = torch.clamp(iv0, zero_c, hmax), torch.clamp(iv1, zero_c, hmax)
        r0 = cv0 * W1
        r1 = (cv1 + 1) * W1
        corners = torch.stack([r1 + cu1 + 1, r0 + cu1 + 1, r1 + cu0, r0 + cu0]).to(idx_dtype)  # (4, N, C)
        area = (cu1 - cu0 + 1) * (cv1 - cv0 + 1)  # (N, C)
        # per-cell flags packed in one tensor, gathered per pair: 0 determined & in view, 1 undetermined,
        # 2 range fully inside the image
        flags = torch.stack([determined & ~out, ~determined & ~behind, full_in], 0)  # (3, N, C)
        if B > 1:  # with one frame the pairs are exactly the cells, in order
            corners = corners.index_select(1, pc)
            area = area.index_select(0, pc)
            flags = flags.index_select(1, pc)
        idx = corners + frame_off.index_select(0, pb)  # (4, P, C)
        sv = sat.index_select(0, idx.view(-1)).view(idx.shape)
        cnt = (sv[0] - sv[1] - sv[2]) + sv[3]  # (P, C) foreground pixels in the range (int32)
        if all_valid:
            det_in, undet = flags[0], flags[1]
        else:
            cvp = camera_valid.index_select(0, pb)  # (P, C)
            det_in = flags[0] & cvp
            undet = flags[1] & cvp
        inside_all = det_in & flags[2]
        any_fg = cnt > 0
        any_bg = cnt < area
        all_bg = inside_all & ~any_fg
        all_fg = inside_all & ~any_bg
        poss_bg = (det_in & any_bg) | undet
        poss_fg = (det_in & any_fg) | undet
        empty = all_bg.any(-1) | (poss_fg.view(torch.uint8).sum(-1, dtype=torch.int32) < min_views)  # (P,)
        full = ~poss_bg.any(-1) & (all_fg.view(torch.uint8).sum(-1, dtype=torch.int32) >= min_views) & ~empty
        if bool(full.any()):
            fill(pb[full], ijk.index_select(0, pc[full]), s)
        mixed = ~(empty | full)
        if s == 2:  # a camera all foreground or all unknown on the cell is so for each of its voxels
            need = ((det_in & ~all_fg) | undet)[mixed]
            n_fg = all_fg.view(torch.uint8).sum(-1, dtype=torch.int32)[mixed]
            child, cb, keep = _children_verdict(tab, ijk.index_select(0, pc[mixed]), pb[mixed], need, n_fg, flat,
                                                rig, camera_valid, W, min_views, dims)
            fill(cb[keep], child[keep], 1)
            break
        pc, pb = pc[mixed], pb[mixed]
        # distinct parents of the mixed pairs, renumbered without sorting
        mark = torch.zeros(ijk.shape[0], dtype=torch.bool, device=dev)
        mark[pc] = True
        parents = mark.nonzero().squeeze(1)
        renum = torch.cumsum(mark, 0) - 1
        child = (ijk.index_select(0, parents).unsqueeze(1) * 2 + child_off).reshape(-1, 3)  # (8 n_par, 3)
        inside = ((child * (s // 2)) < dims).all(-1)
        newid = torch.cumsum(inside, 0) - 1
        ijk = child[inside]
        cpair = (renum.index_select(0, pc).unsqueeze(1) * 8 + torch.arange(8, device=dev)).reshape(-1)
        ok = inside.index_select(0, cpair)
        pc = newid.index_select(0, cpair)[ok]
        pb = pb.repeat_interleave(8)[ok]
    return _finish(grid, occ, camera_valid, rig, warnings, valid=count > 0, faces=touch > 0, frame_ids=frame_ids)


def _level_tables(tab: _Tables, absR: torch.Tensor, grid: VoxelGrid, s: int):
    """Per-axis tables (n_cells, 6, C) for cells of side s: middle camera coords (3) and half-extents (3)."""
    out = []
    for a, t in enumerate((tab.ax, tab.ay, tab.az)):
        n = grid.shape[a]
        lo = torch.arange(0, n, s, device=t.device)
        hi = torch.clamp(lo + s, max=n) - 1
        mid = 0.5 * (t[lo] + t[hi])  # (n_cells, 3, C)
        half = (hi - lo).to(t.dtype) * (0.5 * grid.voxel_size)  # (n_cells,)
        rho = half[:, None, None] * absR[:, :, a].T  # (n_cells, 3, C)
        out.append(torch.cat([mid, rho], 1).contiguous())
    return out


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
