"""scripts/chain_bounds.py: what a subject's own chain leaves to any tracker, from its truth."""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchmocap.synthetic import motions, synth
from torchmocap.body import load_repository
from torchmocap.cameras import ring_rig

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cb():
    spec = importlib.util.spec_from_file_location("chain_bounds", ROOT / "scripts" / "chain_bounds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def repo():
    return load_repository()


def _capture(tmp, repo, std, name):
    body = repo.model(40, dtype=torch.float64)
    subject = synth.subject_with_own_chain(body, std, seed=3) if std > 0 else body
    rig = ring_rig(2, size=(64, 48))
    return synth.synthesize(tmp / name, subject, motions.gait(8, 15.0), rig, seed=0, write_masks=False), subject


def test_no_own_chain_leaves_nothing(cb, repo, tmp_path):
    cap, _ = _capture(tmp_path, repo, 0.0, "plain")
    r = cb.bounds(cap, repo)
    assert r["source"] == 40 and r["offset_mm"] == 0.0
    assert max(r["score_true_poses_mm"].values()) < 1e-6  # the prior's start is the truth already
    for k in ("left_knee", "right_knee"):
        assert abs(r["knee_adduction_tilt_deg"][k]["mean"]) < 1e-6


def test_own_chain_offsets_and_what_score_recovers(cb, repo, tmp_path):
    cap, subject = _capture(tmp_path, repo, 0.015, "own")
    r = cb.bounds(cap, repo)
    off = subject.joint_offsets.norm(dim=-1).mean().item() * 1000
    assert r["offset_mm"] == pytest.approx(off, rel=1e-6)
    s = r["score_true_poses_mm"]
    # exact poses: a weaker prior lets the motion move the joints towards the truth, never past
    # what the offsets were
    vals = [s[str(w)] for w in cb.PRIORS]
    assert all(a >= b - 1e-9 for a, b in zip(vals, vals[1:]))
    assert vals[0] <= off + 1e-6 and vals[-1] < 0.9 * off
    tilt = r["knee_adduction_tilt_deg"]
    assert max(abs(tilt[k]["mean"]) for k in tilt) > 0.5  # the displaced joints tilt the axes
    out = tmp_path / "b.json"
    assert cb.main([str(cap), "--json", str(out)]) == 0
    assert json.loads(out.read_text())[0]["offset_mm"] == pytest.approx(r["offset_mm"])
    assert np.isfinite(list(s.values())).all()


def test_a_rom_trial_reveals_every_joint(cb, repo, tmp_path):
    # the functional calibration trial moves every joint about two axes, so SCoRE on the true
    # poses finds the displaced joints exactly once the prior is weak, which no benchmark motion
    # does (the gait above leaves millimetres at the weakest prior)
    body = repo.model(40, dtype=torch.float64)
    subject = synth.subject_with_own_chain(body, 0.015, seed=3)
    rig = ring_rig(2, size=(64, 48))
    cap = synth.synthesize(tmp_path / "rom", subject, motions.rom(24, 4.0), rig, seed=0, write_masks=False)
    s = cb.bounds(cap, repo)["score_true_poses_mm"]
    gait, _ = _capture(tmp_path, repo, 0.015, "gait")
    g = cb.bounds(gait, repo)["score_true_poses_mm"]
    assert s["0.001"] < 0.5 and g["0.001"] > 2.0
    assert s["0.01"] < g["0.01"]
