"""The first frames of a track (:mod:`torchmocap.track.start`): the fit score against analytic
cases, the choice of the candidates to keep alive, and the tracker started from a pose turned by
180 degrees, from a mirrored pose (left and right limbs swapped), and on a body whose front and
back cannot be told apart (flagged, not silently chosen)."""
from __future__ import annotations

import math

import roma
import torch

from torchmocap.names import SEGMENT_INDEX, SEGMENTS
from torchmocap.synthetic.procedural import forward_kinematics, procedural_body
from torchmocap.track import Tracker
from torchmocap.track.geometry import transform_points
from torchmocap.track.start import angle_between, fit_score, headings, pick_candidates

from _track_options import track_options

F64 = torch.float64
S = len(SEGMENTS)


def _pose(yaw_deg: float, knee_deg: float = 0.0, T: int = 1) -> torch.Tensor:
    """(T, S, 4, 4) a procedural pose: the body turned by ``yaw_deg`` at (1, -0.5), the left knee
    and hip flexed by ``knee_deg`` (a step: the thigh forward, the shank back)."""
    R = torch.eye(3, dtype=F64).expand(T, S, 3, 3).clone()
    R[:, 0] = roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, math.radians(yaw_deg)], dtype=F64))
    if knee_deg:
        # about -Y: positive angles lift the thigh forward (+X); the shank folds back
        R[:, SEGMENT_INDEX["left_thigh"]] = roma.rotvec_to_rotmat(torch.tensor([0.0, -math.radians(knee_deg), 0.0], dtype=F64))
        R[:, SEGMENT_INDEX["left_shank"]] = roma.rotvec_to_rotmat(torch.tensor([0.0, math.radians(knee_deg), 0.0], dtype=F64))
    body = procedural_body(3000, seed=1)
    return forward_kinematics(R, torch.tensor([[1.0, -0.5, 0.0]], dtype=F64).expand(T, 3), body.joints)


def _heading_error_deg(res, yaw_deg: float) -> float:
    h = headings(res.poses.reshape(-1, S, 4, 4))
    return max(math.degrees(angle_between(float(x), math.radians(yaw_deg))) for x in h)


# ---------------------------------------------------------------------------------- the score
def test_fit_score_of_single_points_is_the_truncated_squared_distance():
    # one model point on the pelvis, one hull point: both terms are min(d, tau)^2
    pts = torch.zeros(1, 3, dtype=F64)
    lab = torch.zeros(1, dtype=torch.long)
    hull = torch.tensor([[0.0, 0.0, 0.0]], dtype=F64)
    poses = torch.eye(4, dtype=F64).expand(3, S, 4, 4).clone()
    poses[1, :, 0, 3] = 0.03  # 3 cm away: 2 * 0.03^2
    poses[2, :, 0, 3] = 0.30  # beyond tau: 2 * tau^2
    s = fit_score(pts, lab, poses, hull, tau=0.05)
    torch.testing.assert_close(s, torch.tensor([0.0, 2 * 0.03 ** 2, 2 * 0.05 ** 2], dtype=F64))
    # a non-finite pose scores inf, an empty hull too
    poses[1, 3, 0, 0] = math.nan
    assert math.isinf(float(fit_score(pts, lab, poses, hull)[1]))
    assert torch.isinf(fit_score(pts, lab, poses, hull[:0])).all()


def test_fit_score_counts_the_unexplained_hull():
    # a model that covers half the hull: the solver's cost over kept pairs would be 0, the score
    # charges tau^2 for every hull point left far away
    body = procedural_body(2000, seed=1)
    poses = torch.eye(4, dtype=F64).expand(1, S, 4, 4)
    hull = transform_points(poses, body.points, body.labels)[0]
    far = torch.tensor([5.0, 0.0, 0.0], dtype=F64)
    s_same = fit_score(body.points, body.labels, poses, hull)
    s_more = fit_score(body.points, body.labels, poses, torch.cat([hull, hull + far]), max_points=10_000)
    assert float(s_same) < 1e-12
    torch.testing.assert_close(s_more, torch.tensor([0.5 * 0.05 ** 2], dtype=F64), atol=1e-9, rtol=0)


def test_pick_candidates_keeps_the_best_and_the_best_facing_away():
    h = torch.tensor([0.0, 0.3, 3.0, -2.9, 1.0])
    assert pick_candidates(torch.tensor([1.0, 2.0, 5.0, 4.0, 3.0]), h) == [0, 3]  # -2.9 rad: 166 deg away
    assert pick_candidates(torch.tensor([1.0, 2.0, math.inf, math.inf, 3.0]), h) == [0]  # nothing facing away
    assert pick_candidates(torch.full((5,), math.inf), h) == [0]


