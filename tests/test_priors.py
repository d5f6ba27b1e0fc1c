"""Soft hinges (torchmocap.track.terms): the block normal equations against jacrev, and the geometry."""
from __future__ import annotations

import math

import roma
import torch

from torchmocap.synthetic.procedural import procedural_body
from torchmocap.track import apply_increment, segment_centroids
from torchmocap.names import NUM_SEGMENTS, SEGMENT_INDEX
from torchmocap.track.terms import hinge_angles, hinge_cost, hinge_terms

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


def test_pipeline_hinges_for_knees_and_elbows():
    """track.terms.knee_hinge_weight / track.terms.elbow_hinge_weight give thigh->shank and upper arm->forearm
    pairs about the proximal segment's medio-lateral rest axis (its anatomical frame's Y); an
    elbow flexed about that axis costs nothing, a forearm turned about its long axis costs."""
    from torchmocap.body import load_repository
    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline

    model = load_repository().model(0).to(dtype=F64)
    pairs, axes, w = Pipeline(load_config(None, ["track.terms.knee_hinge_weight=5", "track.terms.elbow_hinge_weight=7"]),
                              progress=False).hinges(model)
    si = SEGMENT_INDEX
    assert pairs.tolist() == [[si["left_thigh"], si["left_shank"]], [si["right_thigh"], si["right_shank"]],
                              [si["left_upper_arm"], si["left_forearm"]], [si["right_upper_arm"], si["right_forearm"]]]
    assert w.tolist() == [5.0, 5.0, 7.0, 7.0]
    torch.testing.assert_close(axes, model.rest_frames[pairs[:, 0], :3, 1].to(axes))
    only_elbows = Pipeline(load_config(None, ["track.terms.knee_hinge_weight=0"]), progress=False).hinges(model)
    assert only_elbows[0].tolist() == pairs[2:].tolist()
    assert Pipeline(load_config(None, ["track.terms.knee_hinge_weight=0", "track.terms.elbow_hinge_weight=0"]),
                    progress=False).hinges(model) is None
    # flex the left elbow by 60 deg about the hinge axis, about the elbow joint: free
    T = torch.eye(4, dtype=F64).repeat(1, S, 1, 1)
    fo = si["left_forearm"]
    a = axes[2].to(F64)
    R = roma.rotvec_to_rotmat(math.radians(60) * a)
    T[0, fo, :3, :3] = R
    assert float(hinge_cost(T, pairs.cpu(), axes.to(F64), w.to(F64))) < 1e-20
    # pronate it by 40 deg about the forearm's long axis (its frame's Z): 4 sin^2(20 deg) * 7
    z = model.rest_frames[fo, :3, 2].to(F64)
    T[0, fo, :3, :3] = R @ roma.rotvec_to_rotmat(math.radians(40) * z)
    cost = float(hinge_cost(T, pairs.cpu(), axes.to(F64), w.to(F64)))
    phi = float(hinge_angles(T, pairs.cpu(), axes.to(F64))[0, 2])
    assert math.isclose(cost, 7 * 4 * math.sin(phi / 2) ** 2, rel_tol=1e-6), (cost, phi)
    assert phi > math.radians(30)  # a twist about an axis not quite perpendicular to a


def test_pipeline_wrist_spring_holds_the_whole_hand_rotation():
    """track.terms.wrist_weight ties two axes (X and Y of the forearm's anatomical frame) between forearm
    and hand: a hand turned by phi about the forearm's long axis Z turns both (cost
    2 w 4 sin^2(phi/2)), one turned about X turns only Y (w 4 sin^2(phi/2)); no turn, no cost."""
    from torchmocap.body import load_repository
    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline

    model = load_repository().model(0).to(dtype=F64)
    cfg = load_config(None, ["track.terms.knee_hinge_weight=0", "track.terms.elbow_hinge_weight=0", "track.terms.wrist_weight=3"])
    pairs, axes, w = Pipeline(cfg, progress=False).hinges(model)
    si = SEGMENT_INDEX
    fl, hl = si["left_forearm"], si["left_hand"]
    fr, hr = si["right_forearm"], si["right_hand"]
    assert pairs.tolist() == [[fl, hl], [fl, hl], [fr, hr], [fr, hr]]
    assert w.tolist() == [3.0] * 4
    frames = model.rest_frames[:, :3, :3]
    torch.testing.assert_close(axes, torch.stack([frames[fl, :, 0], frames[fl, :, 1],
                                                  frames[fr, :, 0], frames[fr, :, 1]]).to(axes))
    T = torch.eye(4, dtype=F64).repeat(1, S, 1, 1)
    P, A, W = pairs.cpu(), axes.to(F64), w.to(F64)
    assert float(hinge_cost(T, P, A, W)) < 1e-24
    phi = math.radians(35)
    for col, factor in ((2, 2.0), (0, 1.0)):
        Tk = T.clone()
        Tk[0, hl, :3, :3] = roma.rotvec_to_rotmat(phi * frames[fl, :, col].to(F64))
        assert math.isclose(float(hinge_cost(Tk, P, A, W)), factor * 3 * 4 * math.sin(phi / 2) ** 2, rel_tol=1e-6)


