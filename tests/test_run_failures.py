"""A failed run says what to check and leaves no empty or half-written run folder
(docs/run_folder.md, "A failed run")."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from torchmocap.calibration import write_calibration
from torchmocap.cameras import ring_rig
from torchmocap.config import RunConfig
from torchmocap.errors import TorchmocapError
from torchmocap.pipeline import STAGING_FOLDER, Pipeline
from torchmocap.utils import torch_threads

T = 3
SIZE = (64, 48)


@pytest.fixture(scope="module")
def blank_capture(tmp_path_factory) -> Path:
    """Three cameras, three grey frames, and a silhouettes/ folder whose masks are all zero."""
    cap = tmp_path_factory.mktemp("blank") / "capture"
    rig = ring_rig(3, size=SIZE)
    cap.mkdir()
    write_calibration(rig, cap / "calibration.toml")
    (cap / "capture.json").write_text(json.dumps({"fps": 30}))
    for cam in rig.names:
        (cap / "images" / cam).mkdir(parents=True)
        (cap / "silhouettes" / cam).mkdir(parents=True)
        for f in range(T):
            cv2.imwrite(str(cap / "images" / cam / f"{f:06d}.png"), np.full((SIZE[1], SIZE[0], 3), 90, np.uint8))
            cv2.imwrite(str(cap / "silhouettes" / cam / f"{f:06d}.png"), np.zeros((SIZE[1], SIZE[0]), np.uint8))
    return cap


def _pipeline() -> Pipeline:
    cfg = RunConfig()
    cfg.hull.voxel_size = 0.05
    return Pipeline(cfg, progress=False)


def test_empty_masks_say_what_to_check_and_leave_no_folder(blank_capture, tmp_path):
    out = tmp_path / "runs" / "r1"  # neither folder exists yet
    with torch_threads(1), pytest.raises(TorchmocapError) as err:
        _pipeline().run(blank_capture, out)
    msg = str(err.value)
    assert "report.md" not in msg  # it pointed at a report that is never written
    assert str(blank_capture) in msg and "non-empty visual hull" in msg
    assert "cam01 0.0%" in msg and "cam03 0.0%" in msg  # the foreground of the masks it got
    assert "silhouettes.method=auto chose masks" in msg
    assert "silhouettes/ images are blank" in msg and "silhouettes.method=median" in msg
    assert not (tmp_path / "runs").exists()  # what the run created is gone, parents included


def test_failed_run_keeps_a_folder_it_did_not_make_and_leaves_no_emptied_one(blank_capture, tmp_path):
    empty = tmp_path / "mine"
    empty.mkdir()
    with torch_threads(1), pytest.raises(TorchmocapError, match="non-empty visual hull"):
        _pipeline().run(blank_capture, empty)
    assert empty.is_dir() and list(empty.iterdir()) == []  # the user's folder stays, empty as it was
    # --overwrite clears the old run when the run starts (prepare_run_folder): a failed run leaves
    # no run, and no empty folder; a capture kept inside the folder (the demo's capture/) stays
    old = tmp_path / "old"
    old.mkdir()
    (old / "report.json").write_text('{"old": true}')
    (old / "joint_centers.csv").write_text("old")
    with torch_threads(1), pytest.raises(TorchmocapError, match="non-empty visual hull"):
        _pipeline().run(blank_capture, old, overwrite=True)
    assert not old.exists()
    (old / "capture" / "images").mkdir(parents=True)
    (old / "report.json").write_text('{"old": true}')
    with torch_threads(1), pytest.raises(TorchmocapError, match="non-empty visual hull"):
        _pipeline().run(blank_capture, old, overwrite=True)
    assert sorted(p.name for p in old.iterdir()) == ["capture"]


def test_a_writer_that_raises_midway_leaves_nothing_half_written(tmp_path, monkeypatch):
    """The run's files go to a staging folder and move into --out only once all are written."""
    import json
    from types import SimpleNamespace

    from torchmocap.outputs import RUN_COMPLETE

    pipe = _pipeline()
    seen = {}
    result = SimpleNamespace(valid=[True, True, False], report={
        "capture": "capture", "silhouette_iou_mean": {"cam01": 0.8, "cam02": 0.9},
        "frame_flags": [{"frame": 2, "check": "not_tracked"}, {"frame": 2, "check": "jump"}]})

    def fake_run(capture_dir, out_path, stage, truth):
        seen["stage"] = stage
        assert stage == out_path / STAGING_FOLDER and stage.is_dir()
        (stage / "report.json").write_text("new")
        (stage / "plots").mkdir()
        (stage / "plots" / "a.png").write_text("new")
        if truth == "fail":
            raise TorchmocapError("a writer failed")
        return result

    monkeypatch.setattr(pipe, "_run", fake_run)
    out = tmp_path / "new"
    with pytest.raises(TorchmocapError, match="a writer failed"):
        pipe.run("capture", out, truth="fail")
    assert not out.exists()
    mine = tmp_path / "mine"  # a folder of the user's, with a file of theirs, and no run
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(TorchmocapError, match="a writer failed"):
        pipe.run("capture", mine, truth="fail")
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]  # nothing half-written beside it
    # success: published into --out, the staging folder gone, and the completion marker written
    assert pipe.run("capture", mine) is result
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt", "plots", "report.json", RUN_COMPLETE]
    assert (mine / "report.json").read_text() == "new" and (mine / "plots" / "a.png").read_text() == "new"
    assert not seen["stage"].exists()
    done = json.loads((mine / RUN_COMPLETE).read_text())
    assert (done["capture"], done["frames"], done["flagged_frames"]) == ("capture", 3, 1)
    assert done["mean_iou"] == pytest.approx(0.85)
    assert pipe.run("capture", out) is result and (out / "report.json").read_text() == "new"


def test_masks_that_do_not_meet_point_at_the_calibration(blank_capture, tmp_path):
    """Non-empty masks in corners no two cameras share: the message says the silhouettes are there
    and the calibration (or the hull settings) is what to check."""
    import shutil

    cap = tmp_path / "capture"
    shutil.copytree(blank_capture, cap)
    corners = [(slice(0, 8), slice(0, 8)), (slice(-8, None), slice(-8, None)), (slice(0, 8), slice(-8, None))]
    for cam, (ys, xs) in zip(("cam01", "cam02", "cam03"), corners):
        m = np.zeros((SIZE[1], SIZE[0]), np.uint8)
        m[ys, xs] = 255
        for f in range(T):
            cv2.imwrite(str(cap / "silhouettes" / cam / f"{f:06d}.png"), m)
    with torch_threads(1), pytest.raises(TorchmocapError) as err:
        _pipeline().run(cap, tmp_path / "run")
    msg = str(err.value)
    assert "cam01 2.1%" in msg and "masks are not empty" in msg and "calibration" in msg, msg
    assert not (tmp_path / "run").exists()