# ---------------------------------------------------------------------------------- the tracker
def _track(start_poses=None, yaw=100.0, knee=40.0, T=3, **first_frame):
    body = procedural_body(3000, seed=1)
    model = procedural_body(1500, seed=2)
    truth = _pose(yaw, knee, T)
    hull = transform_points(truth, body.points, body.labels)
    o = track_options(first_frame={"init": "hypotheses", **first_frame})
    return Tracker(model.points, model.labels, model.joints, options=o).track(hull, start_poses=start_poses)


def test_a_start_turned_by_180_degrees_is_not_trusted():
    turned = _pose(100.0 + 180.0, 40.0, 3)
    res = _track(start_poses=turned)
    assert res.start["candidates"][0]["source"] == "start pose"
    assert res.start["chosen"] != "start pose" and res.start["decided"] == "fit"
    assert _heading_error_deg(res, 100.0) < 5.0


def test_a_mirrored_start_is_not_trusted():
    # the true pose with the left and right limbs' poses swapped: the left leg starts in the
    # right leg's place and the flexed knee on the wrong side
    truth = _pose(100.0, 40.0, 3)
    mirrored = truth.clone()
    for seg in SEGMENTS:
        if seg.startswith("left_"):
            a, b = SEGMENT_INDEX[seg], SEGMENT_INDEX["right_" + seg[5:]]
            mirrored[:, a], mirrored[:, b] = truth[:, b], truth[:, a]
    res = _track(start_poses=mirrored)
    body = procedural_body(3000, seed=1)
    from torchmocap.track.geometry import joint_predictions

    gt = joint_predictions(truth, body.joints)[0]
    err = (res.joint_centers - gt).norm(dim=-1)
    assert res.start["chosen"] != "start pose"
    assert float(err.max()) < 0.03, f"max joint error {float(err.max()) * 1000:.0f} mm"


def _symmetric(body):
    """Points and labels of a procedural body made exactly the same turned by 180 degrees about the
    vertical with left and right swapped (its feet removed, every point joined by its image)."""
    swap = torch.arange(S)
    for seg in SEGMENTS:
        if seg.startswith("left_"):
            a, b = SEGMENT_INDEX[seg], SEGMENT_INDEX["right_" + seg[5:]]
            swap[a], swap[b] = b, a
    keep = (body.labels != SEGMENT_INDEX["left_foot"]) & (body.labels != SEGMENT_INDEX["right_foot"])
    p, lab = body.points[keep], body.labels[keep]
    image = p * torch.tensor([-1.0, -1.0, 1.0], dtype=p.dtype)
    return torch.cat([p, image]), torch.cat([lab, swap[lab]])


def test_a_body_without_front_or_back_is_flagged_not_chosen_silently():
    # no feet, no step, and each body the same seen from the front and from behind (left and
    # right swapped): no score can choose, so the window's frames must be flagged
    body = procedural_body(1500, seed=1)
    model = procedural_body(800, seed=2)
    hp, hl = _symmetric(body)
    mp, ml = _symmetric(model)
    truth = _pose(100.0, 0.0, 4)
    hull = transform_points(truth, hp, hl)
    o = track_options(first_frame={"init": "hypotheses", "window": 4, "min_margin": 0.05})
    res = Tracker(mp, ml, model.joints, options=o).track(hull)
    assert res.start["decided"] == "ambiguous", res.start
    assert res.start["window"] == 4 and res.start["margin"] < 0.05
    assert any("ambiguous" in w and "frames 0-3" in w for w in res.warnings)
    # whichever was kept, it is one of the two mirror images, not a sideways fit
    err = min(_heading_error_deg(res, 100.0), _heading_error_deg(res, 280.0))
    assert err < 5.0


def test_the_window_follows_both_until_the_scores_separate():
    # a decisive first frame (a bent knee, the feet) ends the window at once: one frame followed
    res = _track(T=3)
    assert res.start["window"] == 1 and res.start["margin"] >= 0.1
    # a margin that is never enough: both followed over the whole window, the better one kept
    res = _track(T=3, decisive_margin=1e9, window=3)
    assert res.start["window"] == 3 and res.start["decided"] == "fit"
    assert _heading_error_deg(res, 100.0) < 5.0