def test_limit_normal_equations_match_jacrev():
    """The joint-limit term's J^T J, J^T r and cost against jacrev of its residual
    ``sqrt(w) max(0, c - (R_p a) . (R_d b))``, with one limit active and one not."""
    from torchmocap.track.terms import limit_cost, limit_terms

    body = procedural_body(300)
    B = 2
    poses = _poses(B, 1)
    g0 = torch.Generator().manual_seed(5)
    a = torch.nn.functional.normalize(torch.randn(2, 3, generator=g0, dtype=F64), dim=-1)
    b = torch.nn.functional.normalize(torch.randn(2, 3, generator=g0, dtype=F64), dim=-1)
    up = torch.einsum("bkij,kj->bki", poses[:, KNEES[:, 0], :3, :3], a)
    ud = torch.einsum("bkij,kj->bki", poses[:, KNEES[:, 1], :3, :3], b)
    dots = (up * ud).sum(-1)
    c = dots[0] + torch.tensor([0.2, -0.2], dtype=F64)  # sample 0: the first limit active, the second not
    w = torch.tensor([3.0, 0.5], dtype=F64)
    cen = segment_centroids(body.points, body.labels)

    def f(delta):
        cc = torch.einsum("bsij,sj->bsi", poses[..., :3, :3], cen) + poses[..., :3, 3]
        new = apply_increment(poses, delta, cc)
        u_p = torch.einsum("bkij,kj->bki", new[:, KNEES[:, 0], :3, :3], a)
        u_d = torch.einsum("bkij,kj->bki", new[:, KNEES[:, 1], :3, :3], b)
        return (c - (u_p * u_d).sum(-1)).clamp(min=0) * w.sqrt()

    d0 = torch.zeros(B, S, 6, dtype=F64)
    Jr = torch.func.jacrev(f)(d0)
    Jr = torch.stack([Jr[k, :, k].reshape(Jr.shape[1], 6 * S) for k in range(B)])
    r = f(d0)
    assert float(r[0, 0]) > 0.1 and float(r[0, 1]) == 0.0
    JtJ, g, cost = limit_terms(poses, KNEES, a, b, c, w)
    torch.testing.assert_close(JtJ, Jr.transpose(1, 2) @ Jr, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(g, (Jr.transpose(1, 2) @ r[..., None])[..., 0], atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(cost, (r ** 2).sum(-1), atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(limit_cost(poses, KNEES, a, b, c, w), cost)


def test_pipeline_limits_follow_the_kinematic_flexion_angle():
    """Pipeline.limits: at the knees and elbows, the term is zero exactly when the flexion that
    torchmocap.kinematics reads (its own Cardan decomposition) is above the configured minimum,
    and its residual is sin(min) - sin(flexion) (to 1 %: the dot product also carries the
    decomposition's small ab/adduction when the two rest frames differ, as at the elbow)."""
    from torchmocap.body import load_repository
    from torchmocap.config import load_config
    from torchmocap.synthetic.procedural import forward_kinematics
    from torchmocap.kinematics import angles_from_poses
    from torchmocap.pipeline import Pipeline
    from torchmocap.track.terms import limit_cost

    model = load_repository().model(0).to(dtype=F64)
    cfg = load_config(None, ["track.terms.limit_weight=4", "track.terms.knee_min_flexion_deg=-5", "track.terms.elbow_min_flexion_deg=2"])
    lim = Pipeline(cfg, progress=False).limits(model)
    pairs, a, b, c, w = (x.cpu() for x in lim)
    si = SEGMENT_INDEX
    assert pairs.tolist() == [[si["left_thigh"], si["left_shank"]], [si["right_thigh"], si["right_shank"]],
                              [si["left_upper_arm"], si["left_forearm"]], [si["right_upper_arm"], si["right_forearm"]]]
    assert Pipeline(load_config(None, []), progress=False).limits(model) is None
    frames = model.rest_frames.to(F64)
    lows = {"knee": -5.0, "elbow": 2.0}
    seen = {"above": 0, "below": 0}
    for k, (p, d) in enumerate(pairs.tolist()):
        joint = ("left_" if k % 2 == 0 else "right_") + ("knee" if k < 2 else "elbow")
        for turn in range(-60, 61, 15):  # about the proximal segment's flexion axis
            R = torch.eye(3, dtype=F64).repeat(1, S, 1, 1)
            R[0, d] = roma.rotvec_to_rotmat(math.radians(turn) * frames[p, :3, 1])
            T = forward_kinematics(R, torch.zeros(1, 3, dtype=F64), model.joints.to(F64))
            flex = float(angles_from_poses(T, frames, [joint])[0, 0, 0])
            one = torch.zeros(4, dtype=F64)
            one[k] = 4.0
            cost = float(limit_cost(T, pairs, a, b, c, one))
            lo = lows[joint.split("_")[1]]
            expected = 4.0 * max(0.0, math.sin(math.radians(lo)) - math.sin(math.radians(flex))) ** 2
            assert math.isclose(cost, expected, rel_tol=1e-2, abs_tol=1e-12), (joint, turn, flex, cost, expected)
            seen["above" if flex > lo else "below"] += 1
    assert seen["above"] > 10 and seen["below"] > 5
