"""Voxel visual hull: analytic shapes, dense vs coarse-to-fine, degenerate inputs, surface, stats.

Masks are rendered exactly: a pixel is foreground iff the ray through its centre
(:meth:`CameraRig.pixel_to_ray`) hits the shape (closed-form ray/sphere, ray/box, ray/cylinder).

Bounds used below (all cameras see the whole grid, checked; f = focal length in pixels):

- delta = (sqrt(2)/2) * z_far / f: a voxel centre p and the centre of its nearest pixel differ by at
  most half a pixel diagonal, i.e. at most delta laterally at p's depth (z_far = the largest depth of
  the shape's bounding box in any camera). Hence every centre inside the shape eroded by delta
  projects on foreground in every camera: it is kept ("contains").
- h = (sqrt(3)/2) * voxel: half the voxel diagonal. The kept cubes cover the shape eroded by
  delta + h, so volume >= vol(shape eroded by delta + h) (rigorous lower bound).
- Upper bound: a kept centre's ray is within eps = (sqrt(2)/2)/f radians of a pixel ray that hits
  the shape at distance <= D_far, so it hits the shape dilated by rho = D_far * eps; a point of its
  cube is within h of it, its ray within asin(h / D_near) of that ray, so it hits the shape
  dilated by rho' = rho + (D_far + rho) * asin(h / D_near). The carved volume is therefore at most
  the volume of the exact (continuous, infinite-image) 8-view visual hull of the shape dilated by
  rho' (for box and cylinder, of the enlarged box / cylinder, a superset of the dilation). That
  volume is integrated by Monte Carlo with independent code (4 sigma allowance).
- For the sphere and the box the 8-view visual-hull excess (several %) exceeds the discretisation
  loss, so the carved volume also exceeds the true volume (checked; not a theorem).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from torchmocap.utils import torch_threads
from torchmocap.cameras import ring_rig
from torchmocap.errors import ConfigError, ShapeError
from torchmocap.hull import (
    VoxelGrid,
    carve_coarse_to_fine,
    carve_dense,
    camera_vetoes,
    carve_reference,
    hull_mesh,
    hull_stats,
    pad_masks,
    surface_points,
)

SIZE = (320, 240)


# ------------------------------------------------------------------------------------------ shapes
class Sphere:
    def __init__(self, c, r):
        self.c, self.r = torch.as_tensor(c, dtype=torch.float64), float(r)

    def hits(self, o, d):  # o (..., 3), d (..., 3) unit -> bool
        oc = o - self.c
        b = (d * oc).sum(-1)
        cc = (oc * oc).sum(-1) - self.r ** 2
        disc = b * b - cc
        return (disc >= 0) & (-b + disc.clamp(min=0).sqrt() > 0)

    def inside(self, p, e=0.0):
        return (p - self.c).norm(dim=-1) <= self.r - e

    def volume(self, e=0.0):  # e > 0 erodes
        return 4 / 3 * math.pi * max(self.r - e, 0) ** 3

    def dilated(self, rho):
        return Sphere(self.c, self.r + rho)

    def bbox(self):
        return self.c - self.r, self.c + self.r


def _slab(o, d, lo, hi):
    d = torch.where(d.abs() < 1e-15, torch.full_like(d, 1e-15), d)
    t1, t2 = (lo - o) / d, (hi - o) / d
    return torch.minimum(t1, t2), torch.maximum(t1, t2)


class Box:
    def __init__(self, lo, hi):
        self.lo, self.hi = torch.as_tensor(lo, dtype=torch.float64), torch.as_tensor(hi, dtype=torch.float64)

    def hits(self, o, d):
        tn, tf = _slab(o, d, self.lo, self.hi)
        t0, t1 = tn.amax(-1), tf.amin(-1)
        return (t0 <= t1) & (t1 > 0)

    def inside(self, p, e=0.0):
        return ((p >= self.lo + e) & (p <= self.hi - e)).all(-1)

    def volume(self, e=0.0):
        return float((self.hi - self.lo - 2 * e).clamp(min=0).prod())

    def dilated(self, rho):
        return Box(self.lo - rho, self.hi + rho)

    def bbox(self):
        return self.lo, self.hi


class Cylinder:  # vertical axis through (cx, cy), radius r, z in [z0, z1]
    def __init__(self, cxy, r, z0, z1):
        self.cxy, self.r, self.z0, self.z1 = torch.as_tensor(cxy, dtype=torch.float64), float(r), float(z0), float(z1)

    def hits(self, o, d):
        ox, oy = o[..., 0] - self.cxy[0], o[..., 1] - self.cxy[1]
        dx, dy = d[..., 0], d[..., 1]
        a = (dx * dx + dy * dy).clamp(min=1e-30)
        b = 2 * (dx * ox + dy * oy)
        c = ox * ox + oy * oy - self.r ** 2
        disc = b * b - 4 * a * c
        sq = disc.clamp(min=0).sqrt()
        ta, tb = (-b - sq) / (2 * a), (-b + sq) / (2 * a)
        dz = torch.where(d[..., 2].abs() < 1e-15, torch.full_like(dx, 1e-15), d[..., 2])
        z1, z2 = (self.z0 - o[..., 2]) / dz, (self.z1 - o[..., 2]) / dz
        t0 = torch.maximum(ta, torch.minimum(z1, z2))
        t1 = torch.minimum(tb, torch.maximum(z1, z2))
        return (disc >= 0) & (t0 <= t1) & (t1 > 0)

    def inside(self, p, e=0.0):
        rr = (p[..., :2] - self.cxy).norm(dim=-1)
        return (rr <= self.r - e) & (p[..., 2] >= self.z0 + e) & (p[..., 2] <= self.z1 - e)

    def volume(self, e=0.0):
        return math.pi * max(self.r - e, 0) ** 2 * max(self.z1 - self.z0 - 2 * e, 0)

    def dilated(self, rho):
        return Cylinder(self.cxy, self.r + rho, self.z0 - rho, self.z1 + rho)

    def bbox(self):
        lo = torch.tensor([self.cxy[0] - self.r, self.cxy[1] - self.r, self.z0], dtype=torch.float64)
        hi = torch.tensor([self.cxy[0] + self.r, self.cxy[1] + self.r, self.z1], dtype=torch.float64)
        return lo, hi


def _rig(**kw):
    kw.setdefault("radius", 3.0)
    return ring_rig(8, size=SIZE, dtype=torch.float64, **kw)


def render(rig, shapes):
    """(B, C, H, W) exact masks, one frame per shape (a list) or one frame (a single shape)."""
    shapes = shapes if isinstance(shapes, (list, tuple)) else [shapes]
    W, H = SIZE
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    pix = torch.stack([u, v], -1).reshape(1, -1, 2).expand(len(rig), -1, -1)
    o, d = rig.to(dtype=torch.float64).pixel_to_ray(pix)
    o = o.unsqueeze(1).expand_as(d)
    return torch.stack([s.hits(o, d).reshape(len(rig), H, W) for s in shapes])


def _corners(lo, hi):
    return torch.stack(torch.meshgrid(*[torch.stack([lo[a], hi[a]]) for a in range(3)], indexing="ij"), -1).reshape(-1, 3)


def _grid_around(shape, voxel, pad=0.1):
    lo, hi = shape.bbox()
    return VoxelGrid.from_bounds((lo - pad).tolist(), (hi + pad).tolist(), voxel)


def _all_in_view(rig, grid):
    c = _corners(torch.tensor(grid.bounds_min, dtype=torch.float64), torch.tensor(grid.bounds_max, dtype=torch.float64))
    uv, z = rig.project(c)
    return bool(rig.in_view(uv, z).all())


def _mc_hull_volume(rig, shape, n=200_000, seed=0):
    """Monte Carlo volume of the exact 8-view visual hull of ``shape`` (and its standard error)."""
    lo, hi = shape.bbox()
    size = hi - lo
    lo, hi = lo - 0.35 * size, hi + 0.35 * size
    g = torch.Generator().manual_seed(seed)
    q = lo + torch.rand(n, 3, generator=g, dtype=torch.float64) * (hi - lo)
    inside = torch.ones(n, dtype=torch.bool)
    for a in rig.centers:
        d = torch.nn.functional.normalize(q - a, dim=-1)
        inside &= shape.hits(a.expand_as(q), d)
    box_v = float((hi - lo).prod())
    p = inside.double().mean().item()
    shell = ((q - lo).amin(-1) < 0.02 * size.min()) | ((hi - q).amin(-1) < 0.02 * size.min())
    assert not bool((inside & shell).any()), "Monte Carlo box too small for the hull"
    return p * box_v, math.sqrt(p * (1 - p) / n) * box_v


SHAPES = {
    "sphere": (Sphere((0.0, 0.0, 1.0), 0.3), 0.02),
    "box": (Box((-0.25, -0.15, 0.7), (0.2, 0.25, 1.25)), 0.02),
    "thin_cylinder": (Cylinder((0.05, -0.03), 0.05, 0.6, 1.4), 0.01),
}


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """The shared 2-core test machine: OpenMP threads fighting other processes stall every op."""
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def rig():
    return _rig()


@pytest.mark.parametrize("name", list(SHAPES))
def test_shape_hull_contains_and_volume_bounds(rig, name):
    shape, vs = SHAPES[name]
    grid = _grid_around(shape, vs)
    assert _all_in_view(rig, grid)
    masks = render(rig, shape)
    dense = carve_dense(masks, rig, grid)
    c2f = carve_coarse_to_fine(masks, rig, grid)
    assert torch.equal(dense.occupancy, c2f.occupancy)
    occ = c2f.occupancy[0]
    centers = grid.centers(torch.float64)

    f = float(rig.K[:, [0, 1], [0, 1]].min())
    lo, hi = shape.bbox()
    depths = rig.world_to_camera(_corners(lo, hi))[..., 2]
    z_far = float(depths.max())
    delta = math.sqrt(2) / 2 * z_far / f
    h = math.sqrt(3) / 2 * vs
    inner = shape.inside(centers, delta)
    assert inner.sum() > 50
    assert bool(occ[inner].all()), f"{int((inner & ~occ).sum())} centres inside the eroded shape were carved"

    vol = float(hull_stats(c2f).volume[0])
    assert vol >= shape.volume(delta + h)
    d_far = float((_corners(lo, hi)[None] - rig.centers[:, None]).norm(dim=-1).max())
    g_c = _corners(torch.tensor(grid.bounds_min, dtype=torch.float64), torch.tensor(grid.bounds_max, dtype=torch.float64))
    mid = g_c.mean(0)
    d_near = float((rig.centers - mid).norm(dim=-1).min()) - 0.5 * float((g_c[-1] - g_c[0]).norm())
    rho = d_far * (math.sqrt(2) / 2) / f
    rho2 = rho + (d_far + rho) * math.asin(h / d_near)
    v_up, se = _mc_hull_volume(rig, shape.dilated(rho2))
    assert vol <= v_up + 4 * se, f"volume {vol:.5f} above the bound {v_up:.5f}"
    if name in ("sphere", "box"):
        assert vol >= shape.volume()


def test_sphere_full_volume_1cm(rig):
    """The 1 cm, 2.5 x 2.5 x 2.2 m volume (13.75 M voxels) carved coarse to fine."""
    shape = Sphere((0.1, -0.2, 1.0), 0.3)
    grid = VoxelGrid.from_bounds((-1.25, -1.25, 0.0), (1.25, 1.25, 2.2), 0.01)
    assert grid.shape == (250, 250, 220)
    masks = render(rig, shape)
    out = carve_coarse_to_fine(masks, rig.to(dtype=torch.float32), grid)
    occ = out.occupancy[0]
    assert occ.dtype == torch.bool and out.valid.tolist() == [True]
    st = hull_stats(out)
    assert shape.volume() <= float(st.volume[0]) <= shape.volume(-0.05)
    assert abs(float(st.top[0]) - 1.3) < 0.03
    assert torch.allclose(st.center[0], torch.tensor([0.1, -0.2, 1.0]), atol=0.01)
    # nothing far from the sphere
    far = (st.bbox_min[0] < torch.tensor([-0.35, -0.65, 0.55])).any() or (st.bbox_max[0] > torch.tensor([0.55, 0.25, 1.45])).any()
    assert not far


# ------------------------------------------------------------------------------------------ dense vs c2f
def _blobs(C, H, W, seed, thresh=0.55, cells=(6, 8)):
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(C, 1, *cells, generator=g)
    up = torch.nn.functional.interpolate(noise, size=(H, W), mode="bicubic", align_corners=False)
    return up[:, 0] > thresh


def _distorted_rig():
    rig = _rig(radius=2.5)
    g = torch.Generator().manual_seed(3)
    k = torch.tensor([-0.25, 0.08, 0.001, -0.002, -0.01], dtype=torch.float64)
    rig.dist = k + 0.02 * torch.randn(8, 5, generator=g, dtype=torch.float64) * torch.tensor([1, 1, 0.05, 0.05, 0.2])
    rig.dist[2] = 0  # one pinhole camera among distorted ones
    return rig


@pytest.mark.parametrize("case", ["pinhole_blobs", "distorted_blobs", "cameras_inside_grid", "sphere_levels"])
def test_coarse_to_fine_equals_dense(rig, case):
    W, H = SIZE
    cv = None
    if case == "pinhole_blobs":
        r = rig.to(dtype=torch.float32)
        grid = VoxelGrid((-0.71, -0.6, 0.2), 0.023, (61, 53, 70))  # odd sizes: clipped cells
        masks = torch.stack([_blobs(8, H, W, s) for s in range(2)])
        cv = torch.ones(2, 8, dtype=torch.bool)
        cv[1, 4] = False
        runs = [dict(min_views=2), dict(min_views=5, levels=3), dict(min_views=1, levels=6),
                dict(min_views=2, max_background=1), dict(min_views=3, max_background=2, levels=4)]
    elif case == "distorted_blobs":
        r = _distorted_rig()
        grid = VoxelGrid((-1.0, -1.0, 0.0), 0.04, (50, 50, 53))
        masks = torch.stack([_blobs(8, H, W, s, thresh=0.45) for s in range(2, 4)])
        runs = [dict(min_views=2), dict(min_views=3, levels=4), dict(min_views=2, distortion_margin_px=1.0),
                dict(min_views=2, levels=5), dict(min_views=2, max_background=1)]
    elif case == "cameras_inside_grid":
        r = rig
        grid = VoxelGrid((-3.5, -3.5, 0.0), 0.09, (78, 78, 30))  # cameras inside: behind / straddling cells
        masks = _blobs(8, H, W, 7, thresh=0.4)[None]
        runs = [dict(min_views=1), dict(min_views=3), dict(min_views=3, max_background=1)]
    else:
        r = rig
        shape = Sphere((0.05, 0.0, 1.0), 0.3)
        grid = _grid_around(shape, 0.015)
        masks = render(rig, shape)
        runs = [dict(levels=L) for L in (1, 2, 3, 4, 7)]
    dense_of = {}
    for kw in runs:
        key = (kw.get("min_views", 2), kw.get("max_background", 0))
        if key not in dense_of:
            dense_of[key] = carve_dense(masks, r, grid, min_views=key[0], camera_valid=cv, max_background=key[1])
        dense = dense_of[key]
        c2f = carve_coarse_to_fine(masks, r, grid, camera_valid=cv, **kw)
        n_diff = int((dense.occupancy != c2f.occupancy).sum())
        assert n_diff == 0, f"{case} {kw}: {n_diff} voxels differ"
        assert torch.equal(dense.valid, c2f.valid)
        assert 0 < int(dense.occupancy.sum()) < dense.occupancy.numel()


def test_dense_matches_plain_loop_reference():
    """carve_dense against the per-frame, per-camera loop over CameraRig.project / in_view."""
    r = _distorted_rig()
    W, H = SIZE
    grid = VoxelGrid((-1.2, -1.1, 0.0), 0.05, (48, 45, 44))
    masks = torch.stack([_blobs(8, H, W, s, thresh=0.4) for s in (11, 12)])
    cv = torch.ones(2, 8, dtype=torch.bool)
    cv[0, 1] = False
    for mv, mb in ((1, 0), (3, 0), (3, 1), (2, 2)):
        ref = carve_reference(masks, r, grid, min_views=mv, camera_valid=cv, max_background=mb)
        dense = carve_dense(masks, r, grid, min_views=mv, camera_valid=cv, chunk_voxels=5000, max_background=mb)
        assert int((ref != dense.occupancy).sum()) == 0
        assert 0 < int(ref.sum()) < ref.numel()


def test_k_of_n_carve_tolerates_one_wrong_camera(rig):
    """A hole in one camera's mask: the strict carve loses the voxels behind it, the k-of-n carve
    (max_background=1) keeps them; where two cameras wrongly say background it still carves."""
    shape = Sphere((0.0, 0.0, 1.0), 0.3)
    grid = _grid_around(shape, 0.02)
    masks = render(rig, shape)  # (1, 8, H, W)
    centre = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    ijk = ((centre - torch.tensor(grid.bounds_min, dtype=torch.float64)) / grid.voxel_size).floor().long()[0]
    uv, _ = rig.project(centre)  # (8, 1, 2)
    holed = masks.clone()
    for c in (0,):  # a 10 px hole around the centre's pixel in camera 0
        u, v = (int(round(float(x))) for x in uv[c, 0])
        holed[0, c, v - 10:v + 11, u - 10:u + 11] = False
    strict = carve_dense(holed, rig, grid)
    k_of_n = carve_dense(holed, rig, grid, max_background=1)
    i, j, k = ijk.tolist()
    assert not bool(strict.occupancy[0, i, j, k])  # the hole carves the centre away
    assert bool(k_of_n.occupancy[0, i, j, k])  # one wrong camera does not
    # every voxel the clean strict carve keeps, the k-of-n carve of the holed masks keeps too
    clean = carve_dense(masks, rig, grid)
    assert bool((k_of_n.occupancy | ~clean.occupancy).all())
    # two cameras with the hole: carved again
    two = holed.clone()
    u, v = (int(round(float(x))) for x in uv[3, 0])
    two[0, 3, v - 10:v + 11, u - 10:u + 11] = False
    assert not bool(carve_dense(two, rig, grid, max_background=1).occupancy[0, i, j, k])
    assert not bool(carve_coarse_to_fine(two, rig, grid, max_background=1).occupancy[0, i, j, k])
    assert bool(carve_coarse_to_fine(holed, rig, grid, max_background=1).occupancy[0, i, j, k])
    with pytest.raises(ConfigError, match="max_background"):
        carve_dense(masks, rig, grid, max_background=-1)
    # the vetoes name the camera with the hole; the unvetoed voxels are exactly the strict carve
    vetoes, strict_part = camera_vetoes(k_of_n, holed, rig)
    # (the others veto the k-of-n carve's own phantom voxels, which one camera alone rules out)
    assert int(vetoes[0, 0]) > 5 * int(vetoes[0, 1:].max())
    assert torch.equal(strict_part, strict.occupancy)
    assert int(vetoes[0].sum()) == int((k_of_n.occupancy & ~strict.occupancy).sum())  # one veto each


def test_camera_vetoes_equal_the_strict_carve_on_blobs():
    """On random blobs with distortion and a camera without data, the unvetoed voxels of the 1-of-n
    and 2-of-n carves are the strict carve, and the vetoes count each camera's background verdicts."""
    r = _distorted_rig()
    W, H = SIZE
    grid = VoxelGrid((-1.2, -1.1, 0.0), 0.05, (48, 45, 44))
    masks = torch.stack([_blobs(8, H, W, s, thresh=0.4) for s in (11, 12)])
    cv = torch.ones(2, 8, dtype=torch.bool)
    cv[0, 1] = False
    strict = carve_dense(masks, r, grid, min_views=3, camera_valid=cv).occupancy
    for mb in (1, 2):
        loose = carve_coarse_to_fine(masks, r, grid, min_views=3, camera_valid=cv, max_background=mb)
        vetoes, part = camera_vetoes(loose, masks, r, camera_valid=cv)
        assert torch.equal(part, strict)
        assert int(vetoes[0, 1]) == 0  # no data: no veto
        # each extra voxel is vetoed by 1..mb cameras
        extra = int((loose.occupancy & ~strict).sum())
        assert extra <= int(vetoes.sum()) <= mb * extra and extra > 0


