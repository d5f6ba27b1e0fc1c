"""Soft-joint articulated ICP: Jacobians, exact recovery, soft vs hard joints, tracking."""
from __future__ import annotations

import math

import pytest
import roma
import torch

from torchmocap.utils import torch_threads
from torchmocap.track.correspond import Correspondences
from torchmocap.errors import ConfigError, ShapeError
from torchmocap.synthetic.procedural import forward_kinematics, procedural_body
from torchmocap.track import (
    anchor_terms,
    Tracker,
    apply_increment,
    consistent_chain,
    jacobian,
    joint_predictions,
    normal_equations,
    residuals,
    segment_centroids,
    solve_pose,
    transform_points,
)
from torchmocap.track.options import FirstFrameOptions, SolveOptions
from _track_options import solve_options, term_options, track_options
from torchmocap.names import NUM_JOINTS, NUM_SEGMENTS, SEGMENT_INDEX

F64 = torch.float64
S = NUM_SEGMENTS


@pytest.fixture(autouse=True)
def _one_thread():
    # The solver's small kernels run faster on one thread on a shared machine.
    with torch_threads(1):
        yield


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def _random_pose(body, B: int, seed: int, spread: float = 0.15) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    rv = torch.randn(B, S, 3, generator=g, dtype=F64) * spread
    root = torch.randn(B, 3, generator=g, dtype=F64) * 0.3
    return forward_kinematics(roma.rotvec_to_rotmat(rv), root, body.joints)


def _perturb(body, poses: torch.Tensor, seed: int, angle_deg: float = 10.0, shift: float = 0.05) -> torch.Tensor:
    """Turn every segment by ``angle_deg`` about a random axis through its centroid and shift the
    whole body by ``shift`` metres in a random direction."""
    B = poses.shape[0]
    g = torch.Generator().manual_seed(seed)
    ax = _unit(torch.randn(B, S, 3, generator=g, dtype=F64))
    d = _unit(torch.randn(B, 1, 3, generator=g, dtype=F64)).expand(B, S, 3)
    cen = segment_centroids(body.points, body.labels)
    c = torch.einsum("bsij,sj->bsi", poses[..., :3, :3], cen) + poses[..., :3, 3]
    return apply_increment(poses, torch.cat([ax * math.radians(angle_deg), d * shift], -1), c)


def _walking(T: int, yaw: float = 0.5):
    """Local rotations (T, S, 3, 3) and root translations (T, 3) of a walking-like motion."""
    t = torch.arange(T, dtype=F64) / 30.0
    ph = 2 * math.pi * t
    rv = torch.zeros(T, S, 3, dtype=F64)
    hip = math.radians(25) * torch.sin(ph)
    si = SEGMENT_INDEX
    rv[:, si["left_thigh"], 1] = -hip
    rv[:, si["right_thigh"], 1] = hip
    rv[:, si["left_shank"], 1] = math.radians(15) * (1 + torch.sin(ph - 1.0))
    rv[:, si["right_shank"], 1] = math.radians(15) * (1 + torch.sin(ph + math.pi - 1.0))
    rv[:, si["left_upper_arm"], 1] = 0.8 * hip
    rv[:, si["right_upper_arm"], 1] = -0.8 * hip
    rv[:, si["left_forearm"], 1] = -math.radians(15)
    rv[:, si["right_forearm"], 1] = -math.radians(15)
    rv[:, si["trunk"], 2] = -math.radians(5) * torch.sin(ph)
    R = roma.rotvec_to_rotmat(rv)
    Rz = roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, yaw], dtype=F64))
    R[:, 0] = Rz @ R[:, 0]
    root = torch.stack([1.2 * t, 0.3 + 0 * t, 0.02 * torch.cos(2 * ph)], -1) @ Rz.T
    return R, root


def _random_problem(body, B: int, binary_weights: bool):
    """Poses with broken joints (non-zero joint residuals), random pairs and joint weights."""
    M = body.points.shape[0]
    g = torch.Generator().manual_seed(0)
    poses = _random_pose(body, B, seed=1, spread=0.4)
    poses = apply_increment(poses, 0.05 * torch.randn(B, S, 6, generator=g, dtype=F64), torch.zeros(B, S, 3, dtype=F64))
    P = M + 50
    src = torch.randint(0, M, (B, P), generator=g)
    tgt = torch.randn(B, P, 3, generator=g, dtype=F64)
    weight = (torch.rand(B, P, generator=g) > 0.2).to(F64) if binary_weights else torch.rand(B, P, generator=g, dtype=F64)
    corr = Correspondences(src=src, tgt=tgt, weight=weight, dist=torch.zeros(B, P, dtype=F64))
    jw = torch.rand(NUM_JOINTS, generator=g, dtype=F64) * 10
    return poses, corr, jw


# ----------------------------------------------------------------------------------------------


def test_forward_kinematics_joints_agree():
    body = procedural_body(600)
    poses = _random_pose(body, 3, seed=0, spread=0.5)
    a_p, a_c = joint_predictions(poses, body.joints)
    torch.testing.assert_close(a_p, a_c, atol=1e-12, rtol=0)


def test_analytic_jacobian_matches_jacrev():
    body = procedural_body(400, seed=3)
    B = 2
    poses, corr, jw = _random_problem(body, B, binary_weights=True)
    args = (body.points, body.labels, corr, body.joints, None, 2.0, jw)

    def f(delta):
        return residuals(delta, poses, *args)

    d0 = torch.zeros(B, S, 6, dtype=F64)
    Jr = torch.func.jacrev(f)(d0)  # (B, R, B, S, 6): samples are independent
    Jr = torch.stack([Jr[b, :, b].reshape(Jr.shape[1], 6 * S) for b in range(B)])
    Ja = jacobian(poses, *args)
    torch.testing.assert_close(Ja, Jr, atol=1e-12, rtol=0)
    # The block-assembled normal equations equal the dense products.
    JtJ, Jtr, cost = normal_equations(poses, *args)
    r = f(d0)
    torch.testing.assert_close(JtJ, Jr.transpose(1, 2) @ Jr, atol=1e-10, rtol=1e-12)
    torch.testing.assert_close(Jtr, (Jr.transpose(1, 2) @ r[..., None])[..., 0], atol=1e-10, rtol=1e-12)
    torch.testing.assert_close(cost, (r**2).sum(-1), atol=1e-10, rtol=1e-12)


