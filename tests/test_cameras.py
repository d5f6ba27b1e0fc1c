"""CameraRig against OpenCV and analytic geometry."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from torchmocap.cameras import look_at, ring_rig
from torchmocap.errors import CalibrationError, ShapeError

DIST = [[-0.21, 0.06, 0.0012, -0.0021, 0.011], [0.05, -0.01, 0.0, 0.0, 0.0],
        [-0.1, 0.02, -0.001, 0.002, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]]


def _rig(dtype=torch.float64, device="cpu"):
    rig = ring_rig(4, radius=3.5, size=(640, 480), dtype=torch.float64)
    rig.dist = torch.tensor(DIST, dtype=torch.float64)
    return rig.to(device=device, dtype=dtype)


def _points(n=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(3, n, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([1.5, 1.5, 1.0]) + torch.tensor([0, 0, 1.0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_project_matches_opencv(dtype):
    rig64 = _rig()
    rig = rig64.to(dtype=dtype)
    P = _points()
    uv, z = rig.project(P.to(dtype))
    assert uv.shape == (3, 4, 200, 2) and z.shape == (3, 4, 200)
    for b in range(3):
        for c in range(4):
            ref, _ = cv2.projectPoints(P[b].numpy(), rig64.rvec[c].numpy(), rig64.t[c].numpy(),
                                       rig64.K[c].numpy(), rig64.dist[c].numpy())
            assert np.abs(ref[:, 0] - uv[b, c].double().numpy()).max() < 1e-3


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_project_matches_opencv_cuda(dtype):
    rig64 = _rig()
    P = _points()
    uv, _ = rig64.to(device="cuda", dtype=dtype).project(P.to("cuda", dtype))
    for c in range(4):
        ref, _ = cv2.projectPoints(P[0].numpy(), rig64.rvec[c].numpy(), rig64.t[c].numpy(),
                                   rig64.K[c].numpy(), rig64.dist[c].numpy())
        assert np.abs(ref[:, 0] - uv[0, c].double().cpu().numpy()).max() < 1e-3


def test_unbatched_points_and_depths():
    rig = _rig()
    P = _points()[0]
    uv, z = rig.project(P)
    assert uv.shape == (4, 200, 2)
    xc = P @ rig.R[1].T + rig.t[1]
    torch.testing.assert_close(z[1], xc[:, 2])


def test_centers_and_look_at():
    rig = ring_rig(6, radius=4.0, height=1.5, target_height=1.0)
    c = rig.centers
    torch.testing.assert_close(c[:, :2].norm(dim=-1), torch.full((6,), 4.0, dtype=c.dtype))
    torch.testing.assert_close(c[:, 2], torch.full((6,), 1.5, dtype=c.dtype))
    # the target projects onto the principal point
    uv, z = rig.project(torch.tensor([[0.0, 0.0, 1.0]], dtype=c.dtype))
    torch.testing.assert_close(uv[:, 0], rig.K[:, :2, 2])
    assert (z > 0).all()
    # image v points down: a point above the target has a smaller v
    uv_up, _ = rig.project(torch.tensor([[0.0, 0.0, 1.5]], dtype=c.dtype))
    assert (uv_up[:, 0, 1] < uv[:, 0, 1]).all()
    R, _ = look_at(c, torch.zeros(3, dtype=c.dtype))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(6, dtype=c.dtype))


def test_pixel_to_ray_passes_through_point():
    rig = _rig()
    P = _points()[0]
    uv, _ = rig.project(P)
    o, d = rig.pixel_to_ray(uv)
    v = P.unsqueeze(0) - o[:, None]
    perp = v - (v * d).sum(-1, keepdim=True) * d
    assert perp.norm(dim=-1).max() < 1e-6


def test_undistort_points_matches_opencv():
    rig = _rig()
    uv, _ = rig.project(_points()[0])
    und = rig.undistort_points(uv)
    for c in range(4):
        ref = cv2.undistortPoints(uv[c].numpy().reshape(-1, 1, 2), rig.K[c].numpy(), rig.dist[c].numpy(),
                                  P=rig.K[c].numpy())[:, 0]
        assert np.abs(ref - und[c].numpy()).max() < 1e-2


def test_undistort_images_shape_and_identity():
    rig = ring_rig(2, size=(64, 48))
    img = torch.rand(2, 3, 48, 64, dtype=torch.float64)
    assert torch.equal(rig.undistort_images(img), img)  # no distortion: unchanged
    rig.dist = torch.tensor([[-0.3, 0.1, 0, 0, 0]] * 2, dtype=torch.float64)
    out = rig.undistort_images(img)
    assert out.shape == img.shape
    # the principal point is a fixed point of the undistortion map
    cx, cy = int(rig.K[0, 0, 2]), int(rig.K[0, 1, 2])
    assert abs(float(out[0, 0, cy, cx] - img[0, 0, cy, cx])) < 0.15


def test_select_and_to():
    rig = _rig()
    sub = rig.select(["cam03", "cam01"])
    assert sub.names == ["cam03", "cam01"]
    torch.testing.assert_close(sub.K[0], rig.K[2])
    with pytest.raises(CalibrationError, match="cam99"):
        rig.select(["cam99"])
    r32 = rig.to(dtype=torch.float32)
    assert r32.K.dtype == torch.float32 and r32.sizes.dtype == torch.long


def test_with_sizes_scales_projection():
    rig = _rig()
    rig.dist = torch.zeros(4, 5, dtype=torch.float64)
    half = rig.with_sizes(rig.sizes // 2)
    P = _points()[0]
    uv, _ = rig.project(P)
    uv2, _ = half.project(P)
    torch.testing.assert_close(uv2, (uv + 0.5) * 0.5 - 0.5)


def test_in_view():
    rig = ring_rig(2, size=(100, 80))
    P = torch.tensor([[0.0, 0.0, 1.0], [0.0, 50.0, 1.0]], dtype=torch.float64)
    uv, z = rig.project(P)
    m = rig.in_view(uv, z)
    assert m[:, 0].all() and not m[:, 1].any()


def test_shape_error():
    rig = _rig()
    with pytest.raises(ShapeError, match=r"points: expected shape"):
        rig.project(torch.zeros(5, 2, dtype=torch.float64))


@pytest.mark.parametrize("mutate,match", [
    (lambda r: r.R.__setitem__(1, r.R[1] * 1.1), "cam02.*not orthonormal"),
    (lambda r: r.R.__setitem__(2, -r.R[2]), "cam03.*det = -1"),
    (lambda r: r.K.__setitem__((0, 0, 0), -5.0), "cam01.*focal length must be positive"),
    (lambda r: r.K.__setitem__((3, 0, 2), 5000.0), "cam04.*principal point"),
    (lambda r: r.t.__setitem__(0, r.t[0] * 1000), "cam01.*millimetres read as metres"),
    (lambda r: r.names.__setitem__(1, "cam01"), "duplicate camera name 'cam01'"),
])
def test_validate_messages(mutate, match):
    rig = _rig()
    mutate(rig)
    with pytest.raises(CalibrationError, match=match) as e:
        rig.validate("calib.toml")
    assert str(e.value).startswith("calib.toml")


def test_validate_good_rig_has_no_error():
    assert _rig().validate("x") == []
