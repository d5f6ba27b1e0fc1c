"""Silhouette contour rays (torchmocap.contours) against analytic spheres."""
import math

import pytest
import torch

from torchmocap.cameras import ring_rig
from torchmocap.contours import contour_rays, rays_near_hull
from torchmocap.track.correspond import ray_correspondences

F64 = torch.float64


def _sphere_masks(rig, centre, radius):
    """(1, C, H, W) masks: a pixel is set when the ray through its centre meets the sphere."""
    C = len(rig)
    W, H = int(rig.sizes[:, 0].max()), int(rig.sizes[:, 1].max())
    ys, xs = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64), indexing="ij")
    px = torch.stack([xs, ys], -1).reshape(1, -1, 2).expand(C, -1, -1)
    o, d = rig.pixel_to_ray(px)
    v = centre - o[:, None, :]
    along = (v * d).sum(-1)
    dist2 = (v * v).sum(-1) - along ** 2
    return (dist2 < radius ** 2).reshape(1, C, H, W)


def _perp(points, o, d):
    v = points - o
    return (v - (v * d).sum(-1, keepdim=True) * d).norm(dim=-1)


def test_contour_rays_graze_a_sphere_and_point_outwards():
    rig = ring_rig(4, radius=3.0, height=1.0, target_height=1.0, size=(160, 120))
    centre = torch.tensor([0.1, -0.05, 1.0], dtype=F64)
    r = 0.3
    rays = contour_rays(_sphere_masks(rig, centre, r), rig, max_per_camera=64)
    assert rays.valid.shape == (1, 4 * 64) and bool(rays.valid.all())
    assert set(rays.camera[0].tolist()) == {0, 1, 2, 3}
    torch.testing.assert_close(rays.origins[0], rig.centers[rays.camera[0]])
    # every ray passes the sphere at the radius, to within one pixel's footprint at its depth
    px_m = 3.0 / float(rig.K[0, 0, 0])  # metres per pixel at the sphere
    dist = _perp(centre, rays.origins[0], rays.dirs[0])
    assert (dist - r).abs().max() < 0.75 * px_m, (dist - r).abs().max()
    # the pixel centres (no half-pixel shift) would lie half a pixel inside on average
    assert (dist - r).mean().abs() < 0.2 * px_m
    # outward: perpendicular to the ray, away from the sphere's centre (from the 8 neighbours, so
    # quantised to about 22.5 degrees; the pairing's normal test allows 60)
    assert (rays.outward[0] * rays.dirs[0]).sum(-1).abs().max() < 1e-9
    v = centre - rays.origins[0]
    foot = rays.origins[0] + (v * rays.dirs[0]).sum(-1, keepdim=True) * rays.dirs[0]
    away = torch.nn.functional.normalize(foot - centre, dim=-1)
    assert (away * rays.outward[0]).sum(-1).min() > math.cos(math.radians(25))


def test_image_border_is_not_a_contour():
    rig = ring_rig(1, size=(40, 30))
    m = torch.zeros(1, 1, 30, 40, dtype=torch.bool)
    m[0, 0, :, :20] = True  # the left half, cut by the image border on three sides
    rays = contour_rays(m, rig, max_per_camera=1000)
    n = int(rays.valid.sum())
    assert n == 30  # one column: x = 19, every row
    # away from the corners (where only part of the neighbourhood is in the image): the rays
    # through x = 19.5, the edge between columns 19 and 20
    px = torch.stack([torch.full((28,), 19.5, dtype=F64), torch.arange(1, 29, dtype=F64)], -1)
    _, d = rig.pixel_to_ray(px[None])
    got = rays.dirs[0, rays.valid[0]][1:-1]  # raster order: rows 0..29
    torch.testing.assert_close(got, d[0])