def _skinned(body, width: float = 0.06):
    """Blend weights for the procedural body: a point near a joint of its segment shares up to
    half its weight with the segment across that joint (Gaussian in the distance to the joint)."""
    from torchmocap.names import JOINT_PAIRS

    pairs = torch.tensor(JOINT_PAIRS)
    d = (body.points[:, None] - body.joints[None]).norm(dim=-1)  # (M, J)
    lab = body.labels
    mine = (pairs[None, :, 0] == lab[:, None]) | (pairs[None, :, 1] == lab[:, None])
    d = torch.where(mine, d, torch.full_like(d, math.inf))
    dj, j = d.min(1)
    other = torch.where(pairs[j, 0] == lab, pairs[j, 1], pairs[j, 0])
    w = 0.5 * torch.exp(-(dj / width) ** 2)
    w = torch.where(torch.isfinite(dj) & (w > 1e-3), w, torch.zeros_like(w))
    other = torch.where(w > 0, other, lab)
    W = torch.zeros(lab.shape[0], S, dtype=F64)
    W[torch.arange(lab.shape[0]), lab] = 1 - w
    W[torch.arange(lab.shape[0]), other] += w
    return (other, w), W


def test_skinned_normal_equations_match_jacrev():
    # the reference residual poses the points with the body module's linear blend skinning
    from torchmocap.body import lbs

    body = procedural_body(400, seed=3)
    blend, W = _skinned(body)
    assert (blend[1] > 0.1).sum() > 40  # enough blended points to matter
    B = 2
    poses, corr, jw = _random_problem(body, B, binary_weights=False)
    cen = segment_centroids(body.points, body.labels)
    centers = torch.einsum("bsij,sj->bsi", poses[..., :3, :3], cen) + poses[..., :3, 3]
    w_H = 2.0

    def f(delta):
        p = apply_increment(poses, delta, centers)
        y = lbs(p, body.points, W)  # (B, M, 3)
        yy = torch.gather(y, 1, corr.src[..., None].expand(-1, -1, 3))
        r = ((yy - corr.tgt) * (w_H * corr.weight)[..., None].sqrt()).reshape(B, -1)
        a_p, a_c = joint_predictions(p, body.joints)
        rj = ((a_p - a_c) * jw[:, None].sqrt()).reshape(B, -1)
        return torch.cat([r, rj], 1)

    d0 = torch.zeros(B, S, 6, dtype=F64)
    Jr = torch.func.jacrev(f)(d0)
    Jr = torch.stack([Jr[b, :, b].reshape(Jr.shape[1], 6 * S) for b in range(B)])
    r = f(d0)
    JtJ, Jtr, cost = normal_equations(poses, body.points, body.labels, corr, body.joints, None, w_H, jw, blend=blend)
    torch.testing.assert_close(JtJ, Jr.transpose(1, 2) @ Jr, atol=1e-10, rtol=1e-12)
    torch.testing.assert_close(Jtr, (Jr.transpose(1, 2) @ r[..., None])[..., 0], atol=1e-10, rtol=1e-12)
    torch.testing.assert_close(cost, (r ** 2).sum(-1), atol=1e-10, rtol=1e-12)
    # no blend weight: the rigid system
    rigid = (blend[0], torch.zeros_like(blend[1]))
    for a, b in zip(normal_equations(poses, body.points, body.labels, corr, body.joints, None, w_H, jw, blend=rigid),
                    normal_equations(poses, body.points, body.labels, corr, body.joints, None, w_H, jw)):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)


def test_skinned_points_recover_a_skinned_pose():
    # a hull posed by linear blend skinning: the skinned solve recovers the pose exactly, the
    # rigid one cannot fit the blended skin
    from torchmocap.body import lbs

    body = procedural_body(3000)
    blend, W = _skinned(body)
    B = 2
    truth = _random_pose(body, B, seed=2, spread=0.3)
    hull = lbs(truth, body.points, W)
    init = _perturb(body, truth, seed=5, angle_deg=5.0, shift=0.03)
    opt = solve_options(iterations=80, symmetric=True, xtol=1e-10)
    sk = solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=opt, blend=blend)
    rg = solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=opt)
    p_err = (lbs(sk.poses, body.points, W) - hull).norm(dim=-1)
    r_err = roma.rotmat_geodesic_distance(sk.poses[..., :3, :3], truth[..., :3, :3])
    r_rig = roma.rotmat_geodesic_distance(rg.poses[..., :3, :3], truth[..., :3, :3])
    print(f"skinned: point {p_err.max():.2e} m, rot {r_err.max():.2e} rad; rigid rms {rg.rms.max():.2e} m, "
          f"rot {r_rig.max():.2e} rad")
    assert not sk.diverged.any()
    assert p_err.max() < 1e-4 and r_err.max() < 1e-3 and sk.rms.max() < 1e-4
    assert rg.rms.min() > 10 * sk.rms.max() and r_rig.max() > 5 * r_err.max()


