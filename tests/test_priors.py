"""Soft hinges (torchmocap.priors): the block normal equations against jacrev, and the geometry."""
from __future__ import annotations

import math

import roma
import torch

from torchmocap.icp import apply_increment, segment_centroids, procedural_body
from torchmocap.names import NUM_SEGMENTS, SEGMENT_INDEX
from torchmocap.priors import hinge_angles, hinge_cost, hinge_terms

F64 = torch.float64
S = NUM_SEGMENTS
KNEES = torch.tensor([[SEGMENT_INDEX["left_thigh"], SEGMENT_INDEX["left_shank"]],
                      [SEGMENT_INDEX["right_thigh"], SEGMENT_INDEX["right_shank"]]])
AXES = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]], dtype=F64)


def _poses(B, seed):
    g = torch.Generator().manual_seed(seed)
    T = torch.eye(4, dtype=F64).repeat(B, S, 1, 1)
    T[..., :3, :3] = roma.rotvec_to_rotmat(torch.randn(B, S, 3, generator=g, dtype=F64))
    T[..., :3, 3] = torch.randn(B, S, 3, generator=g, dtype=F64)
    return T


def test_hinge_normal_equations_match_jacrev():
    body = procedural_body(300)
    B = 2
    poses = _poses(B, 0)
    w = torch.tensor([3.0, 0.5], dtype=F64)
    cen = segment_centroids(body.points, body.labels)

    def f(delta):
        c = torch.einsum("bsij,sj->bsi", poses[..., :3, :3], cen) + poses[..., :3, 3]
        new = apply_increment(poses, delta, c)
        u_p = torch.einsum("bkij,kj->bki", new[:, KNEES[:, 0], :3, :3], AXES)
        u_c = torch.einsum("bkij,kj->bki", new[:, KNEES[:, 1], :3, :3], AXES)
        return ((u_p - u_c) * w.sqrt()[None, :, None]).reshape(B, -1)

    d0 = torch.zeros(B, S, 6, dtype=F64)
    Jr = torch.func.jacrev(f)(d0)
    Jr = torch.stack([Jr[b, :, b].reshape(Jr.shape[1], 6 * S) for b in range(B)])
    r = f(d0)
    JtJ, g, cost = hinge_terms(poses, KNEES, AXES, w)
    torch.testing.assert_close(JtJ, Jr.transpose(1, 2) @ Jr, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(g, (Jr.transpose(1, 2) @ r[..., None])[..., 0], atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(cost, (r ** 2).sum(-1), atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(hinge_cost(poses, KNEES, AXES, w), cost)


def test_flexion_is_free_and_other_rotations_cost():
    """A shank flexed about the hinge axis costs nothing; turned by phi about the long axis, the
    cost is 4 sin^2(phi / 2) and hinge_angles reads phi."""
    T = torch.eye(4, dtype=F64).repeat(1, S, 1, 1)
    base = roma.rotvec_to_rotmat(torch.tensor([0.3, -0.2, 1.0], dtype=F64))
    T[..., :3, :3] = base
    thigh, shank = KNEES[0]
    w = torch.tensor([1.0, 0.0], dtype=F64)
    flex = T.clone()
    flex[0, shank, :3, :3] = base @ roma.rotvec_to_rotmat(torch.tensor([0.0, math.radians(70), 0.0], dtype=F64))
    assert float(hinge_cost(flex, KNEES, AXES, w)) < 1e-24
    phi = math.radians(25)
    twist = flex.clone()
    twist[0, shank, :3, :3] = flex[0, shank, :3, :3] @ roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, phi], dtype=F64))
    # the axis after flexion about y stays y: a twist about the shank's z turns it by phi
    assert math.isclose(float(hinge_cost(twist, KNEES, AXES, w)), 4 * math.sin(phi / 2) ** 2, rel_tol=1e-12)
    assert math.isclose(float(hinge_angles(twist, KNEES, AXES)[0, 0]), phi, rel_tol=1e-9)