def test_ray_pairs_find_the_rim_and_respect_the_normal_test():
    rig = ring_rig(4, radius=3.0, height=1.0, target_height=1.0, size=(160, 120))
    centre = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    r = 0.3
    rays = contour_rays(_sphere_masks(rig, centre, r), rig, max_per_camera=32)
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(20000, 3, generator=g, dtype=F64), dim=-1)
    pts = centre + r * n
    corr = ray_correspondences(pts[None], n[None], rays, max_distance=0.05)
    assert bool((corr.weight == 1).all())
    chosen = pts[corr.src[0]]
    # the chosen point is on the rim: its normal nearly perpendicular to the ray and along
    # outward (a ray up to half a pixel, 9 mm, inside the sphere meets it where the normal is
    # tilted by up to acos(1 - 9 / 300) = 14 degrees)
    assert (n[corr.src[0]] * rays.dirs[0]).sum(-1).abs().max() < math.sin(math.radians(17))
    assert (n[corr.src[0]] * rays.outward[0]).sum(-1).min() > math.cos(math.radians(25))
    # the target is the foot of its perpendicular on the ray
    torch.testing.assert_close(corr.dist[0], _perp(chosen, rays.origins[0], rays.dirs[0]))
    on_ray = _perp(corr.tgt[0], rays.origins[0], rays.dirs[0])
    assert on_ray.max() < 1e-9
    assert corr.dist.max() < 0.01
    # normals turned inside out: no point faces across any ray
    none = ray_correspondences(pts[None], -n[None], rays, max_distance=0.05)
    assert bool((none.weight == 0).all())
    # the gate: a sphere 10 cm smaller is out of reach of a 5 cm gate, within that of 15 cm
    small = (centre + (r - 0.1) * n)[None]
    assert bool((ray_correspondences(small, n[None], rays, max_distance=0.05).weight == 0).all())
    wide = ray_correspondences(small, n[None], rays, max_distance=0.15)
    assert bool((wide.weight == 1).all()) and (wide.dist - 0.1).abs().max() < 0.015


def test_input_errors():
    rig = ring_rig(2, size=(40, 30))
    with pytest.raises(Exception, match="masks"):
        contour_rays(torch.zeros(1, 3, 30, 40, dtype=torch.bool), rig)
    with pytest.raises(ValueError, match="max_per_camera"):
        contour_rays(torch.zeros(1, 2, 30, 40, dtype=torch.bool), rig, max_per_camera=0)
    with pytest.raises(ValueError, match="40x30"):
        contour_rays(torch.zeros(1, 2, 20, 20, dtype=torch.bool), rig)


def test_rays_off_the_hull_are_dropped():
    rig = ring_rig(4, radius=3.0, height=1.0, target_height=1.0, size=(160, 120))
    centre = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    masks = _sphere_masks(rig, centre, 0.3)
    # a blob that only camera 0 sees (a shadow): no hull point near its rays
    masks[0, 0, 5:15, 5:15] = True
    rays = contour_rays(masks, rig, max_per_camera=400)
    g = torch.Generator().manual_seed(0)
    hull = centre + 0.3 * torch.nn.functional.normalize(torch.randn(1, 20000, 3, generator=g, dtype=F64), dim=-1)
    kept = rays_near_hull(rays, hull, None, tolerance=0.02)
    dist = _perp(centre, rays.origins[0], rays.dirs[0])
    on_sphere = (dist - 0.3).abs() < 0.02
    assert bool(rays.valid[0, ~on_sphere].any())  # the blob's rays were there
    assert not bool(kept.valid[0, ~on_sphere].any())
    assert bool(kept.valid[0, on_sphere].all())
    none = rays_near_hull(rays, hull, torch.tensor([0]), tolerance=0.02)
    assert not bool(none.valid.any())