def test_exact_recovery_batched_equals_loop():
    body = procedural_body(3000)
    B = 3
    truth = _random_pose(body, B, seed=2)
    hull = transform_points(truth, body.points, body.labels)
    init = _perturb(body, truth, seed=5)
    opt = solve_options(iterations=80, symmetric=True, xtol=1e-10)
    sol = solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=opt)
    t_err = (sol.poses[..., :3, 3] - truth[..., :3, 3]).norm(dim=-1)
    p_err = (transform_points(sol.poses, body.points, body.labels) - hull).norm(dim=-1)
    r_err = roma.rotmat_geodesic_distance(sol.poses[..., :3, :3], truth[..., :3, :3])
    start = roma.rotmat_geodesic_distance(init[..., :3, :3], truth[..., :3, :3])
    print(f"start rot err {start.max():.3f} rad; final point {p_err.max():.2e} m, rot {r_err.max():.2e} rad")
    assert sol.converged.all() and not sol.diverged.any()
    assert p_err.max() < 1e-4 and t_err.max() < 1e-4 and r_err.max() < 1e-3
    assert sol.rms.max() < 1e-4 and sol.joint_mismatch.max() < 1e-4
    # The per-sample path gives the same answers.
    for b in range(B):
        one = solve_pose(body.points, body.labels, body.joints, hull[b:b + 1], init_poses=init[b:b + 1], options=opt)
        torch.testing.assert_close(one.poses[0], sol.poses[b], atol=1e-9, rtol=0)
        assert int(one.iterations[0]) == int(sol.iterations[b])
        assert bool(one.converged[0]) == bool(sol.converged[b])


def test_soft_joints_beat_hard_joints():
    body = procedural_body(3000)
    B = 2
    truth = _random_pose(body, B, seed=4)
    hull = transform_points(truth, body.points, body.labels)
    g = torch.Generator().manual_seed(1)
    # The model's joints are 2 cm off the data's.
    wrong = body.joints + 0.02 * _unit(torch.randn(NUM_JOINTS, 3, generator=g, dtype=F64))
    out = {}
    for name, w in (("soft", 1.0), ("hard", 1e6)):
        sol = solve_pose(body.points, body.labels, wrong, hull, init_poses=truth, options=solve_options(iterations=30), terms=term_options(w_joint=w))
        rot = roma.rotmat_geodesic_distance(sol.poses[..., :3, :3], truth[..., :3, :3])
        out[name] = (sol.rms.mean().item(), rot.mean().item(), sol.joint_mismatch.mean().item())
    print(f"soft: rms {out['soft'][0]:.2e} m, rot err {out['soft'][1]:.2e} rad, mismatch {out['soft'][2]:.3f} m")
    print(f"hard: rms {out['hard'][0]:.2e} m, rot err {out['hard'][1]:.2e} rad, mismatch {out['hard'][2]:.2e} m")
    assert out["soft"][0] < 0.5 * out["hard"][0]
    assert out["soft"][1] < 0.5 * out["hard"][1]
    assert out["hard"][2] < 1e-4 < out["soft"][2]  # hard joints are held, soft ones give


def _walk_data(T: int, n_hull: int = 6000):
    truth_body = procedural_body(n_hull, seed=1)
    R, root = _walking(T)
    truth = forward_kinematics(R, root, truth_body.joints)
    hull = transform_points(truth, truth_body.points, truth_body.labels)
    centres = joint_predictions(truth, truth_body.joints)[0]
    return hull, centres


def test_tracking_walk_with_a_different_model():
    T = 10
    hull, gt = _walk_data(T)
    # A different model: another surface sample, 2 % larger.
    model = procedural_body(3000, seed=2, scale=1.02)
    tracker = Tracker(model.points, model.labels, model.joints, options=track_options())
    res = tracker.track(hull)
    err = (res.joint_centers - gt).norm(dim=-1)
    print(f"joint-centre error: mean {err.mean() * 1000:.1f} mm, max {err.max() * 1000:.1f} mm; rms {res.rms.mean() * 1000:.1f} mm")
    assert res.valid.all() and not res.warnings
    assert res.poses.shape == (T, S, 4, 4) and res.joint_centers.shape == (T, NUM_JOINTS, 3)
    assert err.mean() < 0.01
    # Post-processing makes the chain consistent: both segments meet at the joint centres.
    a_p, a_c = joint_predictions(res.poses, model.joints)
    assert (a_p - a_c).norm(dim=-1).max() < 1e-9 < res.joint_mismatch.max()
    off = (a_p - res.joint_centers).norm(dim=-1)
    print(f"chain joints vs midpoints: mean {off.mean() * 1000:.1f} mm, max {off.max() * 1000:.1f} mm")
    assert off.mean() < 0.005


def _ray_cast_masks(poses: torch.Tensor, rig) -> torch.Tensor:
    """(T, C, H, W) exact masks of the posed ellipsoid body of ``procedural_body`` (scale 1):
    each pixel centre's ray is intersected with every segment's ellipsoid (an independent,
    analytic renderer)."""
    from torchmocap.synthetic.procedural import procedural_ellipsoids

    c0, R0, semi = procedural_ellipsoids()
    W, H = int(rig.sizes[0, 0]), int(rig.sizes[0, 1])
    v, u = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64), indexing="ij")
    o, d = rig.pixel_to_ray(torch.stack([u, v], -1).reshape(1, -1, 2).expand(len(rig), -1, -1))
    out = torch.zeros(poses.shape[0], len(rig), H * W, dtype=torch.bool)
    for t in range(poses.shape[0]):
        c = torch.einsum("sij,sj->si", poses[t, :, :3, :3], c0) + poses[t, :, :3, 3]
        Q = poses[t, :, :3, :3] @ R0
        for s in range(c.shape[0]):  # |o' + l d'| = 1 in the ellipsoid's unit-sphere coordinates
            oo, dd = ((o - c[s]) @ Q[s]) / semi[s], (d @ Q[s]) / semi[s]
            a, b = (dd * dd).sum(-1), 2 * (dd * oo[:, None]).sum(-1)
            disc = b * b - 4 * a * ((oo * oo).sum(-1)[:, None] - 1)
            out[t] |= (disc >= 0) & ((-b + disc.clamp(min=0).sqrt()) > 0)
    return out.reshape(poses.shape[0], len(rig), H, W)


