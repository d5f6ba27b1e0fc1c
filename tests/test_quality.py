"""Per-frame flags (torchmocap.quality): each check on hand-made runs whose faults are known."""
from __future__ import annotations

import numpy as np
import pytest

from torchmocap.errors import ConfigError
from torchmocap.quality import ANGLE_RANGES, QualityConfig, frame_flags, summarize_flags

T, C, J = 10, 4, 14
CAMS = [f"cam{c + 1:02d}" for c in range(C)]


def _run(seed=0):
    """A clean run: IoU 0.9 +- 0.01, angles mid-range, joints moving 1 cm per frame at 30 fps."""
    g = np.random.default_rng(seed)
    iou = 0.9 + 0.01 * g.standard_normal((T, C))
    angles = {f"{s}_{j}": np.tile([[20.0, 2.0, 3.0]], (T, 1)) for s in ("left", "right") for j in ("hip", "knee", "ankle")}
    times = np.arange(T) / 30.0
    jc = np.zeros((T, J, 3)) + (0.01 * np.arange(T))[:, None, None]
    return dict(frames=list(range(100, 100 + T)), valid=np.ones(T, bool), iou=iou, cameras=CAMS, angles=angles,
                joint_centers=jc, times=times)


def test_a_clean_run_has_no_flag():
    assert frame_flags(**_run()) == []
    assert summarize_flags([], T) == f"0/{T}"


def test_a_camera_whose_iou_drops_is_named():
    r = _run()
    r["iou"][[3, 4], 2] = 0.3  # cam03 covered in two frames
    fl = frame_flags(**r)
    assert [(f["frame"], f["camera"], f["check"]) for f in fl] == [(103, "cam03", "iou"), (104, "cam03", "iou")]
    assert "0.30 in cam03" in fl[0]["reason"]
    assert summarize_flags(fl, T) == f"2/{T} (iou cam03: 2)"


def test_a_camera_wrong_in_most_frames_is_measured_against_the_others():
    r = _run()
    r["iou"][2:, 1] = 0.45  # cam02 wrong from frame 2 on (a late video): its own median is 0.45
    fl = frame_flags(**r)
    assert [(f["frame"], f["camera"]) for f in fl] == [(100 + t, "cam02") for t in range(2, T)]
    assert "the cameras' median 0.90; its own, 0.45" in fl[0]["reason"]


def test_a_drop_in_most_cameras_blames_none_of_them():
    r = _run()
    r["iou"][5, :3] = 0.5  # 3 of 4 cameras in frame 105 (a second person crossing)
    r["iou"][7, :2] = 0.5  # 2 of 4 in frame 107: still two cameras named
    fl = frame_flags(**r)
    assert [(f["frame"], f["camera"], f["check"]) for f in fl] == [
        (105, None, "iou_many"), (107, "cam01", "iou"), (107, "cam02", "iou")]
    assert "3 of 4 cameras (cam01, cam02, cam03; worst 0.50)" in fl[0]["reason"]


def test_a_model_that_matches_no_mask_is_flagged_without_a_camera():
    r = _run()
    r["iou"][:] = 0.2  # every camera, every frame: nothing is "below its median", all below the floor
    fl = frame_flags(**r)
    assert len(fl) == T and all(f["camera"] is None and f["check"] == "iou_all" for f in fl)


@pytest.mark.parametrize("joint, k, value", [("left_ankle", 1, 178.0), ("right_knee", 0, -40.0),
                                             ("left_hip", 2, 120.0)])
def test_angles_outside_the_range_of_motion(joint, k, value):
    r = _run()
    r["angles"][joint][6, k] = value
    fl = frame_flags(**r)
    assert [(f["frame"], f["check"]) for f in fl] == [(106, "angle")]
    assert fl[0]["reason"].startswith(f"{joint} {('flexion', 'adduction', 'rotation')[k]} {value:.0f} deg")
    # the same value inside a range widened past it is no flag
    lo, hi = ANGLE_RANGES[joint.split("_")[1]][k]
    margin = max(lo - value, value - hi) + 1
    assert frame_flags(**r, config=QualityConfig(angle_margin_deg=margin)) == []


def test_a_jump_flags_the_later_frame():
    r = _run()
    r["joint_centers"][5:] += np.array([0.8, 0.0, 0.0])  # 0.8 m in 1/30 s: 24 m/s
    fl = frame_flags(**r)
    assert [(f["frame"], f["check"]) for f in fl] == [(105, "jump")]
    assert "since frame 104" in fl[0]["reason"]


def test_untracked_frames_are_flagged_and_skipped_by_the_other_checks():
    r = _run()
    r["valid"][[2, 7]] = False
    r["joint_centers"][[2, 7]] = np.nan
    r["iou"][[2, 7]] = np.nan
    fl = frame_flags(**r, not_tracked={2: "empty hull"})
    assert [(f["frame"], f["check"], f["reason"]) for f in fl] == [
        (102, "not_tracked", "not tracked: empty hull"), (107, "not_tracked", "not tracked")]


