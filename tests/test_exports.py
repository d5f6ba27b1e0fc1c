"""Exports that load in the lab's tools: an OpenSim coordinates file named after the model's
coordinates, and a C3D of the segments' 6-DOF frames that ``torchmocap angles`` reads back."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchmocap import names
from torchmocap.errors import TorchmocapError
from torchmocap.io.c3d import (PIG_SEGMENTS, angles_from_c3d, pig_segment_frames, read_c3d, segment_frame_points,
                               write_segments_c3d)
from torchmocap.io.mot import opensim_coordinates, read_mot_columns, write_opensim_mot
from torchmocap.kinematics import LOWER_LIMB_JOINTS, all_joint_angles

# The coordinates of OpenSim's Rajagopal et al. 2016 full-body model (Rajagopal2015.osim), as the
# model file names them: the reference the shipped mapping must use.
RAJAGOPAL = {
    "pelvis_tilt", "pelvis_list", "pelvis_rotation", "pelvis_tx", "pelvis_ty", "pelvis_tz",
    *(f"{c}_{s}" for s in "rl" for c in ("hip_flexion", "hip_adduction", "hip_rotation", "knee_angle",
                                           "ankle_angle", "subtalar_angle", "mtp_angle", "arm_flex", "arm_add",
                                           "arm_rot", "elbow_flex", "pro_sup", "wrist_flex", "wrist_dev")),
    "lumbar_extension", "lumbar_bending", "lumbar_rotation",
}


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def _frames(T: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random world anatomical frames of all 15 segments, T frames, with one gap (frame 2)."""
    rng = np.random.default_rng(seed)
    out = {}
    for seg in names.SEGMENTS:
        f = np.zeros((T, 4, 4))
        for t in range(T):
            R = _rot("z", rng.uniform(-180, 180)) @ _rot("y", rng.uniform(-80, 80)) @ _rot("x", rng.uniform(-90, 90))
            f[t, :3, :3], f[t, :3, 3], f[t, 3, 3] = R, rng.uniform([-2, -2, 0], [2, 2, 2]), 1.0
        f[2] = np.nan
        out[seg] = f
    return out


def test_segment_points_are_the_inverse_of_the_pig_reader():
    frames = _frames(5)
    pts = segment_frame_points(frames, axis_length=0.1)
    assert set(pts) == {PIG_SEGMENTS[s] + k for s in names.SEGMENTS for k in "OALP"}
    # A, L, P lie 10 cm from O (Plug-in Gait stores the axes as points)
    ok = np.isfinite(pts["PELO"]).all(1)
    for k in "ALP":
        np.testing.assert_allclose(np.linalg.norm(pts["PEL" + k][ok] - pts["PELO"][ok], axis=1), 0.1, atol=1e-12)
    back = pig_segment_frames(pts)  # with the thorax and arm frames turned to our convention
    for seg in names.SEGMENTS:
        b = back[seg].numpy()
        np.testing.assert_allclose(b[ok], frames[seg][ok], atol=1e-12, err_msg=seg)
        assert np.isnan(b[~ok]).all()
    # the thorax is stored with Plug-in Gait's own axes (Z down, Y right): 180 deg about X from ours
    R = (pts["TRXP"] - pts["TRXO"])[ok] / 0.1
    np.testing.assert_allclose(R, -frames["trunk"][ok][:, :3, 2], atol=1e-12)


def test_the_c3d_gives_its_angles_back(tmp_path):
    frames = _frames(6, seed=1)
    ref = all_joint_angles({s: torch.as_tensor(f) for s, f in frames.items()}, LOWER_LIMB_JOINTS)
    jc = {j: np.random.default_rng(2).uniform(0, 1, (6, 3)) for j in names.JOINTS}
    path = tmp_path / "segments.c3d"
    labels = write_segments_c3d(path, 50.0, frames, joint_centers=jc,
                                angles={j: ref[j].numpy() for j in LOWER_LIMB_JOINTS})
    c3d = read_c3d(path)
    assert set(labels) == set(c3d["points"]) | set(c3d["angles"])
    np.testing.assert_allclose(c3d["points"]["left_knee"], jc["left_knee"], atol=1e-6)  # mm in float32
    rows = angles_from_c3d(path)
    got = np.array([r[3:] for r in rows], dtype=float).reshape(6, len(LOWER_LIMB_JOINTS), 3)
    for k, j in enumerate(LOWER_LIMB_JOINTS):
        want = ref[j].numpy()
        ok = np.isfinite(want).all(1)
        assert ok.sum() == 5
        np.testing.assert_allclose(got[ok, k], want[ok], atol=0.01, err_msg=j)
        assert np.isnan(got[~ok, k]).all()  # the gap stays a gap
    np.testing.assert_allclose([r[1] for r in rows[::len(LOWER_LIMB_JOINTS)]], np.arange(6) / 50.0, atol=1e-12)


def test_opensim_coordinates_follow_the_shipped_mapping(tmp_path):
    mapping = opensim_coordinates()
    coords = mapping["coordinates"]
    assert {c["coordinate"] for c in coords} <= RAJAGOPAL
    assert len({c["coordinate"] for c in coords}) == len(coords)
    assert {c["joint"] for c in coords} == set(LOWER_LIMB_JOINTS)
    T = 4
    rng = np.random.default_rng(3)
    angles = {j: rng.uniform(-60, 60, (T, 3)) for j in LOWER_LIMB_JOINTS}
    angles["left_knee"][1] = np.nan
    times = np.arange(T) / 100.0
    cols = write_opensim_mot(tmp_path / "c.mot", angles, times)
    table, header = read_mot_columns(tmp_path / "c.mot")
    assert header == ["time", *cols] == ["time", *(c["coordinate"] for c in coords)]
    np.testing.assert_allclose(table[:, 0], times, atol=1e-8)
    axis = {"flexion": 0, "adduction": 1, "rotation": 2}
    for c in coords:
        want = c["sign"] * angles[c["joint"]][:, axis[c["angle"]]]
        np.testing.assert_allclose(table[:, header.index(c["coordinate"])], want, atol=1e-7, equal_nan=True)
    # hip flexion, knee flexion and ankle dorsiflexion are the sagittal angles, positive as ours
    assert {(c["coordinate"][:-2], c["angle"], c["sign"]) for c in coords if c["coordinate"].endswith("_r")} == {
        ("hip_flexion", "flexion", 1), ("hip_adduction", "adduction", 1), ("hip_rotation", "rotation", 1),
        ("knee_angle", "flexion", 1), ("ankle_angle", "flexion", 1)}
    with pytest.raises(TorchmocapError, match="has an OpenSim coordinate"):
        write_opensim_mot(tmp_path / "d.mot", {"neck": np.zeros((T, 3))}, times)