def _carved_walk(num_cameras: int, T: int = 8):
    """The walking ellipsoid body (``procedural_body``, seed 1), ray-cast into a ring of
    ``num_cameras`` 320x240 cameras and carved (1 cm, coarse-to-fine): truth poses, the body,
    the rig, the masks and the hull's surface points."""
    from torchmocap.cameras import ring_rig
    from torchmocap.hull import VoxelGrid, carve_coarse_to_fine, surface_points

    truth_body = procedural_body(6000, seed=1)
    R, root = _walking(T)
    truth = forward_kinematics(R, root, truth_body.joints)
    rig = ring_rig(num_cameras, radius=3.5, height=1.5, size=(320, 240))
    masks = _ray_cast_masks(truth, rig)
    grid = VoxelGrid.from_bounds([-1.2, -1.2, 0.0], [1.2, 1.2, 2.0], 0.01)
    sp = surface_points(carve_coarse_to_fine(masks, rig.to(dtype=torch.float32), grid, min_views=num_cameras),
                        max_points=15000, dtype=F64)
    return truth, truth_body, rig, masks, sp


def test_tracking_a_carved_hull_with_a_different_model():
    """Issue 5's tracking test: the hull carved (1 cm, coarse-to-fine) from 8 ray-cast views of a
    walking ellipsoid body, tracked with a different model (another surface sample, 2 % larger)
    and the pipeline's pair rejection (10 cm, 45° normals). The repository's anny bodies are
    tracked in the accuracy benchmark (issue 7), where the subject's own chain dominates."""
    truth, truth_body, _, _, sp = _carved_walk(8)
    model = procedural_body(3000, seed=2, scale=1.02)
    solve = solve_options(max_distance=0.10, max_normal_angle_deg=45)
    res = Tracker(model.points, model.labels, model.joints, normals=model.normals,
                  options=track_options(solve)).track(sp.points, sp.lengths, sp.normals)
    err = (res.joint_centers - joint_predictions(truth, truth_body.joints)[0]).norm(dim=-1)
    print(f"carved hull: {sp.lengths.tolist()} points; joint-centre error mean {err.mean() * 1000:.1f} mm, "
          f"max {err.max() * 1000:.1f} mm")
    assert res.valid.all() and err.mean() < 0.01


def test_contour_rays_pull_the_arms_out_of_a_four_camera_hull():
    """With 4 cameras the carved hull has phantom volume beside the trunk that the arms can sink
    into; the silhouette contour rays (each must graze the model, :mod:`torchmocap.contours`)
    tell the body from it. The walking ellipsoid body of the 8-camera test, carved from 4
    ray-cast views; truth: its posed joints."""
    from torchmocap.contours import contour_rays
    from torchmocap.names import JOINT_INDEX

    truth, truth_body, rig, masks, sp = _carved_walk(4)
    model = procedural_body(3000, seed=2, scale=1.02)
    gt = joint_predictions(truth, truth_body.joints)[0]
    err = {}
    for w in (0.0, 3.0):
        solve, terms = solve_options(max_distance=0.10, max_normal_angle_deg=45), term_options(silhouette_weight=w)
        res = Tracker(model.points, model.labels, model.joints, normals=model.normals,
                      options=track_options(solve, terms)).track(
            sp.points, sp.lengths, sp.normals, rays=contour_rays(masks, rig, 100) if w else None)
        assert res.valid.all()
        err[w] = (res.joint_centers - gt).norm(dim=-1)
        print(f"ray weight {w}: joint-centre error mean {err[w].mean() * 1000:.1f} mm, right arm "
              f"{[round(float(err[w][:, JOINT_INDEX[j]].mean()) * 1000) for j in ('right_elbow', 'right_wrist')]} mm")
    arm = [JOINT_INDEX[j] for j in ("right_elbow", "right_wrist")]
    assert err[0.0][:, arm].mean() > 0.03  # the plain hull fit leaves the right arm 4-5 cm off
    assert err[3.0][:, arm].mean() < 0.5 * err[0.0][:, arm].mean()
    assert err[3.0].mean() < 0.75 * err[0.0].mean() and err[3.0].mean() < 0.015


def test_hard_joint_mode_holds_joints():
    T = 4
    hull, _ = _walk_data(T, n_hull=3000)
    model = procedural_body(1500, seed=2)
    res = Tracker(model.points, model.labels, model.joints, options=track_options(terms=term_options(hard_joints=True))).track(hull)
    assert res.valid.all()
    assert res.joint_mismatch.max() < 1e-3


def test_empty_and_sparse_frames_keep_previous_pose():
    T = 6
    hull, _ = _walk_data(T, n_hull=3000)
    lengths = torch.full((T,), hull.shape[1], dtype=torch.long)
    lengths[2] = 0  # empty hull
    lengths[4] = 10  # too few points
    hull = hull.clone()
    hull[3, :200] = float("nan")  # some broken points are ignored
    model = procedural_body(1500, seed=2)
    res = Tracker(model.points, model.labels, model.joints, options=track_options(frames={"min_points": 50})).track(hull, lengths)
    assert res.valid.tolist() == [True, True, False, True, False, True]
    assert torch.equal(res.soft_poses[2], res.soft_poses[1])
    assert torch.equal(res.soft_poses[4], res.soft_poses[3])
    for x in (res.poses, res.soft_poses, res.joint_centers, res.joint_mismatch):
        assert torch.isfinite(x).all()
    assert not torch.isnan(res.rms).any()
    assert any("frame 2" in w for w in res.warnings) and any("frame 4" in w for w in res.warnings)


