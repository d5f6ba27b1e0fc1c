"""Round-trip and format tests of torchmocap.io (CSV, TRC, MOT, C3D, BVH)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchmocap import names as N
from torchmocap.errors import TorchmocapError
from torchmocap.io.bvh import bvh_forward_kinematics, read_bvh, write_bvh
from torchmocap.io.c3d import read_c3d, write_c3d
from torchmocap.io.csv import (
    read_angles_csv,
    read_joint_centers_csv,
    write_angles_csv,
    write_joint_centers_csv,
)
from torchmocap.io.mot import read_mot, write_mot
from torchmocap.io.trc import read_trc, write_trc

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
RATE = 60.0


def _centers(T=7, J=N.NUM_JOINTS, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(T, J, 3)) * 0.4 + np.array([0.0, 0.0, 1.0])
    x[2, 3] = np.nan  # one joint missing in one frame
    x[4] = np.nan  # a whole frame missing
    return x


def _angles(T=7, K=6, seed=1):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-120, 120, size=(T, K, 3))
    a[1, 0] = np.nan
    a[5, :, 2] = np.nan
    return a


def _same_with_nans(a, b, atol):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    assert np.array_equal(np.isnan(a), np.isnan(b)), "gaps moved"
    np.testing.assert_allclose(a[~np.isnan(a)], b[~np.isnan(b)], atol=atol, rtol=0)


# ----------------------------------------------------------------------------------- CSV
class TestCSV:
    def test_joint_centers_round_trip_with_gaps(self, tmp_path):
        x = _centers()
        t = np.arange(len(x)) / RATE
        p = tmp_path / "joint_centers.csv"
        write_joint_centers_csv(p, torch.from_numpy(x), t, N.JOINTS)
        lines = p.read_text().splitlines()
        assert lines[0] == "frame,time,joint,x,y,z"
        assert len(lines) == 1 + x.shape[0] * x.shape[1]
        gap_line = lines[1 + 2 * N.NUM_JOINTS + 3]
        assert gap_line.startswith(f"2,{float(t[2])!r},{N.JOINTS[3]},")
        assert gap_line.endswith(",,,") and "nan" not in p.read_text().lower()
        y, t2, names = read_joint_centers_csv(p)
        _same_with_nans(y, x, 0.0)
        np.testing.assert_array_equal(t2, t)
        assert names == list(N.JOINTS)

    def test_angles_round_trip_with_gaps(self, tmp_path):
        a = _angles()
        names = ["left_knee", "right_knee", "left_hip", "right_hip", "left_ankle", "right_ankle"]
        t = np.arange(len(a)) / RATE
        p = tmp_path / "angles.csv"
        write_angles_csv(p, a, t, names)
        assert p.read_text().splitlines()[0] == "frame,time,joint,flexion,adduction,rotation"
        b, t2, n2 = read_angles_csv(p)
        _same_with_nans(b, a, 0.0)
        assert n2 == names

    def test_csv_errors(self, tmp_path):
        with pytest.raises(TorchmocapError, match="joint names"):
            write_joint_centers_csv(tmp_path / "a.csv", np.zeros((2, 3, 3)), np.zeros(2), ["a"])
        bad = tmp_path / "bad.csv"
        bad.write_text("frame,time,joint,x,y\n")
        with pytest.raises(TorchmocapError, match="bad.csv"):
            read_joint_centers_csv(bad)


# ----------------------------------------------------------------------------------- TRC
class TestTRC:
    @pytest.mark.parametrize("units", ["m", "mm"])
    @pytest.mark.parametrize("up", ["y", "z"])
    def test_round_trip(self, tmp_path, units, up):
        x = _centers()
        p = tmp_path / "joint_centers.trc"
        write_trc(p, x, RATE, N.JOINTS, units=units, up=up)
        d = read_trc(p, up=up)
        _same_with_nans(d["points"], x, 1e-6)
        assert d["names"] == list(N.JOINTS) and d["rate"] == RATE and d["units"] == units
        np.testing.assert_array_equal(d["frames"], np.arange(1, len(x) + 1))

    def test_header_gaps_and_y_up(self, tmp_path):
        x = _centers()
        p = tmp_path / "jc.trc"
        write_trc(p, x, RATE, N.JOINTS, units="mm")
        lines = p.read_text().splitlines()
        assert lines[0].startswith("PathFileType\t4")
        head = dict(zip(lines[1].split("\t"), lines[2].split("\t")))
        assert float(head["DataRate"]) == RATE and head["Units"] == "mm"
        assert int(head["NumFrames"]) == 7 and int(head["NumMarkers"]) == N.NUM_JOINTS
        assert lines[3].split("\t")[:3] == ["Frame#", "Time", N.JOINTS[0]]
        row0 = lines[6].split("\t")
        assert len(row0) == 2 + 3 * N.NUM_JOINTS
        # Y up in mm: the file's Y column is our world z, its Z column is -y
        np.testing.assert_allclose(float(row0[3]), x[0, 0, 2] * 1000, atol=1e-5)
        np.testing.assert_allclose(float(row0[4]), -x[0, 0, 1] * 1000, atol=1e-5)
        gap = lines[6 + 4].split("\t")[2:]
        assert gap == [""] * (3 * N.NUM_JOINTS)  # the missing frame is empty, not zeros


# ----------------------------------------------------------------------------------- MOT
class TestMOT:
    def test_round_trip_and_header(self, tmp_path):
        a = _angles()
        names = list(("left_knee", "right_knee", "left_hip", "right_hip", "left_ankle", "right_ankle"))
        t = np.arange(len(a)) / RATE
        p = tmp_path / "angles.mot"
        write_mot(p, a, t, names)
        lines = p.read_text().splitlines()
        end = lines.index("endheader")
        header = lines[:end]
        assert "inDegrees=yes" in header and f"nRows={len(a)}" in header
        assert f"nColumns={1 + 3 * len(names)}" in header
        cols = lines[end + 1].split("\t")
        assert cols[:4] == ["time", "left_knee_flexion", "left_knee_adduction", "left_knee_rotation"]
        assert "NaN" in lines[end + 3]  # frame 1 has a gap
        b, t2, n2 = read_mot(p)
        _same_with_nans(b, a, 1e-7)
        np.testing.assert_allclose(t2, t, atol=1e-8)
        assert n2 == names

    def test_not_a_mot(self, tmp_path):
        p = tmp_path / "x.mot"
        p.write_text("time\ta\n0\t1\n")
        with pytest.raises(TorchmocapError, match="endheader"):
            read_mot(p)


# ----------------------------------------------------------------------------------- C3D
class TestC3D:
    def test_round_trip_points_angles_gaps(self, tmp_path):
        import ezc3d

        x = _centers()
        a = _angles(K=2)
        pts = {n: x[:, j] for j, n in enumerate(N.JOINTS)}
        ang = {"LKneeAngles": a[:, 0], "RKneeAngles": a[:, 1]}
        p = tmp_path / "out.c3d"
        write_c3d(p, RATE, pts, ang)
        d = read_c3d(p)
        assert d["rate"] == RATE and d["units"] == "mm" and d["frames"] == len(x)
        assert set(d["points"]) == set(N.JOINTS) and set(d["angles"]) == set(ang)
        for n in N.JOINTS:
            _same_with_nans(d["points"][n], pts[n], 1e-6)  # float32 in mm
        for n in ang:
            # a C3D point is present or missing as a whole: a partly NaN angle is a gap
            expect = np.where(np.isnan(ang[n]).any(1, keepdims=True), np.nan, ang[n])
            _same_with_nans(d["angles"][n], expect, 1e-4)  # degrees, not scaled as lengths
        raw = ezc3d.c3d(str(p))
        res = raw["data"]["meta_points"]["residuals"][0]
        labels = raw["parameters"]["POINT"]["LABELS"]["value"]
        assert res[labels.index(N.JOINTS[3]), 2] == -1 and res[labels.index(N.JOINTS[0]), 2] >= 0
        assert (res[:, 4][: len(N.JOINTS)] == -1).all()
        assert raw["parameters"]["POINT"]["ANGLES"]["value"] == list(ang)

    def test_units_unlabeled_residual_and_zero_gaps(self, tmp_path):
        import ezc3d

        T = 5
        c = ezc3d.c3d()
        c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
        c["parameters"]["POINT"]["LABELS"]["value"] = ["A", "*12", "B"]
        c["parameters"]["POINT"]["UNITS"]["value"] = ["m"]
        pts = np.ones((4, 3, T))
        pts[:3, 0] = np.arange(T)[None] * 0.5 + 1.0
        pts[:3, 2, 1] = 0.0  # all-zero point = gap
        c["data"]["points"] = pts
        res = np.zeros((1, 3, T))
        res[0, 0, 3] = -1.0  # negative residual = gap
        c["data"]["meta_points"] = {"residuals": res, "camera_masks": np.zeros((7, 3, T), dtype=bool)}
        p = tmp_path / "m.c3d"
        c.write(str(p))
        d = read_c3d(p)
        assert set(d["points"]) == {"A", "B"}  # unlabeled skipped
        assert set(read_c3d(p, keep_unlabeled=True)["points"]) == {"A", "*12", "B"}
        A = d["points"]["A"]
        assert np.isnan(A[3]).all() and not np.isnan(np.delete(A, 3, 0)).any()
        np.testing.assert_allclose(A[0], [1.0, 1.0, 1.0], atol=1e-6)  # metres kept as metres
        assert np.isnan(d["points"]["B"][1]).all() and not np.isnan(d["points"]["B"][0]).any()

    def test_golden_file_reads_in_metres(self):
        path = DATA / "mocap" / "pycgm_Movement_trial.c3d"
        if not path.is_file():
            pytest.skip("golden C3D not available")
        d = read_c3d(path)
        assert d["rate"] == 120.0 and d["frames"] == 323 and d["units"] == "mm"
        assert not any(k.startswith("*") for k in d["points"])
        asis = np.linalg.norm(d["points"]["LASI"] - d["points"]["RASI"], axis=1)
        assert 0.15 < np.nanmedian(asis) < 0.4  # inter-ASIS distance in metres
        assert "LKneeAngles" in d["angles"] and "LKneeAngles" not in d["points"]
        assert "LHipPower" in d["other"]

    def test_missing_file(self, tmp_path):
        with pytest.raises(TorchmocapError, match="nope.c3d"):
            read_c3d(tmp_path / "nope.c3d")


# ----------------------------------------------------------------------------------- BVH
def _chain_poses(T=6, seed=0):
    """Random rest joint centres and world-from-rest poses that keep every joint together."""
    rng = np.random.default_rng(seed)
    rest = rng.normal(size=(N.NUM_JOINTS, 3)) * 0.3 + np.array([0.0, 0.0, 1.0])
    R = Rotation.random(T * N.NUM_SEGMENTS, random_state=seed).as_matrix().reshape(T, N.NUM_SEGMENTS, 3, 3)
    poses = np.zeros((T, N.NUM_SEGMENTS, 4, 4))
    poses[..., 3, 3] = 1.0
    poses[..., :3, :3] = R
    poses[:, 0, :3, 3] = rng.normal(size=(T, 3))
    for s in sorted(range(1, N.NUM_SEGMENTS), key=lambda s: N.SEGMENT_DEPTH[s]):
        p, q = N.SEGMENT_PARENT[s], rest[N.SEGMENT_JOINT[s]]
        qw = poses[:, p, :3, :3] @ q + poses[:, p, :3, 3]
        poses[:, s, :3, 3] = qw - poses[:, s, :3, :3] @ q
    return rest, poses


def _joint_centers(rest, poses):
    """(T, J, 3) joint centres predicted by the proximal segment."""
    return np.stack(
        [poses[:, p, :3, :3] @ rest[j] + poses[:, p, :3, 3] for j, (p, _) in enumerate(N.JOINT_PAIRS)], 1
    )


class TestBVH:
    @pytest.mark.parametrize("units", ["cm", "m"])
    def test_forward_kinematics_of_read_back_file(self, tmp_path, units):
        rest, poses = _chain_poses()
        p = tmp_path / "motion.bvh"
        write_bvh(p, rest, torch.from_numpy(poses), RATE, units=units)
        b = read_bvh(p, units=units)
        pos, rot = bvh_forward_kinematics(b)
        idx = {n: i for i, n in enumerate(b["names"])}
        assert set(idx) == set(N.SEGMENTS)
        # each BVH joint sits at its segment's proximal joint centre
        expect = _joint_centers(rest, poses)
        got = np.stack([pos[:, idx[N.SEGMENTS[c]]] for (_, c) in N.JOINT_PAIRS], 1)
        np.testing.assert_allclose(got, expect, atol=1e-6)
        # root at the mid-hip point, global rotations equal the segment rotations
        hips = 0.5 * (rest[N.JOINT_INDEX["left_hip"]] + rest[N.JOINT_INDEX["right_hip"]])
        np.testing.assert_allclose(pos[:, idx["pelvis"]], poses[:, 0, :3, :3] @ hips + poses[:, 0, :3, 3], atol=1e-6)
        order = [idx[s] for s in N.SEGMENTS]
        np.testing.assert_allclose(rot[:, order], poses[..., :3, :3], atol=1e-7)
        assert b["rate"] == pytest.approx(RATE)

    def test_structure_is_valid_bvh(self, tmp_path):
        rest, poses = _chain_poses(T=3)
        p = tmp_path / "motion.bvh"
        write_bvh(p, rest, poses, RATE)
        text = p.read_text()
        lines = text.splitlines()
        assert lines[0] == "HIERARCHY" and lines[1] == "ROOT pelvis"
        assert text.count("{") == text.count("}")
        assert len(re.findall(r"^\s*JOINT ", text, re.M)) == N.NUM_SEGMENTS - 1
        assert len(re.findall(r"^\s*End Site", text, re.M)) == 5  # head, 2 hands, 2 feet
        chans = [int(m) for m in re.findall(r"CHANNELS (\d+)", text)]
        assert chans == [6] + [3] * (N.NUM_SEGMENTS - 1)
        m = lines.index("MOTION")
        assert lines[m + 1] == "Frames: 3" and lines[m + 2].startswith("Frame Time: ")
        assert float(lines[m + 2].split(":")[1]) == pytest.approx(1 / RATE)
        assert all(len(ln.split()) == sum(chans) for ln in lines[m + 3:])
        # Y up: the root's Yposition is the world height in cm
        root_z = (poses[0, 0, :3, :3] @ (0.5 * (rest[8] + rest[11])) + poses[0, 0, :3, 3])[2]
        assert float(lines[m + 3].split()[1]) == pytest.approx(root_z * 100, abs=1e-5)

    def test_gaps_are_nan_not_zero(self, tmp_path):
        rest, poses = _chain_poses(T=4)
        poses[2, N.SEGMENT_INDEX["left_shank"]] = np.nan
        p = tmp_path / "gap.bvh"
        write_bvh(p, rest, poses, RATE)
        b = read_bvh(p)
        pos, _ = bvh_forward_kinematics(b)
        idx = {n: i for i, n in enumerate(b["names"])}
        assert np.isnan(pos[2, idx["left_foot"]]).all()  # the ankle hangs on the shank
        assert np.isfinite(pos[2, idx["left_shank"]]).all()  # the knee does not
        assert np.isfinite(np.delete(pos, 2, 0)).all()
        gappy = b["motion"]
        missing = np.isnan(gappy[2])
        assert missing.sum() == 6  # left shank and left foot rotations (3 channels each)
        write_bvh(p, rest, poses, RATE, fill_gaps="hold")
        held = read_bvh(p)["motion"]
        assert np.isfinite(held).all()
        np.testing.assert_array_equal(held[2, missing], held[1, missing])
        np.testing.assert_array_equal(held[2, ~missing], gappy[2, ~missing])

    def test_reads_real_cmu_file(self):
        path = DATA / "mocap" / "cmu_12_01_walk.bvh"
        if not path.is_file():
            pytest.skip("CMU BVH not available")
        b = read_bvh(path, units="in")
        assert b["motion"].shape == (524, sum(len(c) for c in b["channels"]))
        assert b["rate"] == pytest.approx(120.0, rel=1e-3)
        pos, rot = bvh_forward_kinematics(b)
        assert np.isfinite(pos).all()
        np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
        # limb lengths are constant through the motion (rigid chain)
        for j, p in enumerate(b["parents"]):
            if p >= 0:
                bone = np.linalg.norm(pos[:, j] - pos[:, p], axis=1)
                assert np.ptp(bone) < 1e-9

    def test_bad_inputs(self, tmp_path):
        rest, poses = _chain_poses(T=2)
        with pytest.raises(TorchmocapError, match="rest_joint_centers"):
            write_bvh(tmp_path / "a.bvh", rest[:5], poses, RATE)
        with pytest.raises(TorchmocapError, match="units"):
            write_bvh(tmp_path / "a.bvh", rest, poses, RATE, units="furlong")
        bad = tmp_path / "bad.bvh"
        bad.write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Zrotation\n}\n"
                       "MOTION\nFrames: 2\nFrame Time: 0.1\n0 0 0\n")
        with pytest.raises(TorchmocapError, match="Frames: 2"):
            read_bvh(bad)
