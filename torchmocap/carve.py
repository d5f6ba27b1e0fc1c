"""The voxel-carving kernels behind :mod:`torchmocap.hull`.

Private helpers of :func:`torchmocap.hull.carve_dense` and :func:`torchmocap.hull.carve_coarse_to_fine`
(the carving rule and the conventions are those of :mod:`torchmocap.hull`):

    - projection: per-axis camera-coordinate tables of a grid's voxel centres, the elementwise
      pinhole-plus-distortion pixel map, the nearest-pixel lookup and the keep rule;
    - the finest-level verdicts of voxel centres, against every camera or only the undecided ones;
    - the coarse-to-fine machinery: summed-area tables of the masks, the distortion's regularity and
      curvature bounds, per-level cell tables, pixel footprints of cells, the per-pair cell verdicts,
      the splitting of mixed cells and the accumulation of kept voxels.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import torch
from kornia.geometry.calibration import distort_points

from .cameras import CameraRig

if TYPE_CHECKING:
    from .hull import VoxelGrid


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


def _rule(fg: torch.Tensor, seen: torch.Tensor, min_views: int, max_background: int = 0) -> torch.Tensor:
    """The keep rule on (..., N, C) foreground / seen flags (``fg`` implies ``seen``) -> (..., N).

    At most ``max_background`` cameras say background iff the cameras that see the centre outnumber
    those that call it foreground by at most that many.
    """
    n_fg = fg.view(torch.uint8).sum(-1, dtype=torch.int32)
    n_seen = seen.view(torch.uint8).sum(-1, dtype=torch.int32)
    if max_background == 0:
        return (n_seen == n_fg) & (n_fg >= min_views)
    return (n_seen - n_fg <= max_background) & (n_fg >= min_views)


def _centre_verdict(tab: _Tables, ijk: torch.Tensor, pc: torch.Tensor, pb: torch.Tensor, flat: torch.Tensor,
                    rig: CameraRig, camera_valid: torch.Tensor, W: int, min_views: int,
                    max_background: int = 0) -> torch.Tensor:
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
    return _rule(fg, seen, min_views, max_background)


class _OneCam(NamedTuple):
    """The intrinsics of one camera of a rig, shaped as a one-camera rig for :func:`_pixels`."""

    K: torch.Tensor  # (1, 3, 3)
    dist: torch.Tensor  # (1, n)
    sizes: torch.Tensor  # (1, 2)


def _children_verdict(tab: _Tables, pijk: torch.Tensor, pb: torch.Tensor, need: torch.Tensor, n_fg: torch.Tensor,
                      flat: torch.Tensor, rig: CameraRig, camera_valid: torch.Tensor, W: int, min_views: int,
                      dims: torch.Tensor, max_background: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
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
    return child, cb, inside & (n_bg <= max_background) & (n_fg >= min_views)


# ---------------------------------------------------------------------------------------- summed-area tables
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

# ---------------------------------------------------------------------------------------- coarse to fine
@dataclass
class _Setup:
    """The per-carve constants of :func:`torchmocap.hull.carve_coarse_to_fine`, built by :func:`_setup`.

    Attributes:
        grid: the voxel grid (X, Y, Z).
        rig: the C cameras.
        camera_valid: (B, C) bool.
        min_views, max_background: see the module rule of :mod:`torchmocap.hull`.
        tab: the per-axis camera-coordinate tables of the grid's voxel centres.
        flat: the masks as (B * C * H * W,) bool.
        sat: the masks' summed-area tables (B * C * (H+1) * (W+1),) int32.
        W: the padded mask width; ``W1 = W + 1`` the summed-area tables' row length.
        dims: (3,) long, the grid shape as a tensor.
        absR: (C, 3, 3) the rotations' absolute values.
        wmax, hmax: (C,) int32, each camera's last pixel column and row.
        idx_dtype: int32 when every summed-area-table index fits, else long.
        frame_off: (B, C) ``idx_dtype``, offset of each frame and camera's table in ``sat``.
        all_valid: whether every camera has data in every frame.
        distorted: whether any distortion coefficient is non-zero.
        eps: the rounding margin of the pinhole footprint, pixels.
        margin_px, cam_dist, jac_ok, kappa, kmax, gw, gh: the distortion bounds (distorted rigs only):
            target pad (pixels), (C,) bool camera distorted, (C,) bool Jacobian regular over the guard
            region, (C,) curvature bound and its maximum over distorted cameras, (C,) guard borders
            (pixels) in width and height.
        warnings: notes for the result (cameras whose distortion folds over).
    """

    grid: VoxelGrid
    rig: CameraRig
    camera_valid: torch.Tensor
    min_views: int
    tab: _Tables
    flat: torch.Tensor
    sat: torch.Tensor
    W: int
    W1: int
    dims: torch.Tensor
    absR: torch.Tensor
    wmax: torch.Tensor
    hmax: torch.Tensor
    idx_dtype: torch.dtype
    frame_off: torch.Tensor
    all_valid: bool
    distorted: bool
    eps: float
    margin_px: float = 0.0
    cam_dist: torch.Tensor | None = None
    jac_ok: torch.Tensor | None = None
    kappa: torch.Tensor | None = None
    kmax: float = 0.0
    gw: torch.Tensor | None = None
    gh: torch.Tensor | None = None
    warnings: list[str] = field(default_factory=list)
    max_background: int = 0


def _setup(masks: torch.Tensor, rig: CameraRig, grid: VoxelGrid, camera_valid: torch.Tensor, min_views: int,
           distortion_margin_px: float, distortion_guard: float, max_background: int = 0) -> _Setup:
    """The camera, projection and summed-area tables of a coarse-to-fine carve of checked inputs.

    Args:
        masks: (B, C, H, W) bool silhouettes, padded to the largest camera.
        rig: the C cameras (float32 or float64, on the masks' device).
        grid: the voxel grid.
        camera_valid: (B, C) bool.
        min_views: see the module rule of :mod:`torchmocap.hull`.
        distortion_margin_px: target pad of the distorted footprint, pixels.
        distortion_guard: the guard region's border, as a fraction of the image size.
        max_background: see the module rule of :mod:`torchmocap.hull`.

    Returns:
        the carve's :class:`_Setup`.
    """
    B, C, H, W = masks.shape
    X, Y, Z = grid.shape
    dev = masks.device
    sat = _sat(masks).to(dev)
    idx_dtype = torch.int32 if sat.numel() < 2 ** 31 else torch.long
    cam_ar = torch.arange(C, device=dev)
    frame_off = ((torch.arange(B, device=dev).unsqueeze(1) * C + cam_ar) * ((H + 1) * (W + 1))).to(idx_dtype)  # (B, C)
    st = _Setup(grid, rig, camera_valid, min_views, _tables(grid, rig), masks.reshape(-1), sat, W, W + 1,
                torch.tensor([X, Y, Z], device=dev), rig.R.abs(), (rig.sizes[:, 0] - 1).to(torch.int32),
                (rig.sizes[:, 1] - 1).to(torch.int32), idx_dtype, frame_off, bool(camera_valid.all()),
                _distorted(rig), 0.05 if rig.dtype == torch.float32 else 1e-6, max_background=max_background)
    if st.distorted:
        st.margin_px = distortion_margin_px
        st.cam_dist = (rig.dist != 0).any(-1)  # (C,)
        jac_ok, st.kappa = _distortion_bounds(rig, distortion_guard)
        st.jac_ok = jac_ok | ~st.cam_dist
        st.kmax = float(st.kappa[st.cam_dist].max())
        for c in torch.nonzero(~st.jac_ok).flatten().tolist():
            st.warnings.append(f"camera {rig.names[c]!r}: distortion folds over within the guard region; "
                               "its coarse footprints are undetermined (slower, still exact)")
        st.gw = distortion_guard * rig.sizes[:, 0].to(rig.dtype)
        st.gh = distortion_guard * rig.sizes[:, 1].to(rig.dtype)
    return st


class _Kept:
    """The kept voxels of a carve as they are found: occupancy, per-frame counts and face contacts.

    Attributes:
        occ: (B, X, Y, Z) bool occupancy.
        count: (B,) long, kept voxels per frame.
        touch: (B, 6) long, kept voxels on each face of the volume (-x, +x, -y, +y, -z, +z).
    """

    def __init__(self, B: int, shape: tuple[int, int, int], device: torch.device) -> None:
        self.shape = shape
        self.occ = _zeros_bool((B, *shape), device)
        self.count = torch.zeros(B, dtype=torch.long, device=device)
        self.touch = torch.zeros(B, 6, dtype=torch.long, device=device)
        self.dims = torch.tensor(list(shape), device=device)

    def fill(self, b: torch.Tensor, ijk: torch.Tensor, s: int) -> None:
        """Mark all finest voxels of the cells ``ijk`` (N, 3) of side ``s`` in frames ``b`` (N,) as kept."""
        if b.numel() == 0:
            return
        X, Y, Z = self.shape
        dims = self.dims
        occ_flat = self.occ.view(-1)
        lo = ijk * s  # (N, 3)
        hi = torch.minimum(lo + s, dims) - 1
        self.count.index_add_(0, b, (hi - lo + 1).prod(1))
        self.touch.index_add_(0, b, torch.stack([lo == 0, hi == dims - 1], -1).reshape(-1, 6).long())
        if s == 1:
            occ_flat[((b * X + lo[:, 0]) * Y + lo[:, 1]) * Z + lo[:, 2]] = True
            return
        o = torch.arange(s, device=ijk.device)
        gi, gj, gk = lo[:, 0:1] + o, lo[:, 1:2] + o, lo[:, 2:3] + o
        ok = (gi[:, :, None, None] < X) & (gj[:, None, :, None] < Y) & (gk[:, None, None, :] < Z)
        lin = ((b[:, None, None, None] * X + gi[:, :, None, None]) * Y + gj[:, None, :, None]) * Z + gk[:, None, None, :]
        occ_flat[lin[ok]] = True


def _coarse_cells(grid: VoxelGrid, L: int, B: int, device: torch.device):
    """The cells of the coarsest of ``L`` levels and all their (cell, frame) pairs.

    Returns:
        ``ijk`` (N, 3) long cell indices, ``pc`` (B N,) the pairs' cells and ``pb`` (B N,) their frames.
    """
    s0 = 2 ** (L - 1)
    nc = [(n + s0 - 1) // s0 for n in grid.shape]
    ijk = torch.stack(torch.meshgrid(*[torch.arange(n, device=device) for n in nc], indexing="ij"), -1).reshape(-1, 3)
    N0 = ijk.shape[0]
    pc = torch.arange(N0, device=device).repeat(B)
    pb = torch.arange(B, device=device).repeat_interleave(N0)
    return ijk, pc, pb


def _carve_levels(st: _Setup, kept: _Kept, L: int) -> None:
    """Run the ``L`` levels of the coarse-to-fine carve, filling ``kept``.

    A level holds its distinct cells ``ijk`` (N, 3) and the (cell, frame) pairs still undecided,
    ``pc`` (P,) cell index and ``pb`` (P,) frame: the geometry (projections, pixel ranges) is
    computed once per cell, the mask lookups once per pair.
    """
    ijk, pc, pb = _coarse_cells(st.grid, L, st.camera_valid.shape[0], st.dims.device)
    for level in range(L):
        s = 2 ** (L - 1 - level)
        if pc.numel() == 0:
            break
        if s == 1:
            keep = _centre_verdict(st.tab, ijk, pc, pb, st.flat, st.rig, st.camera_valid, st.W,
                                   st.min_views, st.max_background)  # a one-level carve
            kept.fill(pb[keep], ijk.index_select(0, pc[keep]), 1)
            break
        determined, behind, rect = _footprints(st, ijk, s)
        det_in, undet, all_fg, empty, full = _cell_verdicts(st, determined, behind, rect, pc, pb)
        if bool(full.any()):
            kept.fill(pb[full], ijk.index_select(0, pc[full]), s)
        mixed = ~(empty | full)
        if s == 2:  # a camera all foreground or all unknown on the cell is so for each of its voxels;
            # an all-background camera stays needed (it is a veto only above max_background)
            need = ((det_in & ~all_fg) | undet)[mixed]
            n_fg = all_fg.view(torch.uint8).sum(-1, dtype=torch.int32)[mixed]
            child, cb, keep = _children_verdict(st.tab, ijk.index_select(0, pc[mixed]), pb[mixed], need, n_fg,
                                                st.flat, st.rig, st.camera_valid, st.W, st.min_views, st.dims,
                                                st.max_background)
            kept.fill(cb[keep], child[keep], 1)
            break
        ijk, pc, pb = _split_mixed(ijk, pc[mixed], pb[mixed], s, st.dims)


def _footprints(st: _Setup, ijk: torch.Tensor, s: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pixel footprints of the cells ``ijk`` (N, 3) of side ``s`` in every camera.

    The box spanned by each cell's finest centres: camera coordinates of its middle and its exact
    half-extents along the camera axes (rho = |R| @ half), summed from per-axis tables (N, 6, C);
    then the bound of its pinhole pixels, and with distortion the bound of their distorted pixels.

    Returns:
        ``determined`` (N, C) bool (every centre in front of the camera and, with distortion, the
        footprint within the guard region), ``behind`` (N, C) bool (every centre behind the camera)
        and ``rect`` (4, N, C) int32: the nearest-pixel ranges ``u0, u1, v0, v1`` (inclusive) of the
        cell's centres, meaningful where determined.
    """
    rig = st.rig
    K = rig.K
    fx, sk, ppx, fy, ppy = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2]
    tx, ty, tz = _level_tables(st.tab, st.absR, st.grid, s)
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
    if st.distorted:
        determined, rect = _distorted_footprints(st, front, umin, umax, vmin, vmax)
    else:  # the rounding margin folded into the nearest-pixel shift
        eps = st.eps
        shift = torch.tensor([0.5 - eps, 0.5 + eps, 0.5 - eps, 0.5 + eps], dtype=umin.dtype, device=umin.device)
        rect = torch.stack([umin, umax, vmin, vmax]).add_(shift[:, None, None])
    lim = 1e7
    return determined, behind, rect.clamp_(-lim, lim).floor_().int()  # |values| <= 1e7: exact in int32