# ------------------------------------------------------------------------------------------ bad input
def test_all_zero_masks(rig):
    grid = VoxelGrid.from_bounds((-0.5, -0.5, 0.5), (0.5, 0.5, 1.5), 0.05)
    W, H = SIZE
    masks = torch.zeros(2, 8, H, W, dtype=torch.bool)
    for carve in (carve_dense, carve_coarse_to_fine):
        out = carve(masks, rig, grid)
        assert not bool(out.occupancy.any())
        assert out.valid.tolist() == [False, False]
        assert sum("empty hull" in w for w in out.warnings) == 2
        st = hull_stats(out)
        for v in st[:-1]:
            assert torch.isfinite(v.double()).all() and float(v.double().abs().sum()) == 0
        sp = surface_points(out)
        assert sp.points.shape == (2, 0, 3) and sp.lengths.tolist() == [0, 0]
        assert len(hull_mesh(out).faces) == 0


def test_all_one_masks_keep_what_enough_cameras_see(rig):
    W, H = SIZE
    grid = VoxelGrid.from_bounds((-3.0, -3.0, 0.0), (3.0, 3.0, 2.5), 0.1)  # partly out of some views
    masks = torch.ones(1, 8, H, W, dtype=torch.bool)
    pts = grid.centers(torch.float64).reshape(-1, 3)
    uv, z = rig.project(pts)
    n_seen = rig.in_view(uv, z).sum(0).reshape(grid.shape)
    assert (n_seen < 8).any() and (n_seen >= 3).any()
    for mv in (1, 3, 8):
        for carve in (carve_dense, carve_coarse_to_fine):
            out = carve(masks, rig, grid, min_views=mv)
            assert torch.equal(out.occupancy[0], n_seen >= mv)
    small = VoxelGrid.from_bounds((-0.5, -0.5, 0.5), (0.5, 0.5, 1.5), 0.05)
    assert _all_in_view(rig, small)
    out = carve_coarse_to_fine(masks, rig, small, min_views=8)
    assert bool(out.occupancy.all())
    assert any("touches" in w for w in out.warnings)