def test_first_frame_empty_and_no_points_at_all():
    model = procedural_body(600)
    hull = torch.zeros(2, 5, 3, dtype=F64)
    res = Tracker(model.points, model.labels, model.joints, options=track_options()).track(hull, torch.zeros(2, dtype=torch.long))
    assert not res.valid.any() and torch.isfinite(res.poses).all()
    sol = solve_pose(model.points, model.labels, model.joints, hull, torch.zeros(2, dtype=torch.long), options=solve_options())
    assert torch.isfinite(sol.poses).all() and (sol.num_pairs == 0).all()
    assert not torch.isnan(sol.rms).any()


def test_broken_sample_does_not_disturb_the_batch():
    body = procedural_body(1500)
    truth = _random_pose(body, 3, seed=9)
    hull = transform_points(truth, body.points, body.labels).clone()
    init = _perturb(body, truth, seed=2, angle_deg=3, shift=0.01)
    hull[1] = float("nan")  # a broken frame: no usable point
    sol = solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=solve_options())
    for x in (sol.poses, sol.joint_mismatch, sol.cost):
        assert torch.isfinite(x).all()
    assert int(sol.num_pairs[1]) == 0 and math.isinf(sol.rms[1].item())
    # With no pairs only the joint term acts: it can only bring the segments together.
    a_p, a_c = joint_predictions(init[1:2], body.joints)
    assert sol.joint_mismatch[1].sum() <= (a_p - a_c).norm(dim=-1).sum()
    for b in (0, 2):
        one = solve_pose(body.points, body.labels, body.joints, hull[b:b + 1], init_poses=init[b:b + 1], options=solve_options())
        torch.testing.assert_close(one.poses[0], sol.poses[b], atol=1e-9, rtol=0)


def test_anchor_term_matches_jacrev():
    """The anchor term's block normal equations equal the dense products of jacrev."""
    body = procedural_body(400, seed=3)
    B = 2
    g = torch.Generator().manual_seed(4)
    poses = _random_pose(body, B, seed=6, spread=0.4)
    poses = apply_increment(poses, 0.05 * torch.randn(B, S, 6, generator=g, dtype=F64), torch.zeros(B, S, 3, dtype=F64))
    y = torch.randn(B, NUM_JOINTS, 3, generator=g, dtype=F64)
    w = torch.rand(B, NUM_JOINTS, generator=g, dtype=F64) * 5
    w[0, 3] = 0.0
    cen = segment_centroids(body.points, body.labels)
    pairs = torch.tensor(__import__("torchmocap.names", fromlist=["JOINT_PAIRS"]).JOINT_PAIRS)

    def f(delta):
        c = torch.einsum("bsij,sj->bsi", poses[..., :3, :3], cen) + poses[..., :3, 3]
        a_p, a_c = joint_predictions(apply_increment(poses, delta, c), body.joints)
        sw = w.sqrt()[..., None]
        return torch.cat([((a_p - y) * sw).reshape(B, -1), ((a_c - y) * sw).reshape(B, -1)], 1)

    d0 = torch.zeros(B, S, 6, dtype=F64)
    Jr = torch.func.jacrev(f)(d0)
    Jr = torch.stack([Jr[b, :, b].reshape(Jr.shape[1], 6 * S) for b in range(B)])
    r = f(d0)
    JtJ, Jtr, cost = anchor_terms(poses, body.joints, pairs, cen, y, w)
    torch.testing.assert_close(JtJ, Jr.transpose(1, 2) @ Jr, atol=1e-10, rtol=1e-12)
    torch.testing.assert_close(Jtr, (Jr.transpose(1, 2) @ r[..., None])[..., 0], atol=1e-10, rtol=1e-12)
    torch.testing.assert_close(cost, (r**2).sum(-1), atol=1e-10, rtol=1e-12)


def test_anchors_at_the_true_joints_keep_exact_recovery():
    body = procedural_body(3000)
    truth = _random_pose(body, 2, seed=2)
    hull = transform_points(truth, body.points, body.labels)
    init = _perturb(body, truth, seed=5)
    y = joint_predictions(truth, body.joints)[0]
    w = torch.full((2, NUM_JOINTS), 50.0, dtype=F64)
    opt = solve_options(iterations=80, symmetric=True, xtol=1e-10)
    sol = solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=opt,
                     anchors=y, anchor_weights=w)
    r_err = roma.rotmat_geodesic_distance(sol.poses[..., :3, :3], truth[..., :3, :3])
    t_err = (sol.poses[..., :3, 3] - truth[..., :3, 3]).norm(dim=-1)
    assert sol.converged.all() and r_err.max() < 1e-3 and t_err.max() < 1e-4


