"""scripts/pose_drift.py: how steadily the tracked segments follow the true ones."""
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from torchmocap import names
from torchmocap.errors import TorchmocapError

ROOT = Path(__file__).resolve().parents[1]
S, J = names.NUM_SEGMENTS, names.NUM_JOINTS


@pytest.fixture(scope="module")
def pd():
    spec = importlib.util.spec_from_file_location("pose_drift", ROOT / "scripts" / "pose_drift.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _about(point, rotvec, shift=(0.0, 0.0, 0.0)):
    """A (4, 4) rotation about ``point`` followed by a translation ``shift``."""
    T = np.eye(4)
    R = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, :3] = R
    T[:3, 3] = point - R @ point + np.asarray(shift)
    return T


def _write(tmp, true, joints, tracked, valid):
    cap, run = tmp / "cap", tmp / "run"
    (cap / "truth").mkdir(parents=True)
    run.mkdir()
    np.savez(cap / "truth" / "segment_poses.npz", poses=true, joints=joints)
    T = len(tracked)
    np.savez(run / "segment_poses.npz", poses=tracked, valid=valid, frames=np.arange(T))
    return cap, run


def _scene(T=20, seed=0):
    g = np.random.default_rng(seed)
    joints = g.normal(0, 0.3, (J, 3))
    true = np.tile(np.eye(4), (T, S, 1, 1))
    for t in range(T):
        for s in range(S):
            true[t, s] = _about(g.normal(0, 0.3, 3), g.normal(0, 0.5, 3), g.normal(0, 0.5, 3))
    return true, joints


def test_a_constant_misregistration_is_no_drift(pd, tmp_path):
    true, joints = _scene()
    g = np.random.default_rng(1)
    A = np.stack([_about(g.normal(0, 0.2, 3), g.normal(0, 0.3, 3), g.normal(0, 0.05, 3)) for _ in range(S)])
    cap, run = _write(tmp_path, true, joints, true @ A, np.ones(len(true), bool))
    r = pd.drift(cap, run)
    assert r["frames"] == len(true)
    for v in r["segments"].values():
        assert v["rotation_rms_deg"] < 1e-5 and v["translation_rms_mm"] < 1e-6


def test_a_known_wobble_and_shift_are_measured(pd, tmp_path):
    true, joints = _scene()
    ref = pd._reference_points(joints)
    theta, d = math.radians(3.0), 0.004
    T = len(true)
    tracked = true.copy()
    for t in range(T):
        sgn = 1.0 if t % 2 else -1.0
        for s in range(S):
            # a constant turn about the reference point, then a wobble of ±3° about it and ±4 mm
            A = _about(ref[s], np.array([0.2, -0.1, 0.3]))
            W = _about(ref[s], np.array([sgn * theta, 0.0, 0.0]), (0.0, sgn * d, 0.0))
            tracked[t, s] = true[t, s] @ W @ A
    valid = np.ones(T, bool)
    valid[3] = False
    tracked[3] = np.nan  # a frame that was not tracked is left out, not a NaN in the result
    cap, run = _write(tmp_path, true, joints, tracked, valid)
    r = pd.drift(cap, run)
    assert r["frames"] == T - 1
    for seg, v in r["segments"].items():
        # one frame fewer of one sign: the mean moves a little off the middle
        assert v["rotation_rms_deg"] == pytest.approx(3.0, rel=0.01), seg
        assert v["translation_rms_mm"] == pytest.approx(4.0, rel=0.01), seg
        assert v["rotation_max_deg"] >= v["rotation_rms_deg"]


def test_missing_truth_is_a_clear_error(pd, tmp_path):
    (tmp_path / "run").mkdir()
    with pytest.raises(TorchmocapError, match="truth.*segment_poses.npz|segment_poses.npz"):
        pd.drift(tmp_path / "cap", tmp_path / "run")
    assert pd.main([str(tmp_path / "cap"), str(tmp_path / "run")]) == 2
