"""The subject file: ``subject.npz`` round-trips, every run folder writes one, ``torchmocap subject``
fits one on a trial, and ``torchmocap run --subject`` tracks with its body and joints as they are.

One small synthetic capture (8 cameras at 320x240, 6 gait frames, a body drawn from the shape space
off the repository's grid, anny-free) is tracked by the real command line.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchmocap import names
from torchmocap.body.shape_space import load_shape_space
from torchmocap.body.subject import Subject, load_subject, save_subject
from torchmocap.cli import main
from torchmocap.errors import TorchmocapError
from torchmocap.utils import torch_threads

FAST = ["hull.voxel_size=0.02", "output.overlays=false", "output.plots=false", "body.num_points=1500",
        "track.solve.iterations=8", "track.first_frame.iterations=20", "body.shape.rounds=2"]


def run_cli(argv) -> int:
    with torch_threads(1):
        return main([str(a) for a in argv])


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import synthesize

    space = load_shape_space()
    beta = torch.zeros(10, dtype=torch.float64)
    beta[:] = torch.tensor([1.2, -0.8, 0.6, 1.0, 1.5, -1.5, 1.5, -1.5, 1.5, -1.5], dtype=torch.float64)
    out = tmp_path_factory.mktemp("subject") / "capture"
    body = space.model(beta, 1.0, sex="male", dtype=torch.float64)
    with torch_threads(1):
        synthesize(out, body, get_motion("gait", 6, 30), ring_rig(8, size=(320, 240)), write_masks=False)
    (out / "truth_shape.json").write_text(json.dumps(space.measures(beta)))
    return out


def test_round_trip(tmp_path):
    s = Subject(coefficients=np.linspace(-1, 1, 7), scale=1.013, joints=np.random.default_rng(0).normal(size=(14, 3)),
                sex="female", stature=1.62, volume=0.061, hip_width=0.18, source="cap", shape_space="space v1")
    got = load_subject(save_subject(tmp_path / "s.npz", s))
    for f in ("coefficients", "joints"):
        np.testing.assert_array_equal(getattr(got, f), getattr(s, f))
    assert (got.scale, got.sex, got.stature, got.volume, got.hip_width, got.source, got.shape_space) == \
        (s.scale, s.sex, s.stature, s.volume, s.hip_width, s.source, s.shape_space)


def test_bad_subject_files_name_the_file(tmp_path):
    with pytest.raises(TorchmocapError, match="nothere.npz: subject file not found"):
        load_subject(tmp_path / "nothere.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(TorchmocapError, match="junk.npz: not a subject file"):
        load_subject(tmp_path / "junk.npz")
    np.savez(tmp_path / "partial.npz", format_version=np.int32(1), coefficients=np.zeros(3))
    with pytest.raises(TorchmocapError, match="partial.npz: missing field"):
        load_subject(tmp_path / "partial.npz")
    s = Subject(coefficients=np.zeros(3), scale=1.0, joints=np.full((14, 3), np.nan))
    with pytest.raises(TorchmocapError, match="bad.npz: non-finite"):
        load_subject(save_subject(tmp_path / "bad.npz", s))


def test_subject_model_uses_its_joints():
    space = load_shape_space()
    j = space.joints(torch.zeros(5, dtype=torch.float64)).numpy() + 0.01
    m = Subject(coefficients=np.zeros(5), scale=1.0, joints=j).model(space, dtype=torch.float64)
    np.testing.assert_allclose(m.joints.numpy(), j)
    np.testing.assert_allclose(m.rest_frames[:, :3, 3].numpy()[names.SEGMENT_INDEX["left_thigh"]],
                               j[names.JOINT_INDEX["left_hip"]])


def test_subject_command_then_run_with_it(capture, tmp_path):
    """``torchmocap subject`` writes the trial's fitted body and refined joints; a run with
    ``--subject`` tracks with exactly those joints (after moving one knee 2 cm to prove it), skips
    selection and the fit, and its own run folder's subject.npz carries them on."""
    sub = tmp_path / "subj.npz"
    assert run_cli(["subject", "--capture", capture, "--out", sub, *FAST]) == 0
    s = load_subject(sub)
    rep = json.loads((tmp_path / "subj_run" / "report.json").read_text())
    fit = rep["model"]["fit"]
    assert fit is not None and s.coefficients.tolist() == pytest.approx(fit["coefficients"])
    assert s.stature == pytest.approx(fit["stature"]) and s.hip_width == pytest.approx(fit["hip_width"])
    tracked = np.load(tmp_path / "subj_run" / "segment_poses.npz")["rest_joints"]
    np.testing.assert_allclose(s.joints, tracked)
    assert run_cli(["subject", "--capture", capture, "--out", sub, *FAST]) == 2  # exists, no --overwrite
    # the fitted body is this off-grid subject's (stature within 1 cm and closer than the
    # selected model's, hip width within 1 cm, volume within 3 %), and it fits the silhouettes
    # better than the selected repository model does
    truth = json.loads((capture / "truth_shape.json").read_text())
    start = fit["start"]
    assert abs(fit["stature"] - truth["stature"]) < min(0.01, abs(start["stature"] - truth["stature"]))
    assert fit["hip_width"] == pytest.approx(truth["hip_width"], abs=0.01)
    assert fit["volume"] == pytest.approx(truth["volume"], rel=0.03)
    none = tmp_path / "none"
    assert run_cli(["run", "--capture", capture, "--out", none, "body.fit=none", *FAST]) == 0
    iou = {k: np.mean(list(json.loads((d / "report.json").read_text())["silhouette_iou_mean"].values()))
           for k, d in (("fit", tmp_path / "subj_run"), ("none", none))}
    assert iou["fit"] > iou["none"] + 0.01

    s.joints[names.JOINT_INDEX["left_knee"]] += [0.0, 0.0, 0.02]
    moved = save_subject(tmp_path / "moved.npz", s)
    out = tmp_path / "run"
    assert run_cli(["run", "--capture", capture, "--out", out, "--subject", moved, *FAST]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["model"]["reason"] == "body.subject set" and "fit" not in rep["model"]
    assert "candidates" not in rep["model"]  # no selection
    np.testing.assert_allclose(np.load(out / "segment_poses.npz")["rest_joints"], s.joints, atol=1e-6)
    again = load_subject(out / "subject.npz")
    np.testing.assert_allclose(again.joints, s.joints, atol=1e-6)
    np.testing.assert_allclose(again.coefficients, s.coefficients)