def test_anchors_pull_a_segment_the_points_leave_free():
    """With the left forearm's and hand's hull points removed, only the anchors at the true wrist
    and elbow say where they are: with anchors the wrist lands there, without it stays put."""
    body = procedural_body(3000)
    truth = _random_pose(body, 1, seed=7, spread=0.1)
    si = SEGMENT_INDEX
    bent = truth.clone()
    # the data: the left forearm (and hand) turned 60 degrees at the elbow
    from torchmocap.names import JOINT_INDEX
    el = joint_predictions(truth, body.joints)[0][0, JOINT_INDEX["left_elbow"]]
    Rz = roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, math.radians(60)], dtype=F64))
    turn = torch.eye(4, dtype=F64)
    turn[:3, :3], turn[:3, 3] = Rz, el - Rz @ el
    for s_ in ("left_forearm", "left_hand"):
        bent[0, si[s_]] = turn @ truth[0, si[s_]]
    keep = (body.labels != si["left_forearm"]) & (body.labels != si["left_hand"])
    hull = transform_points(bent, body.points, body.labels)[:, keep]
    y = joint_predictions(bent, body.joints)[0]
    w = torch.zeros(1, NUM_JOINTS, dtype=F64)
    w[0, JOINT_INDEX["left_wrist"]] = w[0, JOINT_INDEX["left_elbow"]] = 50.0
    # the 5 cm gate rejects the forearm's points, whose nearest hull points are on other segments
    opt = solve_options(iterations=40, max_distance=0.05)
    wrist = JOINT_INDEX["left_wrist"]
    free = solve_pose(body.points, body.labels, body.joints, hull, init_poses=truth, options=opt)
    held = solve_pose(body.points, body.labels, body.joints, hull, init_poses=truth, options=opt,
                      anchors=y, anchor_weights=w)
    e_free = (joint_predictions(free.poses, body.joints)[1][0, wrist] - y[0, wrist]).norm()
    e_held = (joint_predictions(held.poses, body.joints)[1][0, wrist] - y[0, wrist]).norm()
    print(f"wrist error: without anchors {e_free * 1000:.1f} mm, with {e_held * 1000:.1f} mm")
    assert e_free > 0.1 and e_held < 0.005


def test_orientation_prior_holds_the_predicted_orientations():
    """A heavy prior keeps every segment's orientation at the prior's; none lets the points
    take them to the truth; and a prior at the truth changes nothing of the exact recovery."""
    body = procedural_body(2000)
    truth = _random_pose(body, 1, seed=3)
    hull = transform_points(truth, body.points, body.labels)
    init = _perturb(body, truth, seed=8, angle_deg=8, shift=0.02)
    opt = solve_options(iterations=60, xtol=1e-10)
    rot = lambda p, q: roma.rotmat_geodesic_distance(p[..., :3, :3], q[..., :3, :3]).max()  # noqa: E731
    free = solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=opt)
    held = solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=opt,
                      prior_poses=init, prior_weight=1e7)
    at_truth = solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=opt,
                          prior_poses=truth, prior_weight=10.0)
    print(f"rot err vs truth: free {rot(free.poses, truth):.1e}, at-truth prior {rot(at_truth.poses, truth):.1e}; "
          f"held vs prior {rot(held.poses, init):.1e} rad")
    assert rot(free.poses, truth) < 1e-3 and rot(at_truth.poses, truth) < 1e-3
    assert rot(held.poses, init) < 1e-3 < rot(held.poses, truth)


def test_tracker_starts_from_given_poses_and_restarts():
    """A start pose per frame replaces the centroid alignment; with ``restart`` a frame whose
    previous pose is far off is solved from its own start pose too."""
    body = procedural_body(3000, seed=1)
    model = procedural_body(1500, seed=2)
    T = 3
    R = torch.eye(3, dtype=F64).expand(T, S, 3, 3).clone()
    yaws = [math.radians(100), math.radians(100), math.radians(-80)]  # a half turn between 1 and 2
    for t, yaw in enumerate(yaws):
        R[t, 0] = roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, yaw], dtype=F64))
    truth = forward_kinematics(R, torch.tensor([[1.0, -0.5, 0.0]] * T, dtype=F64), body.joints)
    hull = transform_points(truth, body.points, body.labels)
    start = _perturb(body, truth, seed=3, angle_deg=5, shift=0.03)

    def heading_err(res):
        fwd = res.poses[:, 0, :2, 0]
        h = torch.atan2(fwd[:, 1], fwd[:, 0])
        return (torch.remainder(h - torch.tensor(yaws, dtype=F64) + math.pi, 2 * math.pi) - math.pi).abs()

    plain = Tracker(model.points, model.labels, model.joints, options=track_options(frames={"constant_velocity": False}))
    res = plain.track(hull, start_poses=start)
    assert not any("hypotheses" in w for w in res.warnings)  # the start pose was used
    assert heading_err(res)[:2].max() < math.radians(5)
    assert heading_err(res)[2] > math.radians(90)  # from the previous pose: lost
    rs = Tracker(model.points, model.labels, model.joints,
                 options=track_options(frames={"constant_velocity": False}, landmarks={"restart": True})).track(hull, start_poses=start)
    assert heading_err(rs).max() < math.radians(5)
    # warm_start: every frame from its own start pose alone, the half turn included
    ws = Tracker(model.points, model.labels, model.joints,
                 options=track_options(frames={"constant_velocity": False})).track(hull, start_poses=start, warm_start=True)
    assert heading_err(ws).max() < math.radians(5)
    assert not any("hypotheses" in w for w in ws.warnings)
    with pytest.raises(ShapeError, match="start_poses"):
        plain.track(hull, start_poses=start[:2])
    with pytest.raises(ShapeError, match="anchor_weights"):
        plain.track(hull, anchors=torch.zeros(T, NUM_JOINTS, 3, dtype=F64))