def _distorted_footprints(st: _Setup, front: torch.Tensor, umin: torch.Tensor, umax: torch.Tensor,
                          vmin: torch.Tensor, vmax: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The distortion's image of the pinhole rectangles ``[umin, umax] x [vmin, vmax]`` (N, C) each.

    The rectangles' boundaries are sampled, distorted, and their bounding boxes padded by the
    curvature bound (see :func:`torchmocap.hull.carve_coarse_to_fine`).

    Returns:
        ``determined`` (N, C) bool (``front`` and the rectangle inside the guard region of a camera
        whose Jacobian is regular there, or the camera undistorted) and the padded, half-pixel-shifted
        rectangles (4, N, C) ``u0, u1, v0, v1`` (not yet floored).
    """
    rig = st.rig
    C = len(rig)
    wmax, hmax, gw, gh, kappa = st.wmax, st.hmax, st.gw, st.gh, st.kappa
    inguard = ((umin >= -gw) & (umax <= wmax + 1 + gw) & (vmin >= -gh) & (vmax <= hmax + 1 + gh)
               & st.jac_ok) | ~st.cam_dist
    determined = front & inguard
    ext = torch.maximum(umax - umin, vmax - vmin)[determined]
    ext = float(ext.max()) if ext.numel() else 1.0
    step = math.sqrt(8 * st.margin_px / max(st.kmax, 1e-12))
    n_edge = int(min(64, max(2, math.ceil(ext / step) + 1)))
    used = ext / (n_edge - 1)
    margin = torch.where(st.cam_dist, torch.clamp(kappa * used ** 2 / 8, min=st.margin_px) + st.eps,
                         torch.full_like(kappa, st.eps))
    tt = torch.linspace(0, 1, n_edge, dtype=rig.dtype, device=umin.device)
    big = 1e6
    uu, UU = umin.clamp(-big, big).T.unsqueeze(-1), umax.clamp(-big, big).T.unsqueeze(-1)  # (C, N, 1)
    vv, VV = vmin.clamp(-big, big).T.unsqueeze(-1), vmax.clamp(-big, big).T.unsqueeze(-1)
    eu = uu + tt * (UU - uu)
    ev = vv + tt * (VV - vv)
    bu = torch.cat([eu, eu, uu.expand_as(ev), UU.expand_as(ev)], -1)  # (C, N, 4 n_edge)
    bv = torch.cat([vv.expand_as(eu), VV.expand_as(eu), ev, ev], -1)
    Nc = bu.shape[1]
    d = distort_points(torch.stack([bu, bv], -1).reshape(C, -1, 2), rig.K, rig.dist).reshape(C, Nc, -1, 2)
    umin = (d[..., 0].amin(-1).T - margin)
    umax = (d[..., 0].amax(-1).T + margin)
    vmin = (d[..., 1].amin(-1).T - margin)
    vmax = (d[..., 1].amax(-1).T + margin)
    return determined, torch.stack([umin, umax, vmin, vmax]).add_(0.5)


def _cell_verdicts(st: _Setup, determined: torch.Tensor, behind: torch.Tensor, rect: torch.Tensor,
                   pc: torch.Tensor, pb: torch.Tensor):
    """Per-camera and per-pair verdicts of the (cell, frame) pairs from the summed-area tables.

    Args:
        st: the carve's setup.
        determined, behind: (N, C) bool per cell, as from :func:`_footprints`.
        rect: (4, N, C) int32 nearest-pixel ranges of the cells.
        pc, pb: (P,) the pairs' cells and frames.

    Returns:
        ``det_in`` (P, C) bool (camera determined, in view and with data), ``undet`` (P, C) bool
        (camera undetermined, not all behind, with data), ``all_fg`` (P, C) bool (range inside the
        image and all foreground), and the pairs' ``empty`` and ``full`` verdicts (P,) bool.
    """
    wmax, hmax, W1, min_views = st.wmax, st.hmax, st.W1, st.min_views
    zero_c = torch.zeros_like(hmax)
    iu0, iu1, iv0, iv1 = rect
    full_in = (iu0 >= 0) & (iu1 <= wmax) & (iv0 >= 0) & (iv1 <= hmax)
    out = (iu1 < 0) | (iu0 > wmax) | (iv1 < 0) | (iv0 > hmax)
    cu0, cu1 = torch.clamp(iu0, zero_c, wmax), torch.clamp(iu1, zero_c, wmax)
    cv0, cv1 = torch.clamp(iv0, zero_c, hmax), torch.clamp(iv1, zero_c, hmax)
    r0 = cv0 * W1
    r1 = (cv1 + 1) * W1
    corners = torch.stack([r1 + cu1 + 1, r0 + cu1 + 1, r1 + cu0, r0 + cu0]).to(st.idx_dtype)  # (4, N, C)
    area = (cu1 - cu0 + 1) * (cv1 - cv0 + 1)  # (N, C)
    # per-cell flags packed in one tensor, gathered per pair: 0 determined & in view, 1 undetermined,
    # 2 range fully inside the image
    flags = torch.stack([determined & ~out, ~determined & ~behind, full_in], 0)  # (3, N, C)
    if st.camera_valid.shape[0] > 1:  # with one frame the pairs are exactly the cells, in order
        corners = corners.index_select(1, pc)
        area = area.index_select(0, pc)
        flags = flags.index_select(1, pc)
    idx = corners + st.frame_off.index_select(0, pb)  # (4, P, C)
    sv = st.sat.index_select(0, idx.view(-1)).view(idx.shape)
    cnt = (sv[0] - sv[1] - sv[2]) + sv[3]  # (P, C) foreground pixels in the range (int32)
    if st.all_valid:
        det_in, undet = flags[0], flags[1]
    else:
        cvp = st.camera_valid.index_select(0, pb)  # (P, C)
        det_in = flags[0] & cvp
        undet = flags[1] & cvp
    inside_all = det_in & flags[2]
    any_fg = cnt > 0
    any_bg = cnt < area
    all_bg = inside_all & ~any_fg
    all_fg = inside_all & ~any_bg
    poss_bg = (det_in & any_bg) | undet
    poss_fg = (det_in & any_fg) | undet
    count = lambda t: t.view(torch.uint8).sum(-1, dtype=torch.int32)  # noqa: E731
    mb = st.max_background
    if mb == 0:
        empty = all_bg.any(-1) | (count(poss_fg) < min_views)  # (P,)
        full = ~poss_bg.any(-1) & (count(all_fg) >= min_views) & ~empty
    else:  # every centre has more than mb background verdicts / at most mb and min_views foreground ones
        empty = (count(all_bg) > mb) | (count(poss_fg) < min_views)
        full = (count(poss_bg) <= mb) & (count(all_fg) >= min_views) & ~empty
    return det_in, undet, all_fg, empty, full


def _split_mixed(ijk: torch.Tensor, pc: torch.Tensor, pb: torch.Tensor, s: int, dims: torch.Tensor):
    """The children of the mixed (cell, frame) pairs ``pc``, ``pb`` (P,) of the cells ``ijk`` (N, 3) of side s.

    The distinct parents are renumbered without sorting; children outside the grid are dropped.

    Returns:
        the next level's cells (N', 3) and its pairs' cells and frames (P',) each.
    """
    dev = ijk.device
    mark = torch.zeros(ijk.shape[0], dtype=torch.bool, device=dev)
    mark[pc] = True
    parents = mark.nonzero().squeeze(1)
    renum = torch.cumsum(mark, 0) - 1
    child_off = torch.tensor(_CHILD, device=dev)
    child = (ijk.index_select(0, parents).unsqueeze(1) * 2 + child_off).reshape(-1, 3)  # (8 n_par, 3)
    inside = ((child * (s // 2)) < dims).all(-1)
    newid = torch.cumsum(inside, 0) - 1
    cpair = (renum.index_select(0, pc).unsqueeze(1) * 8 + torch.arange(8, device=dev)).reshape(-1)
    ok = inside.index_select(0, cpair)
    return child[inside], newid.index_select(0, cpair)[ok], pb.repeat_interleave(8)[ok]
