"""Real footage end to end: the Pose2Sim demo capture, and the landmark first-frame start.

The end-to-end test needs ``../shared/data/pose2sim_demo`` and the mediapipe extra; it skips
cleanly without either. The landmark tests are pure tensor code on a synthetic ring of cameras.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import roma
import torch

from torchmocap import landmarks as LMK
from torchmocap.track import init_pose as IP
from torchmocap import names
from torchmocap.cameras import ring_rig

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "pose2sim_demo"
CONFIG = ROOT / "configs" / "pose2sim_demo.yaml"


def _landmarks_3d(seed: int = 0) -> torch.Tensor:
    """33 BlazePose-like 3D points of a person facing +x (left = +y), with a nose in front."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(33, 3, generator=g, dtype=F64) * 0.05 + torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    side = {"left": 1.0, "right": -1.0}
    spec = {"shoulder": (0.0, 0.19, 1.40), "elbow": (0.02, 0.30, 1.15), "wrist": (0.10, 0.35, 0.92),
            "hip": (0.0, 0.11, 0.90), "knee": (0.05, 0.13, 0.50), "ankle": (0.0, 0.14, 0.08),
            "ear": (-0.02, 0.08, 1.60)}
    for part, (x, y, z) in spec.items():
        for s, sg in side.items():
            X[LMK.LM[f"{s}_{part}"]] = torch.tensor([x, sg * y, z], dtype=F64)
    X[LMK.LM["nose"]] = torch.tensor([0.10, 0.0, 1.58], dtype=F64)
    return X


def _swap_image_labels(px: torch.Tensor) -> torch.Tensor:
    return px[torch.as_tensor(LMK._SWAP)]


def test_triangulation_recovers_points_and_undoes_label_swaps():
    rig = ring_rig(4, radius=3.0, height=1.5, size=(640, 480), fov_deg=60.0)
    X = _landmarks_3d()
    px, _ = rig.project(X)  # (C, 33, 2)
    vis = torch.ones(4, 33, dtype=F64)
    # cameras 1 and 3 label left/right the other way, as BlazePose does on some back views
    px_obs = px.clone()
    px_obs[1] = _swap_image_labels(px[1])
    px_obs[3] = _swap_image_labels(px[3])
    Y, err, swapped = LMK.triangulate_landmarks(px_obs, vis, rig)
    assert swapped.tolist() == [False, True, False, True]
    torch.testing.assert_close(Y, X, atol=1e-6, rtol=0)
    assert float(err.max()) < 1e-4


def test_triangulation_settles_the_global_mirror_with_the_nose():
    rig = ring_rig(4, radius=3.0, height=1.5, size=(640, 480), fov_deg=60.0)
    X = _landmarks_3d(1)
    px, _ = rig.project(X)
    px_all = torch.stack([_swap_image_labels(p) for p in px])  # every view swapped
    Y, _, swapped = LMK.triangulate_landmarks(px_all, torch.ones(4, 33, dtype=F64), rig)
    assert swapped.all()
    torch.testing.assert_close(Y, X, atol=1e-6, rtol=0)


def test_triangulation_needs_two_views():
    rig = ring_rig(4, size=(640, 480))
    px, _ = rig.project(_landmarks_3d())
    vis = torch.zeros(4, 33, dtype=F64)
    vis[0] = 1
    from torchmocap.errors import TorchmocapError

    with pytest.raises(TorchmocapError, match="1 camera"):
        LMK.triangulate_landmarks(px, vis, rig)


def _rest_joints() -> torch.Tensor:
    from torchmocap.synthetic.procedural import procedural_body

    return procedural_body(dtype=F64).joints


def test_poses_from_joints_inverts_a_rigid_motion():
    """Joints of the rest body moved rigidly as a whole: every segment gets that motion."""
    rest = _rest_joints()
    R = roma.rotvec_to_rotmat(torch.tensor([0.1, -0.2, 2.0], dtype=F64))
    t = torch.tensor([0.4, -1.2, 0.05], dtype=F64)
    moved = rest @ R.T + t
    P = IP.poses_from_joints(rest, moved)
    T = torch.eye(4, dtype=F64)
    T[:3, :3], T[:3, 3] = R, t
    torch.testing.assert_close(P, T.expand(names.NUM_SEGMENTS, 4, 4), atol=1e-9, rtol=0)