def test_per_frame_coarse_stage_follows_a_fast_arm():
    """A right arm raised forward by 80° per frame (the wrist moves about 0.6 m between frames,
    far beyond the 10 cm gate) is lost by the regular solve and followed with the per-frame
    coarse stage (``frame_coarse_iterations``: nearly hard joints, both matching directions,
    a wide gate). Truth: the joints of the posed data body."""
    from torchmocap.names import JOINT_INDEX

    T = 4
    body = procedural_body(6000, seed=1)
    model = procedural_body(3000, seed=2, scale=1.02)
    rv = torch.zeros(T, S, 3, dtype=F64)
    ang = torch.arange(T, dtype=F64) * math.radians(80)
    rv[:, SEGMENT_INDEX["right_upper_arm"], 1] = -ang
    rv[:, SEGMENT_INDEX["left_upper_arm"], 1] = -0.5 * ang
    root = torch.zeros(T, 3, dtype=F64)
    root[:, 0] = 0.02 * torch.arange(T, dtype=F64)
    truth = forward_kinematics(roma.rotvec_to_rotmat(rv), root, body.joints)
    hull = transform_points(truth, body.points, body.labels)
    gt = joint_predictions(truth, body.joints)[0]
    wrist = JOINT_INDEX["right_wrist"]
    err = {}
    for k, keep in ((0, 0), (10, 0), (10, 1000)):  # (coarse iterations, hull points it uses)
        o = track_options(solve_options(max_distance=0.1, iterations=25),
                          frames={"coarse_iterations": k, "coarse_points": keep})
        res = Tracker(model.points, model.labels, model.joints, options=o).track(hull)
        err[k, keep] = (res.joint_centers - gt).norm(dim=-1)
        print(f"coarse {k} ({keep or 'all'} hull points): right wrist {(err[k, keep][:, wrist] * 1000).round().tolist()} mm")
    assert err[0, 0][1:, wrist].max() > 0.3  # lost from the first fast frame on
    for key in ((10, 0), (10, 1000)):  # followed, with the whole hull or every 6th point of it (weighted 6)
        assert err[key][:, wrist].max() < 0.03
        assert err[key].mean() < 0.01

def test_yaw_hypotheses_when_standing_still():
    body = procedural_body(3000, seed=1)
    model = procedural_body(1500, seed=2)
    yaw = math.radians(100)
    R = torch.eye(3, dtype=F64).expand(1, S, 3, 3).clone()
    R[0, 0] = roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, yaw], dtype=F64))
    truth = forward_kinematics(R, torch.tensor([[1.0, -0.5, 0.0]], dtype=F64), body.joints)
    hull = transform_points(truth, body.points, body.labels).expand(2, -1, -1)
    res = Tracker(model.points, model.labels, model.joints, options=track_options()).track(hull)
    # standing still: no trajectory heading, the 8 yaws are the candidates, one of them is kept
    assert [c["source"] for c in res.start["candidates"]] == [f"yaw {45 * k}" for k in range(8)]
    assert res.start["chosen"].startswith("yaw") and res.start["decided"] == "fit"
    # Heading of the pelvis's forward axis (+X in the rest pose).
    fwd = res.poses[:, 0, :2, 0]
    heading = torch.atan2(fwd[:, 1], fwd[:, 0])
    err = torch.remainder(heading - yaw + math.pi, 2 * math.pi) - math.pi
    assert err.abs().max() < math.radians(5)


def test_consistent_chain_meets_midpoints():
    body = procedural_body(1500)
    truth = _random_pose(body, 2, seed=7)
    g = torch.Generator().manual_seed(3)
    soft = apply_increment(truth, 0.01 * torch.randn(2, S, 6, generator=g, dtype=F64), torch.zeros(2, S, 3, dtype=F64))
    chain, centres = consistent_chain(soft, body.points, body.labels, body.joints)
    a_p, a_c = joint_predictions(soft, body.joints)
    torch.testing.assert_close(centres, 0.5 * (a_p + a_c))
    b_p, b_c = joint_predictions(chain, body.joints)
    torch.testing.assert_close(b_p, b_c, atol=1e-12, rtol=0)
    # Soft poses scattered about an exact chain: the re-fitted chain's joints are nearer to it.
    tp, _ = joint_predictions(truth, body.joints)
    assert (b_p - tp).norm(dim=-1).mean() < (a_p - tp).norm(dim=-1).mean()
    # An exact chain is left as it is.
    same, _ = consistent_chain(truth, body.points, body.labels, body.joints)
    torch.testing.assert_close(same, truth, atol=1e-10, rtol=0)
    # Orthonormal rotations.
    Rc = chain[..., :3, :3]
    torch.testing.assert_close(Rc @ Rc.transpose(-1, -2), torch.eye(3, dtype=F64).expand_as(Rc), atol=1e-10, rtol=0)


def test_backends_give_the_same_solution():
    body = procedural_body(1500)
    truth = _random_pose(body, 1, seed=8)
    hull = transform_points(truth, procedural_body(3000, seed=4).points, procedural_body(3000, seed=4).labels)
    init = _perturb(body, truth, seed=1, angle_deg=3, shift=0.01)
    sols = {
        nn: solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=solve_options(backend=nn, nn_voxel_size=0.01))
        for nn in ("kdtree", "brute", "voxel")
    }
    torch.testing.assert_close(sols["brute"].poses, sols["kdtree"].poses, atol=1e-9, rtol=0)
    # The voxel grid's neighbours are approximate (see torchmocap.track.correspond): close fits.
    jv = joint_predictions(sols["voxel"].poses, body.joints)[0]
    jk = joint_predictions(sols["kdtree"].poses, body.joints)[0]
    print(f"voxel vs kdtree: joints {(jv - jk).norm(dim=-1).mean() * 1000:.2f} mm, rms {sols['voxel'].rms.item():.4f} vs {sols['kdtree'].rms.item():.4f}")
    assert (jv - jk).norm(dim=-1).mean() < 0.003
    assert abs(sols["voxel"].rms.item() - sols["kdtree"].rms.item()) < 0.1 * sols["kdtree"].rms.item()


@pytest.mark.parametrize("nn", ["kdtree", "brute"])
def test_neighbour_cache_changes_nothing(nn):
    body = procedural_body(1000)
    subject = procedural_body(3000, seed=4)
    truth = _random_pose(body, 2, seed=3)
    hull = transform_points(truth, subject.points, subject.labels)
    init = _perturb(body, truth, seed=6, angle_deg=5, shift=0.02)
    sols = [
        solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=solve_options(backend=nn, cache_nn=c, iterations=12))
        for c in (True, False)
    ]
    torch.testing.assert_close(sols[0].poses, sols[1].poses, atol=1e-12, rtol=0)
    assert torch.equal(sols[0].iterations, sols[1].iterations)