def test_wrong_mask_size_names_the_camera(rig):
    W, H = SIZE
    per_cam = [torch.zeros(2, H, W, dtype=torch.bool) for _ in range(8)]
    per_cam[3] = torch.zeros(2, H, W - 8, dtype=torch.bool)
    with pytest.raises(ShapeError, match="cam04"):
        pad_masks(per_cam, rig)
    grid = VoxelGrid.from_bounds((-0.5, -0.5, 0.5), (0.5, 0.5, 1.5), 0.1)
    # one camera with a larger calibrated size than the masks
    big = rig.with_sizes([[W, H]] * 5 + [[2 * W, 2 * H]] + [[W, H]] * 2)
    with pytest.raises(ShapeError, match="cam06"):
        carve_coarse_to_fine(torch.zeros(1, 8, H, W, dtype=torch.bool), big, grid)
    with pytest.raises(ShapeError, match="C=8"):
        carve_dense(torch.zeros(1, 7, H, W, dtype=torch.bool), rig, grid)
    with pytest.raises(ShapeError, match="camera_valid"):
        carve_dense(torch.zeros(1, 8, H, W, dtype=torch.bool), rig, grid, camera_valid=torch.ones(2, 8, dtype=torch.bool))
    with pytest.raises(ConfigError, match="min_views"):
        carve_dense(torch.zeros(1, 8, H, W, dtype=torch.bool), rig, grid, min_views=0)


