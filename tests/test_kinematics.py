"""Tests of torchmocap.kinematics: anatomical frames and Grood–Suntay joint angles.

World of the analytic cases: the subject faces +x, their left is +y, up is +z.
"""
from __future__ import annotations

import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from _cli import torchmocap as _torchmocap
from torchmocap import names as N
from torchmocap.errors import ShapeError, TorchmocapError
from torchmocap.kinematics import (
    LOWER_LIMB_JOINTS,
    all_joint_angles,
    angles_from_poses,
    cardan_yxz,
    frames_from_points,
    joint_angles,
    segment_frames,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
C3D = DATA / "mocap" / "pycgm_Movement_trial.c3d"
F64 = torch.float64
ANGLES = [-120.0, -89.9, -60.0, -10.0, 0.0, 15.0, 45.0, 89.5, 90.0, 95.0, 150.0]


def _v(x, y, z, n=1):
    return torch.tensor([[x, y, z]], dtype=F64).expand(n, 3).clone()


def _frame_from_axes(z_axis, left_hint=None, anterior_hint=None):
    o = torch.zeros_like(z_axis)
    return frames_from_points(
        o,
        None if anterior_hint is None else anterior_hint,
        None if left_hint is None else left_hint,
        z_axis,
    )


def _upright(n=1):
    """Standing segment frame: X anterior, Y left, Z up."""
    return torch.eye(4, dtype=F64).expand(n, 4, 4).clone()


def _rad(th):
    return torch.tensor(th, dtype=F64).deg2rad()


# ----------------------------------------------------------------- physical sign conventions
class TestPhysicalSigns:
    """Segments placed as a clinician would describe the motion, through frames_from_points."""

    @pytest.mark.parametrize("side", ["left", "right"])
    def test_knee_flexion_shank_swings_back(self, side):
        th = _rad(ANGLES)
        # tibia Z = knee - ankle, ankle behind the knee when flexed
        z = torch.stack([torch.sin(th), 0 * th, torch.cos(th)], -1)
        shank = _frame_from_axes(z, left_hint=_v(0, 1, 0, len(th)))
        ang = joint_angles(_upright(len(th)), shank, "knee", side)
        torch.testing.assert_close(ang[:, 0], torch.tensor(ANGLES, dtype=F64))
        torch.testing.assert_close(ang[:, 1:], torch.zeros(len(th), 2, dtype=F64), atol=1e-9, rtol=0)

    @pytest.mark.parametrize("side", ["left", "right"])
    def test_hip_flexion_knee_forward(self, side):
        th = _rad(ANGLES)
        z = torch.stack([-torch.sin(th), 0 * th, torch.cos(th)], -1)  # hip - knee, knee in front
        thigh = _frame_from_axes(z, left_hint=_v(0, 1, 0, len(th)))
        ang = joint_angles(_upright(len(th)), thigh, f"{side}_hip")
        torch.testing.assert_close(ang[:, 0], torch.tensor(ANGLES, dtype=F64))
        torch.testing.assert_close(ang[:, 1:], torch.zeros(len(th), 2, dtype=F64), atol=1e-9, rtol=0)

    @pytest.mark.parametrize("side", ["left", "right"])
    @pytest.mark.parametrize("joint", ["hip", "knee"])
    def test_adduction_distal_end_moves_medially(self, side, joint):
        vals = [-89.5, -30.0, 0.0, 12.0, 60.0, 89.5]
        th = _rad(vals)
        medial = -1.0 if side == "left" else 1.0  # world y of the medial direction
        # distal end moves medially, so the proximal-pointing Z leans laterally
        z = torch.stack([0 * th, -medial * torch.sin(th), torch.cos(th)], -1)
        seg = _frame_from_axes(z, anterior_hint=_v(1, 0, 0, len(th)))
        ang = joint_angles(_upright(len(th)), seg, joint, side)
        torch.testing.assert_close(ang[:, 1], torch.tensor(vals, dtype=F64))
        torch.testing.assert_close(ang[:, [0, 2]], torch.zeros(len(th), 2, dtype=F64), atol=1e-9, rtol=0)

    @pytest.mark.parametrize("side", ["left", "right"])
    def test_internal_rotation_front_turns_medially(self, side):
        vals = [-170.0, -90.0, -45.0, 0.0, 30.0, 90.0, 179.0]
        th = _rad(vals)
        medial = -1.0 if side == "left" else 1.0
        anterior = torch.stack([torch.cos(th), medial * torch.sin(th), 0 * th], -1)
        seg = frames_from_points(torch.zeros_like(anterior), anterior, None, _v(0, 0, 1, len(th)))
        for joint in ("hip", "knee"):
            ang = joint_angles(_upright(len(th)), seg, joint, side)
            torch.testing.assert_close(ang[:, 2], torch.tensor(vals, dtype=F64))
            torch.testing.assert_close(ang[:, :2], torch.zeros(len(th), 2, dtype=F64), atol=1e-9, rtol=0)

    def test_adduction_at_exactly_90_is_finite(self):
        seg = _frame_from_axes(_v(0, 1, 0), anterior_hint=_v(1, 0, 0))  # Z along +y (gimbal)
        for side in ("left", "right"):
            ang = joint_angles(_upright(), seg, "knee", side)
            assert torch.isfinite(ang).all()
            assert abs(abs(float(ang[0, 1])) - 90.0) < 1e-9

    @pytest.mark.parametrize("side", ["left", "right"])
    def test_ankle_neutral_and_dorsiflexion(self, side):
        vals = [-40.0, -10.0, 0.0, 20.0, 60.0]
        th = _rad(vals)
        # foot frame (PiG): Z from toe to ankle, toe raised by th when dorsiflexed; X = Y x Z
        z = torch.stack([-torch.cos(th), 0 * th, -torch.sin(th)], -1)
        foot = _frame_from_axes(z, left_hint=_v(0, 1, 0, len(th)))
        assert torch.allclose(foot[2, :3, 0], torch.tensor([0.0, 0.0, 1.0], dtype=F64))  # dorsal
        ang = joint_angles(_upright(len(th)), foot, "ankle", side)
        torch.testing.assert_close(ang[:, 0], torch.tensor(vals, dtype=F64))
        torch.testing.assert_close(ang[:, 1:], torch.zeros(len(th), 2, dtype=F64), atol=1e-9, rtol=0)

    @pytest.mark.parametrize("side", ["left", "right"])
    def test_ankle_toe_in_is_internal_rotation(self, side):
        th = _rad([25.0])
        medial = -1.0 if side == "left" else 1.0
        toe = torch.stack([torch.cos(th), medial * torch.sin(th), 0 * th], -1)  # toes point medially
        foot = frames_from_points(torch.zeros(1, 3, dtype=F64), _v(0, 0, 1), None, -toe)
        ang = joint_angles(_upright(), foot, "ankle", side)
        torch.testing.assert_close(ang[0], torch.tensor([0.0, 0.0, 25.0], dtype=F64), atol=1e-9, rtol=0)


# -------------------------------------------------------- decomposition and side symmetry
class TestDecomposition:
    def test_cardan_matches_scipy_yxz(self):
        rng = np.random.default_rng(0)
        abc = np.stack(
            [rng.uniform(-179, 179, 200), rng.uniform(-89.9, 89.9, 200), rng.uniform(-179, 179, 200)], -1
        )
        abc[:4, 1] = [89.99, -89.99, 89.9, -89.9]
        mats = Rotation.from_euler("YXZ", abc, degrees=True).as_matrix()  # intrinsic Ry Rx Rz
        out = torch.rad2deg(cardan_yxz(torch.from_numpy(mats))).numpy()
        np.testing.assert_allclose(out[4:], abc[4:], atol=1e-7)
        np.testing.assert_allclose(out[:4, 1], abc[:4, 1], atol=1e-7)
        assert np.isfinite(out).all()

    @pytest.mark.parametrize("joint", ["knee", "hip", "ankle", "elbow", "shoulder", "wrist"])
    def test_combined_rotation_in_grood_suntay_order(self, joint):
        """Distal = proximal @ Ry(a) Rx(b) Rz(c), proximal arbitrary: angles invariant to it."""
        rng = np.random.default_rng(1)
        a = rng.uniform(-150, 150, 50)
        b = rng.uniform(-85, 85, 50)
        c = rng.uniform(-150, 150, 50)
        a[:3], b[:3], c[:3] = [89.9, -89.9, 10.0], [5.0, -5.0, 89.7], [-89.9, 89.9, 0.0]
        prox = Rotation.random(50, random_state=2).as_matrix()
        # PiG foot frame sits at -90° of the Y angle in neutral stance
        a_rel = a - 90.0 if joint == "ankle" else a
        rel = Rotation.from_euler("YXZ", np.stack([a_rel, b, c], -1), degrees=True).as_matrix()
        dist = prox @ rel
        flex_sign = 1.0 if joint == "knee" else -1.0
        for side, s in (("left", -1.0), ("right", 1.0)):
            out = joint_angles(torch.from_numpy(prox), torch.from_numpy(dist), joint, side).numpy()
            if joint == "ankle":  # (dorsiflexion, about the foot long axis, about the floating axis)
                expect = np.stack([-a, s * c, s * b], -1)
            else:
                expect = np.stack([flex_sign * a, s * b, s * c], -1)
            np.testing.assert_allclose(out, expect, atol=1e-6)

    @pytest.mark.parametrize("joint", ["knee", "hip", "ankle", "elbow"])
    def test_mirrored_motion_gives_equal_angles(self, joint):
        """A right-limb motion mirrored through the sagittal plane reads the same on the left."""
        M = np.diag([1.0, -1.0, 1.0])
        flipY = np.diag([1.0, -1.0, 1.0])  # keeps the frame right-handed with Y to the left
        prox = Rotation.random(30, random_state=3).as_matrix()
        dist = Rotation.random(30, random_state=4).as_matrix()
        right = joint_angles(torch.from_numpy(prox), torch.from_numpy(dist), joint, "right")
        lp, ld = M @ prox @ flipY, M @ dist @ flipY
        assert np.allclose(np.linalg.det(lp), 1.0)
        left = joint_angles(torch.from_numpy(lp), torch.from_numpy(ld), joint, "left")
        torch.testing.assert_close(left, right, atol=1e-9, rtol=0)


# ------------------------------------------------------------------- batching, dtype, gaps
class TestBatchingAndGaps:
    def test_batched_equals_loop_and_keeps_dtype(self):
        prox = torch.from_numpy(Rotation.random(12, random_state=5).as_matrix()).reshape(3, 4, 3, 3)
        dist = torch.from_numpy(Rotation.random(12, random_state=6).as_matrix()).reshape(3, 4, 3, 3)
        batched = joint_angles(prox, dist, "left_knee")
        loop = torch.stack([joint_angles(prox[i, j], dist[i, j], "left_knee")
                            for i in range(3) for j in range(4)]).reshape(3, 4, 3)
        torch.testing.assert_close(batched, loop)
        out32 = joint_angles(prox.float(), dist.float(), "right_hip")
        assert out32.dtype == torch.float32 and out32.shape == (3, 4, 3)
        torch.testing.assert_close(out32.double(), joint_angles(prox, dist, "right_hip"), atol=1e-3, rtol=0)

    def test_nan_frames_stay_nan_and_others_are_untouched(self):
        o = torch.randn(6, 3, dtype=F64)
        pts = [o + torch.tensor(v, dtype=F64) for v in ((1, 0, 0), (0, 1, 0), (0, 0, 1))]
        pts[2][3] = float("nan")  # gap in frame 3
        pts[1][4] = o[4]  # degenerate (zero-length) left axis in frame 4
        f = frames_from_points(o, *pts)
        assert torch.isnan(f[3]).all() and torch.isnan(f[4]).all()
        ok = [0, 1, 2, 5]
        R = f[ok, :3, :3]
        torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3, dtype=F64).expand(4, 3, 3))
        torch.testing.assert_close(torch.linalg.det(R), torch.ones(4, dtype=F64))
        ang = joint_angles(_upright(6), f, "knee", "left")
        assert torch.isnan(ang[3]).all() and torch.isnan(ang[4]).all() and torch.isfinite(ang[ok]).all()

    def test_frames_from_points_orthogonalises_like_pig(self):
        rng = np.random.default_rng(7)
        o = torch.from_numpy(rng.normal(size=(20, 3)))
        R = torch.from_numpy(Rotation.random(20, random_state=8).as_matrix())
        noise = torch.from_numpy(rng.normal(scale=0.05, size=(20, 3)))
        prox = o + R[:, :, 2] * 0.3
        left = o + (R[:, :, 1] + noise) * 0.1  # not orthogonal to Z
        f = frames_from_points(o, None, left, prox)
        torch.testing.assert_close(f[:, :3, 2], R[:, :, 2])
        # Y is in the plane of Z and the left point, on its side
        y = f[:, :3, 1]
        l = left - o
        assert torch.allclose((y * R[:, :, 2]).sum(-1), torch.zeros(20, dtype=F64), atol=1e-12)
        assert (torch.linalg.det(torch.stack([y, l, R[:, :, 2]], -1)).abs() < 1e-12).all()
        assert ((y * l).sum(-1) > 0).all()
        torch.testing.assert_close(f[:, :3, 3], o)

    def test_segment_frames_and_angles_from_poses(self):
        rest = torch.eye(4, dtype=F64).repeat(N.NUM_SEGMENTS, 1, 1)
        rest[:, :3, 3] = torch.randn(N.NUM_SEGMENTS, 3, dtype=F64)
        foot_rot = torch.from_numpy(Rotation.from_euler("Y", -90, degrees=True).as_matrix())
        for s in ("left_foot", "right_foot"):  # PiG foot frame at rest: Z posterior, X up
            rest[N.SEGMENT_INDEX[s], :3, :3] = foot_rot
        T = 4
        th = torch.tensor([0.0, 20.0, 45.0, 80.0], dtype=F64)
        poses = torch.eye(4, dtype=F64).repeat(T, N.NUM_SEGMENTS, 1, 1)
        # world-from-rest pose of the left shank: a rotation about +y (shank swings back) about
        # its rest origin, expressed as a world transform
        Ry = torch.from_numpy(Rotation.from_euler("y", th.numpy()[:, None], degrees=True).as_matrix())
        k = N.SEGMENT_INDEX["left_shank"]
        poses[:, k, :3, :3] = Ry
        poses[:, k, :3, 3] = rest[k, :3, 3] - (Ry @ rest[k, :3, 3])
        world = segment_frames(poses, rest)
        assert world.shape == (T, N.NUM_SEGMENTS, 4, 4)
        torch.testing.assert_close(world[:, k, :3, 3], rest[k, :3, 3].expand(T, 3))
        torch.testing.assert_close(segment_frames(poses[0], rest), world[0])
        ang = angles_from_poses(poses, rest)
        assert ang.shape == (T, len(LOWER_LIMB_JOINTS), 3)
        torch.testing.assert_close(ang[:, LOWER_LIMB_JOINTS.index("left_knee"), 0], th)
        # shank tilting forward over a fixed foot is dorsiflexion
        torch.testing.assert_close(ang[:, LOWER_LIMB_JOINTS.index("left_ankle"), 0], th)
        others = [i for i, j in enumerate(LOWER_LIMB_JOINTS) if j not in ("left_knee", "left_ankle")]
        torch.testing.assert_close(ang[:, others], torch.zeros(T, len(others), 3, dtype=F64), atol=1e-9, rtol=0)