def test_contour_pixels_match_a_plain_reference():
    """Every foreground pixel with a background 4-neighbour inside the image, in raster order,
    shifted along the normalised sum o of the unit offsets to its background 8-neighbours by
    max(|o_x|, |o_y|) / 2 (the straight edge's expected place): a loop over pixels against the
    vectorised, cropped extraction."""
    import numpy as np

    rig = ring_rig(2, size=(40, 30))
    g = np.random.default_rng(0)
    m = np.zeros((2, 30, 40), bool)
    m[0, 0:12, 25:40] = True  # touches the top and right borders
    m[0, 18:26, 5:14] = g.random((8, 9)) > 0.3  # a ragged blob with holes
    m[1, 10:20, 10:30] = True
    m[1, 14:16, 18:22] = False  # a hole
    rays = contour_rays(torch.from_numpy(m)[None], rig, max_per_camera=1000)
    for c in range(2):
        px = []
        for y in range(30):
            for x in range(40):
                if not m[c, y, x]:
                    continue
                bg = [(dx, dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))
                      if 0 <= x + dx < 40 and 0 <= y + dy < 30 and not m[c, y + dy, x + dx]]
                if not any(dx == 0 or dy == 0 for dx, dy in bg):
                    continue
                o = np.sum([np.array([dx, dy]) / np.hypot(dx, dy) for dx, dy in bg], 0)
                if np.hypot(*o) < 1e-3:
                    continue
                u = o / np.hypot(*o)
                px.append(np.array([x, y]) + 0.5 * np.abs(u).max() * u)
        ref = torch.tensor(np.array(px))
        _, d = rig.select([c]).pixel_to_ray(ref[None])
        got = rays.dirs[0, rays.camera[0] == c]
        assert got.shape == d[0].shape
        torch.testing.assert_close(got, d[0])


@pytest.mark.parametrize("angle_deg", [0.0, 17.0, 45.0, 62.0])
def test_rays_lie_on_a_straight_edge(angle_deg):
    """Half-plane masks (pixels whose centre satisfies n·x < c) at any angle, the edge at 40
    offsets spread over 10 of the pixel lattice's periods along a diagonal: the contour rays, projected back into the image, lie on the true edge line
    on average (to 0.03 px; half a pixel outwards, the former placement, is 0.15 px out on a
    diagonal) and never more than 0.75 px off."""
    import math

    rig = ring_rig(1, size=(120, 90))
    a = math.radians(angle_deg)
    n = torch.tensor([math.cos(a), math.sin(a)], dtype=F64)
    ys, xs = torch.meshgrid(torch.arange(90, dtype=F64), torch.arange(120, dtype=F64), indexing="ij")
    ds = []
    for k in range(40):
        c = float(n @ torch.tensor([57.0, 42.0], dtype=F64)) + (k + 0.5) / 40 * 10 / math.sqrt(2)
        m = (xs * n[0] + ys * n[1]) < c
        rays = contour_rays(m[None, None], rig, max_per_camera=10000)
        ok = rays.valid[0]
        uv = rig.project(rays.origins[0][ok] + rays.dirs[0][ok])[0][0]
        inner = (uv[:, 0] > 2) & (uv[:, 0] < 117) & (uv[:, 1] > 2) & (uv[:, 1] < 87)  # off the border
        assert int(inner.sum()) > 30
        ds.append(uv[inner] @ n - c)
    d = torch.cat(ds)
    assert abs(float(d.mean())) < 0.03
    assert float(d.abs().max()) < 0.75


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    rig = ring_rig(4, radius=3.0, height=1.0, target_height=1.0, size=(160, 120))
    centre = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    masks = _sphere_masks(rig, centre, 0.3)
    cpu = contour_rays(masks, rig, 32)
    gpu = contour_rays(masks.cuda(), rig.to("cuda"), 32)
    for a, b in zip(cpu, gpu):
        torch.testing.assert_close(b.cpu(), a)
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(1, 5000, 3, generator=g, dtype=F64), dim=-1)
    pts = centre + 0.3 * n
    c_cpu = ray_correspondences(pts, n, cpu, 0.05)
    c_gpu = ray_correspondences(pts.cuda(), n.cuda(), gpu, 0.05)
    torch.testing.assert_close(c_gpu.tgt.cpu(), c_cpu.tgt, atol=1e-6, rtol=0)
    torch.testing.assert_close(c_gpu.weight.cpu(), c_cpu.weight)