def test_input_errors():
    body = procedural_body(300)
    hull = torch.zeros(1, 10, 3, dtype=F64)
    with pytest.raises(ShapeError, match="labels"):
        solve_pose(body.points, body.labels + 20, body.joints, hull, options=solve_options())
    with pytest.raises(ShapeError, match="hull"):
        solve_pose(body.points, body.labels, body.joints, hull[0], options=solve_options())
    with pytest.raises(ShapeError, match="joints"):
        solve_pose(body.points, body.labels, body.joints[:5], hull, options=solve_options())
    with pytest.raises(ConfigError, match="kdtree"):
        solve_pose(body.points, body.labels, body.joints, hull, options=SolveOptions(backend="octree"))
    with pytest.raises(ValueError, match="init_poses"):
        solve_pose(body.points, body.labels, body.joints, hull, init_poses=torch.full((1, S, 4, 4), float("nan"), dtype=F64), options=solve_options())
    with pytest.raises(ConfigError, match="init"):
        FirstFrameOptions(init="magic")


def test_blend_of_the_wrong_length_is_refused():
    body = procedural_body(300)
    hull = transform_points(_random_pose(body, 1, seed=0), body.points, body.labels)
    M = body.points.shape[0]
    with pytest.raises(ShapeError, match="blend"):
        solve_pose(body.points, body.labels, body.joints, hull,
                   blend=(body.labels[:-1], torch.zeros(M - 1, dtype=F64)), options=solve_options())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_cuda_matches_cpu():
    body = procedural_body(2000)
    truth = _random_pose(body, 4, seed=2)
    hull = transform_points(truth, body.points, body.labels)
    init = _perturb(body, truth, seed=5, angle_deg=5, shift=0.02)
    opt = solve_options(backend="brute", iterations=40, symmetric=True)
    cpu = solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=opt)
    dev = torch.device("cuda")
    gpu = solve_pose(body.points.to(dev), body.labels.to(dev), body.joints.to(dev), hull.to(dev), init_poses=init.to(dev), options=opt)
    assert gpu.poses.device.type == "cuda"
    torch.testing.assert_close(gpu.poses.cpu(), cpu.poses, atol=1e-6, rtol=0)
    # skinned points: the same on both devices
    blend, W = _skinned(body)
    from torchmocap.body import lbs

    hull = lbs(truth, body.points, W)
    cpu = solve_pose(body.points, body.labels, body.joints, hull, init_poses=init, options=opt, blend=blend)
    gpu = solve_pose(body.points.to(dev), body.labels.to(dev), body.joints.to(dev), hull.to(dev),
                     init_poses=init.to(dev), options=opt, blend=(blend[0].to(dev), blend[1].to(dev)))
    torch.testing.assert_close(gpu.poses.cpu(), cpu.poses, atol=1e-6, rtol=0)


def test_functional_joints_find_a_ball_joint_and_a_hinge_axis():
    """SCoRE on exact relative motions: a ball joint (the left hip, turned about random axes) is
    found wherever the model put it; for a hinge (the right knee, turned about one axis) the
    motion fixes only the two directions across the axis, and the prior keeps the model's value
    along it."""
    from torchmocap.track import functional_joints
    from torchmocap.names import JOINT_INDEX, JOINT_PAIRS

    g = torch.Generator().manual_seed(4)
    T = 20
    q = torch.randn(NUM_JOINTS, 3, generator=g, dtype=F64) * 0.2  # the model's joints
    true = q.clone()
    hip, knee = JOINT_INDEX["left_hip"], JOINT_INDEX["right_knee"]
    true[hip] += torch.tensor([0.02, -0.015, 0.01], dtype=F64)
    true[knee] += torch.tensor([0.012, 0.02, -0.018], dtype=F64)
    axis = torch.tensor([0.0, 1.0, 0.0], dtype=F64)  # the knee's hinge axis
    poses = torch.eye(4, dtype=F64).repeat(T, S, 1, 1)
    ball = roma.rotvec_to_rotmat(torch.randn(T, 3, generator=g, dtype=F64) * 0.4)
    hinge = roma.rotvec_to_rotmat(axis * torch.linspace(0.0, 1.2, T, dtype=F64)[:, None])
    from torchmocap.names import SEGMENT_PARENT

    def subtree(s):
        return [s] + [c for c in range(S) if SEGMENT_PARENT[c] == s for c in subtree(c)]

    for j, R in ((hip, ball), (knee, hinge)):
        # the distal segment and everything below it turn about the true joint
        Tj = torch.eye(4, dtype=F64).repeat(T, 1, 1)
        Tj[:, :3, :3] = R
        Tj[:, :3, 3] = true[j] - (R @ true[j][:, None])[..., 0]
        for s in subtree(JOINT_PAIRS[j][1]):
            poses[:, s] = Tj @ poses[:, s]
    est = functional_joints(poses, q, prior_weight=1e-4)
    torch.testing.assert_close(est[hip], true[hip], atol=1e-5, rtol=0)
    across = torch.eye(3, dtype=F64) - axis[:, None] * axis[None, :]
    torch.testing.assert_close(across @ est[knee], across @ true[knee], atol=1e-5, rtol=0)
    torch.testing.assert_close(est[knee] @ axis, q[knee] @ axis, atol=1e-5, rtol=0)
    # joints that do not move keep the model's position; a strong prior keeps all of them
    still = [j for j in range(NUM_JOINTS) if j not in (hip, knee)]
    torch.testing.assert_close(est[still], q[still], atol=1e-7, rtol=0)
    strong = functional_joints(poses, q, prior_weight=100.0)
    assert (strong - q).norm(dim=-1).max() < 1e-3
    # one frame: nothing to learn from
    torch.testing.assert_close(functional_joints(poses[:1], q), q)