class TestErrors:
    def test_bad_inputs_raise_named_errors(self):
        eye = torch.eye(4, dtype=F64).expand(2, 4, 4)
        with pytest.raises(TorchmocapError, match="unknown joint"):
            joint_angles(eye, eye, "toe", "left")
        with pytest.raises(TorchmocapError, match="side"):
            joint_angles(eye, eye, "knee", "middle")
        with pytest.raises(TorchmocapError, match="contradicts"):
            joint_angles(eye, eye, "left_knee", "right")
        with pytest.raises(ShapeError, match="distal"):
            joint_angles(eye, torch.eye(4, dtype=F64).expand(3, 4, 4), "knee", "left")
        with pytest.raises(ShapeError, match="proximal"):
            joint_angles(torch.zeros(2, 3), eye, "knee", "left")
        with pytest.raises(ShapeError, match="rest_frames"):
            segment_frames(torch.eye(4).expand(2, 15, 4, 4), torch.eye(4).expand(14, 4, 4))
        with pytest.raises(TorchmocapError, match="left_shank"):
            all_joint_angles({"left_thigh": eye}, ["left_knee"])
        assert all_joint_angles({"left_thigh": eye}, ["left_knee"], strict=False) == {}


# ------------------------------------------------------------------------- golden C3D file
def _rms(ours: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, int]:
    ok = np.isfinite(ours).all(1) & np.isfinite(ref).all(1)
    return np.sqrt(np.mean((ours[ok] - ref[ok]) ** 2, axis=0)), int(ok.sum())