def test_poses_from_joints_bends_a_knee():
    """A knee flexed by 60° (shank and foot about the knee): the shank pose carries the joints."""
    rest = _rest_joints()
    J = names.JOINT_INDEX
    knee, ankle = rest[J["left_knee"]], rest[J["left_ankle"]]
    Rk = roma.rotvec_to_rotmat(torch.tensor([0.0, math.radians(60), 0.0], dtype=F64))
    target = rest.clone()
    target[J["left_ankle"]] = knee + Rk @ (ankle - knee)
    P = IP.poses_from_joints(rest, target)
    shank = P[names.SEGMENT_INDEX["left_shank"]]
    moved = rest @ shank[:3, :3].T + shank[:3, 3]
    torch.testing.assert_close(moved[J["left_knee"]], target[J["left_knee"]], atol=1e-9, rtol=0)
    torch.testing.assert_close(moved[J["left_ankle"]], target[J["left_ankle"]], atol=1e-9, rtol=0)
    thigh = P[names.SEGMENT_INDEX["left_thigh"]]
    torch.testing.assert_close(thigh, torch.eye(4, dtype=F64), atol=1e-9, rtol=0)


def test_joints_from_landmarks_keeps_the_limb_landmarks():
    rest = _rest_joints()
    X = _landmarks_3d()
    J = IP.joints_from_landmarks(X, rest)
    for n in ("left_knee", "right_wrist", "left_hip"):
        torch.testing.assert_close(J[names.JOINT_INDEX[n]], X[LMK.LM[n]])
    # the lumbar joint lies on the segment from the hips' midpoint to the neck
    hip = 0.5 * (X[LMK.LM["left_hip"]] + X[LMK.LM["right_hip"]])
    a, b = J[names.JOINT_INDEX["lumbar"]] - hip, J[names.JOINT_INDEX["neck"]] - hip
    assert float(torch.linalg.cross(a, b).norm()) < 1e-9 and 0 < float(a @ b) < float(b @ b)


# ------------------------------------------------------------------------------ real footage
@pytest.fixture(scope="module")
def p2s_run(tmp_path_factory):
    """The first 10 frames of the real capture through the whole pipeline (``track.first_frame.init=landmarks``
    from configs/pose2sim_demo.yaml), at 2.5 cm voxels."""
    if not DATA.is_dir():
        pytest.skip("../shared/data/pose2sim_demo is absent")
    try:
        import mediapipe  # noqa: F401
        from mediapipe.python.solutions import pose  # noqa: F401
    except Exception:  # ImportError, or a broken cv2/protobuf beside it
        pytest.skip("the mediapipe extra is not importable")
    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline
    from torchmocap.utils import torch_threads

    cfg = load_config(CONFIG, ["stop=10", "hull.voxel_size=0.025", "hull.coarse_frames=3",
                               "output.overlays=false", "output.overlay_video=false", "output.plots=false"])
    with torch_threads(1):
        return Pipeline(cfg, progress=False).run(DATA, tmp_path_factory.mktemp("p2s") / "run")


@pytest.mark.slow
def test_pose2sim_demo_tracks_every_frame_smoothly(p2s_run):
    """No frame lost; knee and hip angles change by at most 10° between consecutive frames."""
    import numpy as np

    res = p2s_run
    assert res.valid.all(), f"frames lost: {np.nonzero(~res.valid)[0].tolist()}"
    for j in ("left_knee", "right_knee", "left_hip", "right_hip"):
        a = res.angles[j][:, :2]  # flexion, ab/adduction
        jump = np.abs((np.diff(a, axis=0) + 180.0) % 360.0 - 180.0).max()
        assert jump <= 10.0, (j, jump)


