"""Faults in the middle of a trial, injected into one synthetic capture: each ends in flagged
frames (naming the camera when one is to blame), while the other frames are tracked as well as
without the fault.

One gait capture (8 cameras at 320x240, 10 frames, background plates, no masks) is tracked as it
is and with one fault at a time:

- **a covered camera**: cam02's frames 3-5 are black;
- **a second person crossing**: another body, rendered by the same cameras 0.9 m to the
  subject's side walking the other way, is pasted over the frames 4-6 of every camera;
- **a late camera**: cam03's video lags by LAG frames (its frame t shows frame t - LAG; its first
  frames repeat frame 0).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from torchmocap.cli import main
from torchmocap.io.csv import read_frame_flags_csv, read_joint_centers_csv
from torchmocap.utils import torch_threads

T, SIZE, FPS = 10, (320, 240), 30.0
FAST = ["hull.voxel_size=0.02", "output.overlays=false", "output.plots=false", "body.num_points=1500",
        "track.solve.iterations=8", "track.first_frame.iterations=20"]
DARK = (3, 4, 5)
CROSSING = (4, 5, 6)
LAG = 3


def _run(cap: Path, out: Path) -> dict:
    with torch_threads(1):
        assert main(["run", "--capture", str(cap), "--out", str(out), *FAST]) == 0
    rep = json.loads((out / "report.json").read_text())
    jc, _, _ = read_joint_centers_csv(out / "joint_centers.csv")
    truth, _, _ = read_joint_centers_csv(cap / "ground_truth.csv")
    rep["error_mm"] = np.linalg.norm(jc - truth, axis=-1).mean(1) * 1000  # (T,)
    rep["flag_column"] = read_frame_flags_csv(out / "joint_centers.csv")
    return rep


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from torchmocap.body import load_repository
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import subject_with_own_chain, synthesize

    root = tmp_path_factory.mktemp("faults")
    repo = load_repository()
    rig = ring_rig(8, size=SIZE)
    base = root / "clean"
    with torch_threads(1):
        synthesize(base, subject_with_own_chain(repo.model(0).double(), 0.01), get_motion("gait", T, FPS), rig,
                   write_masks=False)
        other = get_motion("gait", T, FPS)
        other.root_translation[:, 0] = 0.3 - other.root_translation[:, 0]  # walking back ...
        other.root_translation[:, 1] += 0.9  # ... 0.9 m to the side
        p2 = root / "person2"
        synthesize(p2, subject_with_own_chain(repo.model(5).double(), 0.01), other, rig, write_masks=True)
    dark = root / "dark"
    shutil.copytree(base, dark)
    for f in sorted((dark / "images" / "cam02").iterdir())[DARK[0]:DARK[-1] + 1]:
        cv2.imwrite(str(f), np.zeros((SIZE[1], SIZE[0], 3), np.uint8))
    crossing = root / "crossing"
    shutil.copytree(base, crossing)
    for cam in sorted((crossing / "images").iterdir()):
        for f in sorted(cam.iterdir())[CROSSING[0]:CROSSING[-1] + 1]:
            img, o = cv2.imread(str(f)), cv2.imread(str(p2 / "images" / cam.name / f.name))
            m = cv2.imread(str(p2 / "silhouettes" / cam.name / f.name), cv2.IMREAD_GRAYSCALE) > 127
            img[m] = o[m]  # the second person in front
            cv2.imwrite(str(f), img)
    late = root / "late"
    shutil.copytree(base, late)
    files = sorted((base / "images" / "cam03").iterdir())
    for t, f in enumerate(files):
        shutil.copyfile(files[max(t - LAG, 0)], late / "images" / "cam03" / f.name)
    return {k: _run(c, root / f"run_{k}")
            for k, c in (("clean", base), ("dark", dark), ("crossing", crossing), ("late", late))}


def _flagged(rep) -> dict[int, set]:
    out: dict[int, set] = {}
    for f in rep["frame_flags"]:
        out.setdefault(f["frame"], set()).add((f["check"], f["camera"]))
    return out


def test_the_clean_capture_has_no_flag(runs):
    assert runs["clean"]["frame_flags"] == [], runs["clean"]["frame_flags"]
    assert runs["clean"]["flag_column"] == [""] * T


def _clean_frames_tracked_as_well(rep, clean, bad):
    """The frames without the fault: their mean joint error at most 1 mm above the clean run's.
    One-sided: a fault that changes the start or the volume changes every frame a little (the
    crossing's clean frames measured 24.7 mm against 26.1 mm without it, 2026-12-20; the covered
    camera's 26.6 against 26.2, its frames 6-7 after the fault 1.5 mm worse than without)."""
    ok = [t for t in range(T) if t not in bad]
    a, b = rep["error_mm"][ok].mean(), clean["error_mm"][ok].mean()
    assert a <= b + 1.0, f"clean frames: {a:.1f} mm with the fault, {b:.1f} mm without"


def test_a_covered_camera_is_named_in_its_frames_and_the_rest_is_unchanged(runs):
    rep, flagged = runs["dark"], _flagged(runs["dark"])
    assert set(flagged) == set(DARK), rep["frame_flags"]
    for t in DARK:
        assert ("iou", "cam02") in flagged[t]
        assert "iou:cam02" in rep["flag_column"][t].split(";")
    _clean_frames_tracked_as_well(rep, runs["clean"], DARK)


def test_a_second_person_is_flagged_without_blaming_a_camera(runs):
    rep, flagged = runs["crossing"], _flagged(runs["crossing"])
    hit = [t for t in CROSSING if t in flagged]
    assert len(hit) >= 0.95 * len(CROSSING), rep["frame_flags"]
    assert set(flagged) <= set(CROSSING), rep["frame_flags"]
    for t in hit:
        assert all(cam is None for _, cam in flagged[t]), flagged[t]
    _clean_frames_tracked_as_well(rep, runs["clean"], CROSSING)


def test_a_late_camera_is_named(runs):
    rep, flagged = runs["late"], _flagged(runs["late"])
    # cam03's frames 1.. show an earlier frame: the flags are there; the IoU flags all name cam03,
    # in most frames after the lag (where the body moved in LAG frames); the wrong mask also cuts
    # the strict hull where it is not overruled, so some frames carry angle flags too (measured
    # 2026-12-20: IoU flags in 5 of frames 3-9, angle flags in frames 2 and 7)
    assert set(flagged) <= set(range(1, T)), rep["frame_flags"]
    iou = {t for t, v in flagged.items() for check, cam in v if check.startswith("iou")}
    assert all(cam == "cam03" for v in flagged.values() for check, cam in v if check.startswith("iou"))
    moved = range(LAG, T)
    assert len([t for t in moved if t in iou]) >= 0.5 * len(moved), rep["frame_flags"]
    assert {f["camera"] for f in rep["mask_faults"]} == {"cam03"}
    assert "iou:cam03" in rep["flag_column"][LAG].split(";")