def test_pad_masks_mixed_sizes_equals_padded(rig):
    """Cameras of different sizes: padding never leaks into a camera's valid area."""
    W, H = SIZE
    mixed = rig.with_sizes([[W, H]] * 4 + [[W // 2, H // 2]] * 4)
    shape = Sphere((0.0, 0.0, 1.0), 0.25)
    full = render(mixed.with_sizes([[W, H]] * 8), shape)  # rays of the scaled cameras at full size
    per_cam = [full[:, c] if c < 4 else torch.zeros(1, H // 2, W // 2, dtype=torch.bool) for c in range(8)]
    # render the small cameras at their own size
    for c in range(4, 8):
        one = mixed.select([c])
        v, u = torch.meshgrid(torch.arange(H // 2, dtype=torch.float64), torch.arange(W // 2, dtype=torch.float64), indexing="ij")
        o, d = one.pixel_to_ray(torch.stack([u, v], -1).reshape(1, -1, 2))
        per_cam[c] = shape.hits(o.unsqueeze(1).expand_as(d), d).reshape(1, H // 2, W // 2)
    masks = pad_masks(per_cam, mixed)
    assert masks.shape == (1, 8, H, W)
    masks_junk = masks.clone()
    masks_junk[:, 4:, H // 2:, :] = True  # garbage in the padding
    masks_junk[:, 4:, :, W // 2:] = True
    grid = _grid_around(shape, 0.03)
    a = carve_dense(masks, mixed, grid)
    b = carve_coarse_to_fine(masks_junk, mixed, grid)
    assert torch.equal(a.occupancy, b.occupancy) and bool(a.valid.all())
    assert bool(a.occupancy[0][shape.inside(grid.centers(torch.float64), 0.03)].all())


def test_camera_without_data_is_unknown(rig):
    shape = Sphere((0.0, 0.1, 1.0), 0.3)
    grid = _grid_around(shape, 0.03)
    masks = render(rig, [shape, shape])
    masks[1, 2] = False  # cam03's video ended before frame 1
    cv = torch.ones(2, 8, dtype=torch.bool)
    cv[1, 2] = False
    out = carve_coarse_to_fine(masks, rig, grid, camera_valid=cv)
    others = [c for c in range(8) if c != 2]
    ref = carve_dense(masks[1:, others], rig.select(others), grid)
    assert torch.equal(out.occupancy[1], ref.occupancy[0])
    assert out.valid.tolist() == [True, True]
    assert any("cam03" in w and "frame 1" in w for w in out.warnings)
    # 7 views carve less than 8
    assert int(out.occupancy[1].sum()) > int(out.occupancy[0].sum())
    # without the flag the empty mask carves everything it sees
    assert not bool(carve_coarse_to_fine(masks, rig, grid).occupancy[1].any())


def test_batched_equals_per_frame(rig):
    shapes = [Sphere((0.1 * i - 0.1, 0.05 * i, 1.0), 0.2 + 0.03 * i) for i in range(3)]
    grid = VoxelGrid.from_bounds((-0.6, -0.5, 0.6), (0.5, 0.6, 1.4), 0.025)
    masks = render(rig, shapes)
    cv = torch.ones(3, 8, dtype=torch.bool)
    cv[2, 5] = False
    for carve in (carve_dense, carve_coarse_to_fine):
        batched = carve(masks, rig, grid, camera_valid=cv)
        for b in range(3):
            one = carve(masks[b:b + 1], rig, grid, camera_valid=cv[b:b + 1])
            assert torch.equal(batched.occupancy[b], one.occupancy[0])
        assert batched.occupancy[0].sum() != batched.occupancy[2].sum()


# ------------------------------------------------------------------------------------------ outputs
def test_surface_points_and_normals(rig):
    s0, s1 = Sphere((0.0, 0.0, 1.0), 0.3), Sphere((0.1, 0.0, 1.05), 0.2)
    grid = _grid_around(s0, 0.02)
    out = carve_coarse_to_fine(render(rig, [s0, s1]), rig, grid)
    sp = surface_points(out, dtype=torch.float64)
    occ = out.occupancy.numpy()
    six = ndimage.generate_binary_structure(3, 1)
    for b, s in enumerate([s0, s1]):
        boundary = occ[b] & ~ndimage.binary_erosion(occ[b], six, border_value=0)
        n = int(boundary.sum())
        assert int(sp.lengths[b]) == n
        ref = grid.centers(torch.float64).numpy()[boundary]
        got = sp.points[b, :n].numpy()
        assert np.allclose(np.sort(ref, 0), np.sort(got, 0))
        assert float(sp.points[b, n:].abs().sum()) == 0 and float(sp.normals[b, n:].abs().sum()) == 0
        radial = torch.nn.functional.normalize(sp.points[b, :n] - s.c, dim=-1)
        cos = (radial * sp.normals[b, :n]).sum(-1)
        assert torch.allclose(sp.normals[b, :n].norm(dim=-1), torch.ones(n, dtype=torch.float64))
        assert float(cos.mean()) > 0.95 and float(cos.min()) > 0.3
    assert int(sp.lengths[0]) > int(sp.lengths[1])
    sub = surface_points(out, max_points=100)
    assert sub.points.shape == (2, 100, 3) and sub.lengths.tolist() == [100, 100]


def test_hull_stats_against_numpy():
    g = torch.Generator().manual_seed(0)
    grid = VoxelGrid((-0.3, 0.2, 0.05), 0.04, (9, 7, 11))
    occ = torch.rand(3, 9, 7, 11, generator=g) > 0.7
    occ[1] = False
    st = hull_stats(occ, grid, dtype=torch.float64)
    c = grid.centers(torch.float64).numpy()
    for b in range(3):
        o = occ[b].numpy()
        if not o.any():
            assert not bool(st.valid[b]) and float(st.volume[b]) == 0 and float(st.top[b]) == 0
            continue
        p = c[o]
        assert np.isclose(float(st.volume[b]), o.sum() * 0.04 ** 3)
        assert np.allclose(st.center[b].numpy(), p.mean(0))
        assert np.allclose(st.bbox_min[b].numpy(), p.min(0) - 0.02)
        assert np.allclose(st.bbox_max[b].numpy(), p.max(0) + 0.02)
        assert np.isclose(float(st.top[b]), p[:, 2].max() + 0.02)
        assert np.isclose(float(st.height[b]), p[:, 2].max() - p[:, 2].min() + 0.04)
    assert st.valid.tolist() == [True, False, True]


def test_hull_mesh_of_sphere(rig):
    s = Sphere((0.0, 0.0, 1.0), 0.3)
    out = carve_coarse_to_fine(render(rig, s), rig, _grid_around(s, 0.02))
    mesh = hull_mesh(out)
    assert mesh.is_watertight and mesh.volume > 0
    v = float(hull_stats(out).volume[0])
    assert abs(mesh.volume - v) / v < 0.06
    r = np.linalg.norm(mesh.vertices - s.c.numpy(), axis=1)
    assert 0.28 < r.min() and r.max() < 0.36
    # a frame number in the grid's place is refused, not silently taken as the grid
    with pytest.raises(ShapeError, match="frame="):
        hull_mesh(out, 0)
    with pytest.raises(ShapeError, match="carries its own grid"):
        hull_mesh(out, out)
    same = hull_mesh(out.occupancy, out)  # a bare occupancy with its grid
    assert len(same.faces) == len(mesh.faces)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(rig):
    shape = Box((-0.25, -0.15, 0.7), (0.2, 0.25, 1.25))
    grid = _grid_around(shape, 0.02)
    masks = render(rig, [shape, Sphere((0, 0, 1.0), 0.3)])
    r32 = rig.to(dtype=torch.float32)
    cpu = carve_coarse_to_fine(masks, r32, grid)
    gpu = carve_coarse_to_fine(masks.cuda(), r32.to(device="cuda"), grid)
    dense_gpu = carve_dense(masks.cuda(), r32.to(device="cuda"), grid)
    assert torch.equal(gpu.occupancy, dense_gpu.occupancy)
    # float32 CPU and GPU kernels may round a tie differently; allow a handful of voxels
    assert int((cpu.occupancy != gpu.occupancy.cpu()).sum()) <= 5
    sp = surface_points(gpu)
    assert sp.points.device.type == "cuda"