@pytest.mark.slow
def test_pose2sim_demo_silhouette_iou(p2s_run):
    """Each camera's mean silhouette IoU >= 0.80 (issue 9's bar; measured 0.830/0.855/0.871/0.844
    on these 10 frames, 0.810/0.812/0.814/0.804 on all 100 at 1.5 cm)."""
    iou = p2s_run.report["silhouette_iou_mean"]
    assert set(iou) == {"cam01", "cam02", "cam03", "cam04"}
    low = {c: round(v, 3) for c, v in iou.items() if not v >= 0.80}
    assert not low, f"silhouette IoU below 0.80: {low} (all: {iou})"


def test_start_poses_smoothing_keeps_a_uniform_motion():
    """Landmarks translating at constant speed: the order-2 filter leaves them unchanged, so every
    frame's pose is the rest pose moved by that frame's offset."""
    rest = _rest_joints()
    X = _landmarks_3d()
    T = 12
    v = torch.tensor([0.01, -0.02, 0.005], dtype=F64)
    seq = torch.stack([X + t * v for t in range(T)])
    P = IP.start_poses(seq, rest, smooth_window=9)
    assert P.shape == (T, names.NUM_SEGMENTS, 4, 4)
    P0 = IP.poses_from_joints(rest, IP.joints_from_landmarks(X, rest))
    for t in (0, 5, 11):
        expect = P0.clone()
        expect[:, :3, 3] += t * v
        torch.testing.assert_close(P[t], expect, atol=1e-9, rtol=0)


def test_sequence_from_landmarks_fills_a_lost_frame_and_weights_joints():
    """Per-frame landmarks of a person moving uniformly, seen by 4 cameras; in frame 3 only one
    camera finds the person. That frame is warned about, its joints are interpolated (exact for a
    uniform motion) and get weight 0; the trunk joints, which no landmark marks, always weigh 0."""
    rig = ring_rig(4, radius=3.0, height=1.5, size=(640, 480), fov_deg=60.0)
    rest = _rest_joints()
    X = _landmarks_3d()
    T = 7
    v = torch.tensor([0.02, 0.01, 0.0], dtype=F64)
    px = torch.stack([rig.project(X + t * v)[0] for t in range(T)])  # (T, C, 33, 2)
    vis = torch.ones(T, 4, 33, dtype=F64)
    vis[3, 1:] = 0.0
    poses, joints, w, warns = IP.sequence_from_landmarks(px, vis, rig, rest, smooth_window=5)
    assert len(warns) == 1 and warns[0].startswith("frame 3:")
    J = names.JOINT_INDEX
    for t in range(T):
        expect = IP.joints_from_landmarks(X + t * v, rest)
        torch.testing.assert_close(joints[t], expect, atol=1e-6, rtol=0)
    assert (w[3] == 0).all() and (w[[0, 1, 2, 4, 5, 6]][:, J["left_knee"]] == 1).all()
    assert (w[:, J["neck"]] == 0).all() and (w[:, J["lumbar"]] == 0).all()
    assert poses.shape == (T, names.NUM_SEGMENTS, 4, 4)


@pytest.mark.slow
def test_pose2sim_demo_calibration_refinement(p2s_run):
    """The QCA calibration is about 11 px off in cam01 and cam03 for this footage (MediaPipe's
    limb landmarks, mean offset per camera); turning the cameras by under a degree takes every
    camera's mean offset below 1 px, and the refined cameras are written to the run folder."""
    from torchmocap.calibration import read_calibration

    ref = p2s_run.report["calibration_refinement"]
    before = {c: math.hypot(*v) for c, v in ref["offset_px_before"].items()}
    after = {c: math.hypot(*v) for c, v in ref["offset_px_after"].items()}
    assert before["cam01"] > 5 and before["cam03"] > 5, before
    assert max(after.values()) < 1.0, after
    assert all(ref["rms_px_after"][c] < ref["rms_px_before"][c] for c in after)
    assert 0 < max(ref["rotation_deg"].values()) < 1.0
    rig = read_calibration(p2s_run.out / "calibration_refined.toml")
    assert rig.names == ["cam01", "cam02", "cam03", "cam04"]


