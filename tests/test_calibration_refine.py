"""Calibration refinement from multi-view points (torchmocap.calibration.refine) and its pieces."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from torchmocap.calibration.refine import (CALIBRATION_LANDMARKS, landmark_correspondences, refine_rotations,
                                           reprojection_stats)
from torchmocap.cameras import ring_rig, triangulate_rays
from torchmocap.errors import TorchmocapError

F64 = torch.float64


def _points(n: int, seed: int) -> torch.Tensor:
    """n points in a person-sized box around the origin (x, y in +-0.4 m, z in 0..1.8 m)."""
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 3, generator=g, dtype=F64)
    return p * torch.tensor([0.8, 0.8, 1.8], dtype=F64) - torch.tensor([0.4, 0.4, 0.0], dtype=F64)


def _angle_deg(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    """(C,) angles between two sets of rotations, degrees."""
    tr = (Ra.transpose(-1, -2) @ Rb).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1)))


def _observe(rig, X, noise_px: float, seed: int):
    uv, _ = rig.project(X)  # (C, N, 2)
    g = torch.Generator().manual_seed(seed)
    return uv + noise_px * torch.randn(uv.shape, generator=g, dtype=F64)


def test_rotated_turns_about_the_centre_and_shifts_the_image_by_f_tan():
    rig = ring_rig(4, dtype=F64)
    a = 0.01
    turned = rig.rotated(torch.tensor([[0.0, a, 0.0], [a, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, a]], dtype=F64))
    torch.testing.assert_close(turned.centers, rig.centers, atol=1e-12, rtol=0)
    torch.testing.assert_close(turned.K, rig.K)
    # the point on camera c's optical axis, 3 m ahead, moves by f tan(a) (right for a +y turn, up for +x)
    axis_pts = rig.centers + 3.0 * rig.R[:, 2, :]  # row 2 of R is the optical axis in the world
    f, cx, cy = rig.K[0, 0, 0], rig.K[0, 0, 2], rig.K[0, 1, 2]
    uv = torch.stack([turned.select([c]).project(axis_pts[c:c + 1])[0][0, 0] for c in range(4)])
    shift = f * math.tan(a)
    torch.testing.assert_close(uv[0], torch.stack([cx + shift, cy]), atol=1e-9, rtol=0)
    torch.testing.assert_close(uv[1], torch.stack([cx, cy - shift]), atol=1e-9, rtol=0)
    torch.testing.assert_close(uv[2], torch.stack([cx, cy]), atol=1e-9, rtol=0)
    torch.testing.assert_close(uv[3], torch.stack([cx, cy]), atol=1e-9, rtol=0)  # roll keeps the centre


def test_triangulate_rays_matches_opencv():
    rig = ring_rig(4, dtype=F64).select([0, 1])  # 90 degrees apart
    X = _points(50, seed=0)
    uv, _ = rig.project(X)
    origins, dirs = rig.pixel_to_ray(uv)
    ours = triangulate_rays(origins, dirs, torch.ones(2, 50, dtype=F64))
    P = [(rig.K[c] @ torch.cat([rig.R[c], rig.t[c, :, None]], 1)).numpy() for c in range(2)]
    h = cv2.triangulatePoints(P[0], P[1], uv[0].numpy().T, uv[1].numpy().T)
    cv = (h[:3] / h[3]).T
    np.testing.assert_allclose(ours.numpy(), cv, atol=1e-9)
    np.testing.assert_allclose(ours.numpy(), X.numpy(), atol=1e-9)


def test_refinement_recovers_turned_cameras():
    truth = ring_rig(4, size=(1080, 1920), fov_deg=35.0, dtype=F64)
    X = _points(400, seed=1)
    obs = _observe(truth, X, noise_px=1.0, seed=2)
    # the calibration we were given: cameras 0 and 2 turned by 0.5 and 0.3 degrees (about 12 and 7 px)
    wrong = torch.zeros(4, 3, dtype=F64)
    wrong[0] = torch.deg2rad(torch.tensor([0.1, 0.48, 0.1], dtype=F64))
    wrong[2] = torch.deg2rad(torch.tensor([-0.2, 0.2, 0.1], dtype=F64))
    given = truth.rotated(wrong)
    w = torch.ones(4, 400, dtype=F64)
    ref = refine_rotations(obs, w, given)
    assert float(ref.bias_before.norm(dim=1).max()) > 5.0
    assert float(ref.bias_after.norm(dim=1).max()) < 0.3
    assert float(ref.rms_after.max()) < 1.6  # ~ the 1 px noise (x, y), against >8 px before
    assert float(ref.rms_before.max()) > 8.0
    # The turns are determined up to a slide of the whole scene (a 1 cm slide at 4 m is 0.14
    # degree for every camera), which the prior keeps small: the refined cameras see the true
    # points as the true cameras do, up to one common translation.
    from torchmocap.calibration.refine import _triangulate

    X_true = _triangulate(truth, obs, w)  # what the true cameras make of the noisy pixels
    X_ref = _triangulate(ref.rig, obs, w)
    shift = (X_ref - X_true).mean(0)
    assert float(shift.norm()) < 0.03
    assert float((X_ref - X_true - shift).norm(dim=1).max()) < 0.001
    X_given = _triangulate(given, obs, w)
    assert float((X_given - X_true - (X_given - X_true).mean(0)).norm(dim=1).max()) > 0.004
    err = _angle_deg(ref.rig.R, truth.R)
    assert float(err.max()) < 0.3 * 0.5, err  # from up to 0.5 deg off
    torch.testing.assert_close(ref.rig.centers, given.centers, atol=1e-12, rtol=0)
    torch.testing.assert_close(ref.degrees, _angle_deg(ref.rig.R, given.R), atol=1e-6, rtol=0)
    assert ref.num_points == 400


def test_refinement_leaves_a_consistent_rig_alone_and_shrugs_off_outliers():
    truth = ring_rig(4, size=(1080, 1920), fov_deg=35.0, dtype=F64)
    X = _points(300, seed=3)
    obs = _observe(truth, X, noise_px=1.0, seed=4)
    w = torch.ones(4, 300, dtype=F64)
    ref = refine_rotations(obs, w, truth)
    assert float(ref.degrees.max()) < 0.03  # 0.9 px at f = 1712 px, from 1 px noise
    # 5 % of the observations 150 px wrong in one camera (a mis-detected landmark)
    bad = obs.clone()
    bad[1, ::20] += torch.tensor([150.0, -90.0], dtype=F64)
    ref_bad = refine_rotations(bad, w, truth)
    assert float(ref_bad.degrees.max()) < 0.08
    plain = refine_rotations(bad, w, truth, robust_px=1e6)  # least squares is pulled further
    assert float(plain.degrees.max()) > 2 * float(ref_bad.degrees.max())


def test_refinement_ignores_unseen_points_and_needs_enough_of_them():
    truth = ring_rig(3, dtype=F64)
    X = _points(40, seed=5)
    obs = _observe(truth, X, 0.5, seed=6)
    w = torch.ones(3, 40, dtype=F64)
    w[1:, :30] = 0  # 30 points seen by one camera only: dropped
    obs[1:, :30] = 1e6  # and their values never used
    ref = refine_rotations(obs, w, truth)
    assert ref.num_points == 10
    assert torch.isfinite(ref.rig.R).all()
    with pytest.raises(TorchmocapError, match="need 6"):
        refine_rotations(obs[:, :32], w[:, :32], truth)


def test_reprojection_stats_zero_for_exact_observations():
    rig = ring_rig(4, dtype=F64)
    uv, _ = rig.project(_points(20, seed=7))
    bias, rms = reprojection_stats(rig, uv, torch.ones(4, 20, dtype=F64))
    assert float(bias.abs().max()) < 1e-6 and float(rms.max()) < 1e-6  # the ridge term of the solve


def _blazepose(rig, seed: int):
    """33 landmark positions of a standing person and their pixels in every camera."""
    g = torch.Generator().manual_seed(seed)
    X = torch.zeros(33, 3, dtype=F64)
    X[:, 2] = torch.linspace(1.7, 0.05, 33, dtype=F64)
    X[:, 0] = 0.05 * torch.randn(33, generator=g, dtype=F64)
    from torchmocap.landmarks import _SWAP

    sides = torch.zeros(33, dtype=F64)
    for k in range(33):
        if _SWAP[k] != k:
            sides[k] = 0.15 if k < _SWAP[k] else -0.15
    X[:, 1] = sides
    X[0, 0] = 0.12  # the nose points forward (+x): the subject's left is +y
    X[[7, 8], 0] = 0.0  # ears behind the nose
    uv, _ = rig.project(X)
    return X, uv


def test_landmark_correspondences_undo_a_left_right_swap():
    from torchmocap.landmarks import _SWAP

    rig = ring_rig(4, dtype=F64)
    T = 3
    px, vis, truth = [], [], []
    for t in range(T):
        _, uv = _blazepose(rig, seed=t)
        truth.append(uv)
        p = uv.clone()
        if t == 1:
            p[2] = uv[2, _SWAP]  # BlazePose swapped left and right in camera 2
        px.append(p)
        vis.append(torch.ones(4, 33, dtype=F64))
    px, vis = torch.stack(px), torch.stack(vis)
    vis[2, 3] = 0.0  # frame 2: camera 3 lost the person
    P, W, used = landmark_correspondences(px, vis, rig, landmarks=tuple(range(33)))
    assert used == [0, 1, 2]
    assert P.shape == (4, 99, 2) and W.shape == (4, 99)
    expected = torch.cat(truth, 1)  # (C, 99, 2)
    seen = W > 0
    torch.testing.assert_close(P[seen], expected[seen], atol=1e-9, rtol=0)
    assert not bool(seen[3, 66:].any())
    # the default keeps the 20 limb landmarks (no face, no hips)
    P20, W20, _ = landmark_correspondences(px, vis, rig)
    assert P20.shape == (4, 60, 2)
    keep = [t * 33 + k for t in range(3) for k in CALIBRATION_LANDMARKS]
    torch.testing.assert_close(P20, P[:, keep])
    assert len(CALIBRATION_LANDMARKS) == 20 and not set(CALIBRATION_LANDMARKS) & {0, 7, 8, 23, 24}
