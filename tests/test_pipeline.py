"""End to end through the command line: a small synthetic capture -> ``torchmocap run`` -> every
run-folder file read back with the project's own readers; the config round trip; bad input to
``run`` (one clear line on stderr, no traceback); the help texts and ``calib show``.

One capture (4 cameras at 200x150, 6 gait frames) is synthesised per session and tracked once with
settings that keep the run short; the pipeline runs with one intra-op thread (several times
faster than two on a loaded 2-core machine, see :func:`torchmocap.utils.torch_threads`).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from torchmocap import names
from torchmocap.cli import main
from torchmocap.io.csv import read_angles_csv, read_joint_centers_csv
from torchmocap.io.mot import read_mot
from torchmocap.io.trc import read_trc
from torchmocap.kinematics import LOWER_LIMB_JOINTS
from torchmocap.utils import torch_threads

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

T = 6
CAMERAS = 4
SIZE = (320, 240)
FAST = ["hull.voxel_size=0.02", "output.overlays=true", "output.overlay_frames=1", "body.num_points=1500",
        "track.solve.iterations=8", "track.first_frame.iterations=20"]


def run_cli(argv) -> int:
    with torch_threads(1):
        return main([str(a) for a in argv])


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    from torchmocap.body import load_repository
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import subject_with_own_chain, synthesize

    out = tmp_path_factory.mktemp("pipeline") / "capture"
    subject = subject_with_own_chain(load_repository().model(0).double(), 0.01)
    with torch_threads(1):
        synthesize(out, subject, get_motion("gait", T, 30), ring_rig(CAMERAS, size=SIZE), write_masks=False)
    return out


@pytest.fixture(scope="module")
def run_folder(capture) -> Path:
    out = capture.parent / "run"
    rc = run_cli(["run", "--capture", capture, "--out", out, *FAST])
    assert rc == 0
    return out


# ---------------------------------------------------------------------------------- the run folder
def test_run_writes_every_file(run_folder, capture):
    out = run_folder
    # joint centres: T frames x 14 joints, in names.JOINTS order, all tracked
    jc, times, jn = read_joint_centers_csv(out / "joint_centers.csv")
    assert jn == list(names.JOINTS)
    assert jc.shape == (T, names.NUM_JOINTS, 3)
    assert np.isfinite(jc).all()
    np.testing.assert_allclose(times, np.arange(T) / 30.0, rtol=0, atol=1e-9)

    # the TRC holds the same points (Y up in the file, read back to Z up), in metres
    trc = read_trc(out / "joint_centers.trc")
    assert trc["names"] == list(names.JOINTS)
    assert trc["rate"] == pytest.approx(30.0)
    np.testing.assert_allclose(trc["points"], jc, rtol=0, atol=2e-6)  # written with 6 decimals

    # angles: CSV and MOT agree, lower-limb joints, degrees
    ang, at, an = read_angles_csv(out / "angles.csv")
    assert an == list(LOWER_LIMB_JOINTS)
    assert ang.shape == (T, len(LOWER_LIMB_JOINTS), 3) and np.isfinite(ang).all()
    mot, mt, mn = read_mot(out / "angles.mot")
    assert mn == an
    np.testing.assert_allclose(mot, ang, rtol=0, atol=1e-7)
    np.testing.assert_allclose(mt, at, rtol=0, atol=1e-7)
    # against the capture's true angles (written by synth): the knees' flexion. Measured
    # 2026-12-19: mean absolute error 21.3 deg (left; its foot is tracked turned over in this tiny
    # 4-camera run) and 6.6 deg (right); a knee bent the wrong way or a mirrored leg gives 60+ deg
    true_ang, _, true_names = read_angles_csv(capture / "truth" / "angles.csv")
    knee_err = [np.abs(ang[:, an.index(k), 0] - true_ang[:, true_names.index(k), 0]).mean()
                for k in ("left_knee", "right_knee")]
    assert max(knee_err) < 27.0 and min(knee_err) < 12.0, knee_err

    # segment poses: (T, 15, 4, 4) rigid transforms, with the selected model's joints at the CSV's
    with np.load(out / "segment_poses.npz") as z:
        poses, valid, pt, frames = z["poses"], z["valid"], z["times"], z["frames"]
        segs = list(z["segments"])
        model = str(z["model"])
    assert poses.shape == (T, names.NUM_SEGMENTS, 4, 4)
    assert valid.shape == (T,) and valid.all()
    np.testing.assert_array_equal(frames, np.arange(T))
    np.testing.assert_allclose(pt, times, atol=1e-9)
    assert segs == list(names.SEGMENTS)
    R = poses[..., :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    np.testing.assert_array_equal(poses[..., 3, :], np.broadcast_to([0, 0, 0, 1], poses[..., 3, :].shape))

    # the report
    rep = json.loads((out / "report.json").read_text())
    for key in ("capture", "frames", "times", "cameras", "fps", "silhouette_method", "grid", "model", "valid",
                "residual_rms_m", "icp_iterations", "joint_mismatch_m", "hull", "silhouette_iou",
                "silhouette_iou_mean", "warnings", "timings_s", "device", "overlays"):
        assert key in rep, key
    assert rep["frames"] == list(range(T)) and rep["valid"] == [True] * T   # frames tracked == T
    assert rep["cameras"] == [f"cam{c + 1:02d}" for c in range(CAMERAS)]
    assert rep["silhouette_method"] == "plate"  # the synthetic capture has background plates
    assert rep["model"]["name"] == model
    import torch

    from torchmocap.body import load_repository

    from torchmocap.body.shape_space import load_shape_space

    selected = load_repository().model(int(rep["model"]["selected"])).double()
    fit = rep["model"]["fit"]  # the default: the shape fitted to the capture, from the selected model
    assert rep["model"]["selected_name"] == selected.name and model == f"fitted ({selected.name})"
    body = load_shape_space().model(torch.tensor(fit["coefficients"]), fit["scale"], dtype=torch.float64)
    assert fit["stature"] == pytest.approx(float(body.stature)) and fit["volume"] == pytest.approx(float(body.volume))
    # subject.npz: that body and the joints the last pass tracked with
    from torchmocap.body.subject import load_subject

    subj = load_subject(out / "subject.npz")
    np.testing.assert_allclose(subj.coefficients, fit["coefficients"])
    posed = body.posed_joints(torch.as_tensor(poses)).numpy()
    # the CSV holds the midpoints of the two segments' predictions of each (possibly refined)
    # joint, so the repository joints carried by the poses lie near them, not on them (measured
    # <= 10 mm); 3 cm still catches a mis-ordered joint (neighbours are >= 10 cm apart) or a unit bug
    assert np.linalg.norm(posed - jc, axis=-1).max() < 0.03
    # ... and the run folder gives its joint centres back exactly: the midpoints of the soft poses'
    # two predictions of the rest joints that tracking used (scaled and refined)
    with np.load(out / "segment_poses.npz") as z:
        soft, q = z["soft_poses"], z["rest_joints"]
    pairs = np.asarray(names.JOINT_PAIRS)
    pred = np.einsum("tjpik,jpk->tjpi", soft[:, :, :3, :3][:, pairs], np.stack([q, q], 1)) + soft[:, :, :3, 3][:, pairs]
    np.testing.assert_allclose(0.5 * (pred[:, :, 0] + pred[:, :, 1]), jc, rtol=0, atol=1e-6)
    assert np.abs(q - body.joints.numpy()).max() > 1e-4  # the refined joints, not the fitted body's own
    np.testing.assert_allclose(subj.joints, q)
    assert set(rep["joint_mismatch_m"]) == set(names.JOINTS)
    assert len(rep["residual_rms_m"]) == T and all(np.isfinite(rep["residual_rms_m"]))
    # frame_flags: the angle check flags exactly the frames whose angles.csv values leave the
    # range of motion (in this tiny 4-camera run the left foot is tracked turned over in frames 3-5)
    from torchmocap.quality import ANGLE_RANGES

    out_of_range = {int(f) for k, j in enumerate(an) for i, (lo, hi) in enumerate(ANGLE_RANGES[j.split("_")[1]])
                    for f in np.nonzero((ang[:, k, i] < lo) | (ang[:, k, i] > hi))[0]}
    assert {f["frame"] for f in rep["frame_flags"] if f["check"] == "angle"} == out_of_range
    assert all(set(f) == {"frame", "camera", "check", "reason"} for f in rep["frame_flags"])
    for c, v in rep["silhouette_iou_mean"].items():
        # measured 2026-12-19: 0.773-0.794 per camera (4 cameras at 320x240); 0.05 below that
        assert v is not None and 0.72 < v <= 1, (c, v)

    md = (out / "report.md").read_text()
    assert md.startswith("# torchmocap run report")
    for png in ("residuals", "iou", "joint_mismatch", "joint_trajectories", "knee_angles"):
        assert f"plots/{png}.png" in md
        assert cv2.imread(str(out / "plots" / f"{png}.png")) is not None, png

    # one overlay frame: the cameras side by side at the frame's height
    pngs = sorted((out / "overlays").glob("*.png"))
    assert len(pngs) == 1 and rep["overlays"] == [f"overlays/{pngs[0].name}"]
    img = cv2.imread(str(pngs[0]))
    assert img.shape == (SIZE[1], CAMERAS * SIZE[0], 3)

    # config.yaml is the resolved config with the overrides in it
    from torchmocap.config import load_config

    cfg = load_config(out / "config.yaml")
    assert cfg.track.solve.iterations == 8 and cfg.body.num_points == 1500 and cfg.output.overlay_frames == 1


def test_joint_centres_match_the_truth(run_folder, capture):
    jc, _, jn = read_joint_centers_csv(run_folder / "joint_centers.csv")
    truth, _, tn = read_joint_centers_csv(capture / "ground_truth.csv")
    assert tn == jn
    err_mm = np.linalg.norm(jc - truth, axis=-1) * 1000
    per_joint = dict(zip(jn, err_mm.mean(0).round(1)))
    # 4 cameras at 320x240 px, 2 cm voxels, 6 frames, a 1.57 m subject tracked with another
    # repository body: a coarse hull. Measured 2026-12-19: 40.1 mm mean (right elbow 72 mm, left
    # ankle 61 mm, the shoulders 20-30 mm; 80.9 mm on 2026-12-13, before the contour rays and
    # skinning); bounded 15 mm above that. A lost, flipped or mirrored track measured 127-150 mm
    # and more; the accuracy of the method is measured by scripts/benchmark_accuracy.py, not here.
    assert err_mm.mean() < 55.0, f"mean joint-centre error {err_mm.mean():.1f} mm; per joint {per_joint}"


def test_config_round_trip_is_bit_for_bit(run_folder, capture):
    out2 = capture.parent / "run_again"
    assert run_cli(["run", run_folder / "config.yaml", "--capture", capture, "--out", out2]) == 0
    a, ta, na = read_joint_centers_csv(run_folder / "joint_centers.csv")
    b, tb, nb = read_joint_centers_csv(out2 / "joint_centers.csv")
    assert na == nb
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ta, tb)
    assert (run_folder / "config.yaml").read_text() == (out2 / "config.yaml").read_text()


# ---------------------------------------------------------------------------------- bad input
def _fails_with(capsys, argv, *words) -> str:
    capsys.readouterr()
    rc = run_cli(argv)
    err = capsys.readouterr().err
    assert rc != 0
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln.strip() and "frame/s" not in ln]
    assert len(lines) == 1, err
    for w in words:
        assert w.lower() in lines[0].lower(), (w, lines[0])
    return lines[0]


def test_missing_capture_folder(tmp_path, capsys):
    _fails_with(capsys, ["run", "--capture", tmp_path / "nowhere", "--out", tmp_path / "r"], "nowhere", "not")
    assert not (tmp_path / "r" / "report.json").exists()


def test_missing_calibration(capture, tmp_path, capsys):
    cap = tmp_path / "nocalib"
    shutil.copytree(capture, cap, ignore=shutil.ignore_patterns("calibration.toml"))
    _fails_with(capsys, ["run", "--capture", cap, "--out", tmp_path / "r", *FAST], "calibration", str(cap))


def test_camera_names_that_do_not_match_the_media(capture, tmp_path, capsys):
    cap = tmp_path / "renamed"
    shutil.copytree(capture, cap)
    (cap / "images" / "cam02").rename(cap / "images" / "side")
    line = _fails_with(capsys, ["run", "--capture", cap, "--out", tmp_path / "r", *FAST], "side")
    assert "cam02" in line


def test_corrupt_video(capture, tmp_path, capsys):
    cap = tmp_path / "video_capture"
    (cap / "videos").mkdir(parents=True)
    shutil.copy(capture / "calibration.toml", cap / "calibration.toml")
    for c in range(CAMERAS):
        name = f"cam{c + 1:02d}"
        w = cv2.VideoWriter(str(cap / "videos" / f"{name}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, SIZE)
        assert w.isOpened()
        for f in range(3):
            w.write(cv2.imread(str(capture / "images" / name / f"{f:06d}.png")))
        w.release()
    (cap / "videos" / "cam03.avi").write_bytes(bytes(range(256)) * 40)
    _fails_with(capsys, ["run", "--capture", cap, "--out", tmp_path / "r", *FAST], "cam03")


def test_unknown_config_key(capture, tmp_path, capsys):
    _fails_with(capsys, ["run", "--capture", capture, "--out", tmp_path / "r", "icp.bogus=1"], "icp.bogus")
    _fails_with(capsys, ["run", "--capture", capture, "--out", tmp_path / "r", "hull.voxel_size=fine"],
                "hull.voxel_size")
    assert not (tmp_path / "r" / "report.json").exists()


def test_existing_run_is_refused_unless_overwrite(run_folder, capture, capsys):
    before = (run_folder / "joint_centers.csv").read_bytes()
    _fails_with(capsys, ["run", "--capture", capture, "--out", run_folder, *FAST], "already", "--overwrite")
    assert (run_folder / "joint_centers.csv").read_bytes() == before  # untouched
    # --overwrite replaces it (here with a shorter run: 3 frames, no overlays or plots)
    assert run_cli(["run", "--capture", capture, "--out", run_folder, "--overwrite", *FAST, "stop=3",
                    "output.overlays=false", "output.plots=false"]) == 0
    assert not (run_folder / "overlays").exists() and not (run_folder / "plots").exists()
    jc, _, _ = read_joint_centers_csv(run_folder / "joint_centers.csv")
    assert jc.shape == (3, names.NUM_JOINTS, 3)
    assert json.loads((run_folder / "report.json").read_text())["frames"] == [0, 1, 2]


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="CUDA is available here")
def test_cuda_requested_without_cuda(capture, tmp_path, capsys):
    _fails_with(capsys, ["run", "--capture", capture, "--out", tmp_path / "r", "--device", "cuda"],
                "device", "cuda")


def test_two_config_files_are_refused(capture, tmp_path, capsys):
    _fails_with(capsys, ["run", "a.yaml", "--capture", capture, "--out", tmp_path / "r", "b.yaml"],
                "a.yaml", "b.yaml", "=")


# ---------------------------------------------------------------------------------- help, calib
@pytest.mark.parametrize("argv", [["--help"], ["demo", "--help"], ["run", "--help"], ["evaluate", "--help"]])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: torchmocap")


def test_run_arguments_in_any_order():
    from torchmocap.cli import build_parser, split_run_arguments

    p = build_parser()
    for argv in (["run", "--capture", "C", "--out", "R", "a.b=1", "c=2"],
                 ["run", "cfg.yaml", "--capture", "C", "--out", "R", "a.b=1", "c=2"],
                 ["run", "a.b=1", "--capture", "C", "--out", "R", "cfg.yaml", "c=2"]):
        a, extra = p.parse_known_args(argv)
        config, ov = split_run_arguments([*a.args, *extra])
        assert (config, ov) == (("cfg.yaml" if "cfg.yaml" in argv else None), ["a.b=1", "c=2"])


def test_calib_show_on_the_qca_file():
    qca = SHARED_DATA / "pose2sim_demo" / "calibration" / "Calib.qca.txt"
    if not qca.is_file():
        pytest.skip("../shared/data/pose2sim_demo (the Qualisys .qca.txt calibration) is absent")
    r = subprocess.run([sys.executable, "-m", "torchmocap.cli", "calib", "show", str(qca)],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "4 cameras" in lines[0] and lines[1].split()[0] == "camera"
    rows = [ln.split() for ln in lines[2:] if ln.strip() and not ln.startswith("warning:")]
    assert [row[0] for row in rows] == ["cam01", "cam02", "cam03", "cam04"]
    for row in rows:
        assert row[1] == "1088x1920"
        x, y, z, dist = (float(v) for v in row[6:10])
        assert dist == pytest.approx(np.sqrt(x * x + y * y + z * z), abs=2e-3)


@pytest.mark.parametrize("width", [1088, 1080])
def test_iou_masks_keep_each_cameras_field_of_view(width):
    """The down-sampled IoU masks keep each camera's whole field of view.

    The IoU check renders the model with the cameras scaled by ``CameraRig.with_sizes``, which
    maps a full-resolution pixel centre u to ``(u + 0.5) * s - 0.5`` with s = small / full size.
    A disk near the right edge of a 1088-wide camera (the factor 12 does not divide 1088) must
    land where that mapping puts it (IoU >= 0.98 with the analytic disk at the small size); a
    crop to a multiple of the factor shifted it by 0.6 small pixels (IoU 0.944).
    """
    import torch

    from torchmocap.pipeline import _downsample_masks

    H = 1920
    sizes = torch.tensor([[1088, H], [width, H]])
    cu, cv, r = 0.88 * width, 0.5 * H, 150.0
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(1088, dtype=torch.float64), indexing="ij")
    masks = torch.zeros(1, 2, H, 1088, dtype=torch.bool)
    masks[0, 1, :, :width] = (((u - cu) ** 2 + (v - cv) ** 2) < r * r)[:, :width]
    small, small_sizes = _downsample_masks(masks, sizes, 160)
    assert int(small_sizes[1, 0]) == width // 12
    s = small_sizes[1].double() / sizes[1].double()
    ws, hs = int(small_sizes[1, 0]), int(small_sizes[1, 1])
    vs, us = torch.meshgrid(torch.arange(hs, dtype=torch.float64), torch.arange(ws, dtype=torch.float64), indexing="ij")
    # the disk through the same mapping (an ellipse when the two axes scale differently)
    x = (us - ((cu + 0.5) * s[0] - 0.5)) / (r * s[0])
    y = (vs - ((cv + 0.5) * s[1] - 0.5)) / (r * s[1])
    expect = x * x + y * y < 1
    got = small[0, 1, :hs, :ws]
    iou = float((got & expect).sum()) / float((got | expect).sum())
    assert iou >= 0.98, iou


def test_auto_silhouettes_use_the_learned_segmenter_when_installed(capture, tmp_path, monkeypatch):
    """silhouettes.method=auto on a capture without masks or plates: the temporal median without the
    mediapipe extra, the learned segmenter with it; masks and plates come first either way."""
    import shutil

    import torchmocap.pipeline as pl
    from torchmocap.config import load_config

    bare = tmp_path / "bare"
    shutil.copytree(capture, bare)
    shutil.rmtree(bare / "background")
    real = pl._mediapipe_installed
    p = pl.Pipeline(load_config(None, []), progress=False)
    for installed, expect in ((False, "median"), (True, "mediapipe")):
        monkeypatch.setattr(pl, "_mediapipe_installed", lambda: installed)
        assert p.silhouette_method(p.open_capture(bare)) == expect
        assert p.silhouette_method(p.open_capture(capture)) == "plate"
    monkeypatch.setitem(sys.modules, "mediapipe", None)  # an import that fails: not installed
    assert real() is False


def test_a_subject_partly_out_of_the_volume_is_flagged_in_every_frame(capture, tmp_path):
    """A volume that may not grow above 1.2 m (hull.max_extent): the subject's head and trunk are
    cut off in every frame; the run flags each frame hull_cut, says so in the summary warning and
    still writes the run (the feet and legs are there)."""
    out = tmp_path / "run"
    assert run_cli(["run", "--capture", capture, "--out", out, *FAST, "output.overlays=false",
                    "hull.max_extent=[3.0,3.0,1.2]", "quality.min_matched_fraction=0"]) == 0
    rep = json.loads((out / "report.json").read_text())
    cut = sorted(f["frame"] for f in rep["frame_flags"] if f["check"] == "hull_cut")
    assert cut == rep["frames"], rep["frame_flags"]
    assert all("+z" in f["reason"] for f in rep["frame_flags"] if f["check"] == "hull_cut")
    assert any("cuts the subject off in 6 frame(s)" in w for w in rep["warnings"]), rep["warnings"]
    assert any(w.startswith("flagged frames: 6/6") for w in rep["warnings"])


def test_hull_warnings_name_the_capture_frames(capture):
    """A fixed carving volume that cuts the subject's head off: every frame's hull touches the top
    face, and the hull sequence names frames 2..5 of the capture (``start=2``) as cut at +z, although
    the carve runs in batches of 2 that number their frames 0 and 1; one warning lists them."""
    import re as _re

    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline

    cfg = load_config(None, ["start=2", "batch_size=2", "hull.voxel_size=0.03",
                             "hull.bounds=[-1.2,-1.2,0.0,1.2,1.2,1.2]"])
    with torch_threads(1):
        hulls = Pipeline(cfg, progress=False).hulls(Pipeline(cfg, progress=False).open_capture(capture))
    assert hulls.cut == {2: ["+z"], 3: ["+z"], 4: ["+z"], 5: ["+z"]}, hulls.cut
    line = [w for w in hulls.warnings if "cuts the subject off" in w]
    assert len(line) == 1 and "hull.bounds" in line[0] and _re.search(r"frame\(s\) 2, 3, 4, 5 ", line[0]), hulls.warnings


def test_calibration_refinement_without_mediapipe_is_one_line(capture, tmp_path, capsys, monkeypatch):
    """calibration.refine=landmarks needs the mediapipe extra: without it the run stops with the
    pip command, before anything is written."""
    monkeypatch.setitem(sys.modules, "mediapipe", None)  # makes `import mediapipe` fail
    line = _fails_with(capsys, ["run", "--capture", capture, "--out", tmp_path / "r", *FAST,
                                "calibration.refine=landmarks"], "mediapipe", "pip install")
    assert "calibration" in line or "mediapipe" in line
    assert not (tmp_path / "r" / "report.json").exists()


def test_skinned_model_points_carry_the_models_skin_weights():
    # track.terms.skinning: each point blends its two heaviest segments with the model's own weights
    import torch

    from torchmocap.body import load_repository
    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline

    model = load_repository().model(40, dtype=torch.float64)
    rigid = Pipeline(load_config(None, ["track.terms.skinning=false"]), progress=False).model_points(model)
    assert rigid[3] is None
    pipe = Pipeline(load_config(None, ["track.terms.skinning=true", "body.min_skin_weight=0", "body.num_points=4000"]),
                    progress=False)
    pts, nrm, lab, (sec, w) = pipe.model_points(model)
    assert pts.shape == (4000, 3) and sec.shape == lab.shape == w.shape == (4000,)
    assert float(w.min()) >= 0 and float(w.max()) < 1
    assert bool((sec[w > 0] != lab[w > 0]).all()) and bool((sec[w == 0] == lab[w == 0]).all())
    # anny's skin blends over a good part of the body: a point of the rigid core has w = 0, one
    # between two segments shares its weight
    assert 0.05 < float(w.mean()) < 0.4 and float((w == 0).float().mean()) > 0.1
    # the weights are the nearest vertex's, up to the interpolation across the sampled face
    v = model.vertices
    near = torch.cdist(pts.double(), v.double()).argmin(1)
    W = model.skin_weights.double()[near]
    own, other = W.gather(1, lab[:, None])[:, 0], W.gather(1, sec[:, None])[:, 0]
    share = torch.where(w > 0, other / (own + other).clamp(min=1e-12), torch.zeros_like(w))
    assert float((share - w.double()).abs().median()) < 0.05