@pytest.fixture(scope="module")
def golden():
    if not C3D.is_file():
        pytest.skip(f"golden file {C3D} not available")
    from torchmocap.io.c3d import pig_segment_frames, read_c3d

    c3d = read_c3d(C3D)
    return c3d, pig_segment_frames(c3d["points"])


class TestPlugInGaitGolden:
    @pytest.mark.parametrize("joint", LOWER_LIMB_JOINTS)
    def test_lower_limb_angles_match_vicon(self, golden, joint):
        from torchmocap.io.c3d import PIG_ANGLE_LABELS

        c3d, frames = golden
        ours = all_joint_angles(frames, [joint])[joint].numpy()
        ref = c3d["angles"][PIG_ANGLE_LABELS[joint]]
        rms, n = _rms(ours, ref)
        assert n >= 300, f"only {n} comparable frames"
        assert rms[0] <= 0.5 and rms[1] <= 0.5 and rms[2] <= 1.0, f"{joint}: RMS {rms}"
        # the comparison is not trivially satisfied: the joint moves
        assert np.ptp(ref[np.isfinite(ref).all(1)], axis=0).max() > 5.0

    def test_elbow_flexion_matches_vicon(self, golden):
        c3d, frames = golden
        for side, lab in (("left", "LElbowAngles"), ("right", "RElbowAngles")):
            ours = joint_angles(frames[f"{side}_upper_arm"], frames[f"{side}_forearm"], "elbow", side)
            rms, n = _rms(ours.numpy(), c3d["angles"][lab])
            assert n >= 300 and rms[0] <= 0.5, f"{side} elbow: RMS {rms}"

    def test_gaps_in_markers_give_nan_angles_only_there(self, golden):
        from torchmocap.io.c3d import pig_segment_frames

        c3d, frames = golden
        pts = dict(c3d["points"])
        pts["LTIP"] = pts["LTIP"].copy()
        pts["LTIP"][10:13] = np.nan
        gapped = pig_segment_frames(pts)
        ang = all_joint_angles(gapped, ["left_knee", "left_ankle", "right_knee"])
        full = all_joint_angles(frames, ["left_knee", "left_ankle", "right_knee"])
        for j in ("left_knee", "left_ankle"):
            assert torch.isnan(ang[j][10:13]).all()
            keep = torch.ones(len(ang[j]), dtype=torch.bool)
            keep[10:13] = False
            torch.testing.assert_close(ang[j][keep], full[j][keep])
        torch.testing.assert_close(ang["right_knee"], full["right_knee"])

    def test_cli_angles_writes_the_angles_csv(self, golden, tmp_path):
        from torchmocap.io.c3d import PIG_ANGLE_LABELS, cli_angles
        from torchmocap.io.csv import read_angles_csv

        c3d, _ = golden
        out = tmp_path / "angles.csv"
        assert cli_angles(str(C3D), str(out)) == 0
        assert out.read_text().splitlines()[0] == "frame,time,joint,flexion,adduction,rotation"
        ang, times, names = read_angles_csv(out)
        assert names == list(LOWER_LIMB_JOINTS)
        assert ang.shape == (c3d["frames"], 6, 3)
        np.testing.assert_allclose(times, np.arange(c3d["frames"]) / c3d["rate"])
        for k, j in enumerate(names):
            rms, n = _rms(ang[:, k], c3d["angles"][PIG_ANGLE_LABELS[j]])
            assert n >= 300 and rms.max() <= 1.0

    def test_torchmocap_angles_command_as_the_readme_shows_it(self, golden, tmp_path):
        """``torchmocap angles trial.c3d --out angles.csv`` through the installed entry point: the
        same file as the function under it (the command was broken by a move once)."""
        from torchmocap.io.c3d import cli_angles

        out, ref = tmp_path / "angles.csv", tmp_path / "ref.csv"
        r = subprocess.run([*_torchmocap(), "angles", str(C3D), "--out", str(out)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert cli_angles(str(C3D), str(ref)) == 0
        assert out.read_bytes() == ref.read_bytes()

    def test_cli_angles_reports_user_errors(self, tmp_path, capsys):
        from torchmocap.cli import main
        from torchmocap.io.c3d import cli_angles

        with pytest.raises(TorchmocapError, match="missing.c3d"):
            cli_angles(str(tmp_path / "missing.c3d"), str(tmp_path / "a.csv"))
        # through the command line: exit 2, one line naming the file (the convention of every command)
        assert main(["angles", str(tmp_path / "missing.c3d"), "--out", str(tmp_path / "a.csv")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("torchmocap angles: error: ") and "missing.c3d" in err[0]


def test_torchmocap_angles_command_names_a_missing_file(tmp_path):
    r = subprocess.run([*_torchmocap(), "angles", str(tmp_path / "missing.c3d"), "--out", str(tmp_path / "a.csv")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.startswith("torchmocap angles: error: ")
    assert "missing.c3d" in r.stderr and "Traceback" not in r.stderr


class TestAnkleLongAxisAndShoulderISB:
    @pytest.mark.parametrize("side", ["left", "right"])
    def test_ankle_second_angle_sign_for_inversion(self, side):
        th = _rad([20.0])
        lateral = 1.0 if side == "left" else -1.0
        # inversion: the sole faces medially, so the dorsal axis leans laterally
        dorsal = torch.stack([0 * th, lateral * torch.sin(th), torch.cos(th)], -1)
        post = _v(-1, 0, 0)
        foot = frames_from_points(torch.zeros(1, 3, dtype=F64), dorsal, None, post)
        ang = joint_angles(_upright(), foot, "ankle", side)
        torch.testing.assert_close(ang[0], torch.tensor([0.0, -20.0, 0.0], dtype=F64), atol=1e-9, rtol=0)

    @pytest.mark.parametrize("side", ["left", "right"])
    def test_shoulder_isb_abduction_flexion_rotation(self, side):
        from torchmocap.kinematics import shoulder_angles_isb

        lateral = 1.0 if side == "left" else -1.0
        medial_anterior = torch.tensor([1.0, 0.0, 0.0], dtype=F64)
        cases = {
            # elbow direction -> (plane of elevation, elevation)
            (0.0, lateral, 0.0): (0.0, 90.0),  # abduction to horizontal
            (1.0, 0.0, 0.0): (90.0, 90.0),  # forward flexion to horizontal
            (0.0, 0.0, -1.0): (0.0, 0.0),  # arm along the trunk
            (0.0, 0.0, 1.0): (0.0, 180.0),  # arm overhead
        }
        for elbow, (poe, elev) in cases.items():
            z = -torch.tensor([elbow], dtype=F64)  # humerus Z: elbow -> shoulder
            hint = medial_anterior if abs(elbow[0]) < 0.5 else torch.tensor([0.0, 0.0, 1.0], dtype=F64)
            hum = frames_from_points(torch.zeros(1, 3, dtype=F64), hint[None], None, z)
            ang = shoulder_angles_isb(_upright(), hum, side)[0]
            assert abs(float(ang[0]) - poe) < 1e-9 and abs(float(ang[1]) - elev) < 1e-9, (elbow, ang)
            assert torch.isfinite(ang).all()
        # arm along the trunk, turned internally (front towards the midline) by 30°
        medial = -lateral
        t = math.radians(30)
        ant = torch.tensor([[math.cos(t), medial * math.sin(t), 0.0]], dtype=F64)
        hum = frames_from_points(torch.zeros(1, 3, dtype=F64), ant, None, _v(0, 0, 1))
        torch.testing.assert_close(
            shoulder_angles_isb(_upright(), hum, side)[0], torch.tensor([0.0, 0.0, 30.0], dtype=F64),
            atol=1e-9, rtol=0,
        )

    def test_shoulder_isb_matches_scipy_zxz(self):
        from torchmocap.kinematics import shoulder_angles_isb

        rng = np.random.default_rng(9)
        e = np.stack([rng.uniform(-170, 170, 40), rng.uniform(5, 175, 40), rng.uniform(-170, 170, 40)], -1)
        rel = Rotation.from_euler("ZXZ", e, degrees=True).as_matrix()
        prox = Rotation.random(40, random_state=10).as_matrix()
        out = shoulder_angles_isb(torch.from_numpy(prox), torch.from_numpy(prox @ rel), "left").numpy()
        np.testing.assert_allclose(out, np.stack([-e[:, 0], e[:, 1], -e[:, 2]], -1), atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_joint_angles_on_cuda_match_cpu():
    from torchmocap.kinematics import shoulder_angles_isb

    prox = torch.from_numpy(Rotation.random(64, random_state=11).as_matrix()).float()
    dist = torch.from_numpy(Rotation.random(64, random_state=12).as_matrix()).float()
    for joint in ("left_knee", "right_ankle"):
        gpu = joint_angles(prox.cuda(), dist.cuda(), joint)
        assert gpu.device.type == "cuda" and gpu.dtype == torch.float32
        torch.testing.assert_close(gpu.cpu(), joint_angles(prox, dist, joint), atol=1e-4, rtol=0)
    gpu = shoulder_angles_isb(prox.cuda(), dist.cuda(), "right")
    torch.testing.assert_close(gpu.cpu(), shoulder_angles_isb(prox, dist, "right"), atol=1e-4, rtol=0)