def test_thresholds_are_checked():
    with pytest.raises(ConfigError, match="quality.min_iou"):
        QualityConfig(min_iou=-1)


# ------------------------------------------------------------------------- through a real run
@pytest.fixture(scope="module")
def dark_camera_run(tmp_path_factory):
    """A small synthetic gait capture (4 cameras at 320x240, 6 frames) whose cam02 is covered
    (black frames) in frames 2 and 3, tracked end to end with plate subtraction."""
    import cv2

    from torchmocap.body import load_repository
    from torchmocap.cameras import ring_rig
    from torchmocap.cli import main
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import subject_with_own_chain, synthesize
    from torchmocap.utils import torch_threads

    root = tmp_path_factory.mktemp("quality")
    cap = root / "capture"
    subject = subject_with_own_chain(load_repository().model(0).double(), 0.01)
    with torch_threads(1):
        synthesize(cap, subject, get_motion("gait", 6, 30), ring_rig(4, size=(320, 240)), write_masks=False)
    frames = sorted((cap / "images" / "cam02").iterdir())
    for f in frames[2:4]:
        cv2.imwrite(str(f), np.zeros((240, 320, 3), np.uint8))
    fast = ["hull.voxel_size=0.02", "output.overlays=false", "body.num_points=1500", "track.solve.iterations=8",
            "track.first_frame.iterations=20"]
    with torch_threads(1):
        assert main(["run", "--capture", str(cap), "--out", str(root / "run"), *fast]) == 0
    import json

    return json.loads((root / "run" / "report.json").read_text())


def test_a_covered_camera_is_named_in_the_frames_it_was_covered(dark_camera_run):
    rep = dark_camera_run
    iou = [(f["frame"], f["camera"]) for f in rep["frame_flags"] if f["check"] == "iou"]
    assert set(iou) == {(2, "cam02"), (3, "cam02")}, rep["frame_flags"]
    assert any(w.startswith("flagged frames:") for w in rep["warnings"])
    # the IoU of the covered frames (a black frame against the plate: all foreground) is far below
    # the camera's other frames
    cam = np.asarray(rep["silhouette_iou"]["cam02"], dtype=float)
    assert cam[[2, 3]].max() < 0.3 < cam[[0, 1, 4, 5]].min()


def test_a_run_whose_masks_match_nothing_fails_with_what_to_do(tmp_path, capsys):
    """Masks that do not show the person (here: each camera's mask a random box in 5 of 6 frames)
    give a hull the model cannot match; the run refuses (exit 2, one line naming the method and
    what to check) instead of writing a wrong result, and quality.min_matched_fraction=0 writes it
    anyway, with every bad frame flagged."""
    import cv2

    from torchmocap.body import load_repository
    from torchmocap.cameras import ring_rig
    from torchmocap.cli import main
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import subject_with_own_chain, synthesize
    from torchmocap.utils import torch_threads

    cap = tmp_path / "capture"
    subject = subject_with_own_chain(load_repository().model(0).double(), 0.01)
    with torch_threads(1):
        synthesize(cap, subject, get_motion("gait", 6, 30), ring_rig(4, size=(320, 240)), write_masks=True)
    g = np.random.default_rng(0)
    for cam in sorted((cap / "silhouettes").iterdir()):
        for f in sorted(cam.iterdir())[1:]:
            m = np.zeros((240, 320), np.uint8)
            x, y = g.integers(0, 200), g.integers(0, 120)
            m[y:y + 100, x:x + 60] = 255
            cv2.imwrite(str(f), m)
    fast = ["hull.voxel_size=0.02", "output.overlays=false", "body.num_points=1500", "track.solve.iterations=8",
            "track.first_frame.iterations=20"]
    with torch_threads(1):
        rc = main(["run", "--capture", str(cap), "--out", str(tmp_path / "run"), *fast])
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error:" in ln]  # (progress bars aside)
    assert rc == 2 and len(err) == 1 and err[0].startswith("torchmocap run: error: "), err
    assert "frames were tracked with the model matching the masks" in err[0]
    assert "silhouettes.method=masks" in err[0] and "check the silhouettes/ masks" in err[0]
    assert not (tmp_path / "run").exists()
    with torch_threads(1):
        assert main(["run", "--capture", str(cap), "--out", str(tmp_path / "run"), *fast,
                     "quality.min_matched_fraction=0"]) == 0
    import json

    rep = json.loads((tmp_path / "run" / "report.json").read_text())
    bad = {f["frame"] for f in rep["frame_flags"] if f["check"] in ("not_tracked", "iou_all")}
    assert bad >= {1, 2, 3, 4, 5} - {f for f, v in zip(rep["frames"], rep["valid"]) if not v} and len(bad) >= 4, rep["frame_flags"]