@pytest.mark.slow
def test_pose2sim_demo_joints_agree_with_the_2d_landmarks(p2s_run):
    """The tracked joint centres, projected, lie within a few centimetres' worth of pixels of
    MediaPipe's landmarks in every camera (measured 15-17 px on all 100 frames; a lost or swapped
    limb gives 100 px and more)."""
    rp = p2s_run.report["joint_reprojection_px_mean"]
    assert set(rp) == {"cam01", "cam02", "cam03", "cam04"}
    assert all(0 < v < 40 for v in rp.values()), rp
    per_joint = p2s_run.report["joint_reprojection_px_per_joint"]
    assert len(per_joint) == 12 and max(per_joint.values()) < 60, per_joint


def test_joint_reprojection_against_projected_landmarks():
    """Landmarks that are the joints' own projections give 0 px; a view with left/right swapped
    is matched with the swap; a 10 px offset in one view gives 10 px there; invisible is NaN."""
    rig = ring_rig(4, radius=3.0, height=1.5, size=(640, 480), fov_deg=60.0)
    g = torch.Generator().manual_seed(3)
    T = 3
    joints = torch.randn(T, names.NUM_JOINTS, 3, generator=g, dtype=F64) * 0.3 + torch.tensor([0, 0, 1.0], dtype=F64)
    px = torch.zeros(T, 4, 33, 2, dtype=F64)
    vis = torch.zeros(T, 4, 33, dtype=F64)
    for j in LMK.LANDMARK_JOINTS:
        uv, _ = rig.project(joints[:, names.JOINT_INDEX[j]])  # (C, T, 2)
        px[:, :, LMK.LM[j]] = uv.permute(1, 0, 2)
        vis[:, :, LMK.LM[j]] = 1.0
    px[1, 2] = px[1, 2, torch.as_tensor(LMK._SWAP)]  # frame 1, camera 2: sides swapped
    px[2, 0, :, 0] += 10.0  # frame 2, camera 0: 10 px to the right
    vis[0, 3, LMK.LM["left_knee"]] = 0.2  # not visible enough
    d = LMK.joint_reprojection(joints, px, vis, rig)
    assert d.shape == (T, 4, len(LMK.LANDMARK_JOINTS)) == (T, 4, 12)
    k = LMK.LANDMARK_JOINTS.index("left_knee")
    assert torch.isnan(d[0, 3, k]) and int(torch.isnan(d).sum()) == 1
    torch.testing.assert_close(d[2, 0], torch.full((12,), 10.0, dtype=F64), atol=1e-9, rtol=0)
    rest = d.clone()
    rest[2, 0] = 0
    assert float(torch.nan_to_num(rest).abs().max()) < 1e-9


def test_smallest_rotation_turns_u_onto_v_by_the_angle_between_them():
    from torchmocap.utils import smallest_rotation

    g = torch.Generator().manual_seed(5)
    u = torch.randn(50, 3, generator=g, dtype=F64)
    v = torch.randn(50, 3, generator=g, dtype=F64)
    v[0] = 2.5 * u[0]  # parallel
    v[1] = -0.3 * u[1]  # opposite
    v[2] = -torch.tensor([1.0, 0.0, 0.0], dtype=F64)  # opposite along x (the fallback axis)
    u[2] = torch.tensor([3.0, 0.0, 0.0], dtype=F64)
    R = smallest_rotation(u, v)
    un, vn = torch.nn.functional.normalize(u, dim=-1), torch.nn.functional.normalize(v, dim=-1)
    torch.testing.assert_close((R @ un[..., None])[..., 0], vn, atol=1e-12, rtol=0)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3, dtype=F64).expand(50, 3, 3), atol=1e-12, rtol=0)
    angle = roma.rotmat_to_rotvec(R).norm(dim=-1)
    torch.testing.assert_close(angle, torch.arccos((un * vn).sum(-1).clamp(-1, 1)), atol=1e-7, rtol=0)
    torch.testing.assert_close(R[0], torch.eye(3, dtype=F64))
