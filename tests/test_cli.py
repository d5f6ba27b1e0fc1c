"""Every command the README documents, run as a user runs it: through the installed ``torchmocap``
console script, on small inputs made here, with assertions on what it wrote.

One synthetic capture (4 cameras at 320x240, 6 gait frames at 30 fps) is written by ``torchmocap
synth`` and tracked once by ``torchmocap run`` with settings that keep the run to seconds; the other
commands read them (``evaluate``, ``calib``), a C3D written here (``compare``) or the shared data
when present (``angles``, the Pose2Sim calibration). ``test_readme_commands_are_all_tested`` fails
when the README documents a sub-command that has no case here.

Also: the one convention for a user error (exit code 2, one line ``torchmocap <command>: error:
...``, no traceback) for every sub-command, and what ``--overwrite`` does for ``synth``, ``run`` and
``demo``.
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from _cli import run_torchmocap
from torchmocap import names
from torchmocap.cameras import ring_rig
from torchmocap.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
QCA = SHARED_DATA / "pose2sim_demo" / "calibration" / "Calib.qca.txt"
C3D = SHARED_DATA / "mocap" / "pycgm_Movement_trial.c3d"

T, CAMERAS, SIZE, FPS = 6, 4, (320, 240), 30.0
# ``torchmocap synth``'s ring (radius 4 m, the defaults) for SIZE: the calibration it must write
RIG = dict(radius=4.0, size=SIZE)
SYNTH = ["--frames", T, "--cameras", CAMERAS, "--size", f"{SIZE[0]}x{SIZE[1]}", "--fps", FPS, "--subject", 0,
         "--joint-offset", 0.01, "--motion", "gait", "--no-masks"]
# a run of seconds: 2 cm voxels, 1500 model points, short solves, no refinement pass, no pictures
FAST = ["hull.voxel_size=0.02", "body.num_points=1500", "track.solve.iterations=8",
        "track.first_frame.iterations=20", "track.refine.passes=0", "output.overlays=false", "output.plots=false"]


def _ok(r) -> str:
    """The command's stdout, after checking that it succeeded without a traceback."""
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout}\n{r.stderr}"
    assert "Traceback" not in r.stderr
    return r.stdout


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> tuple[Path, str]:
    """``torchmocap synth --out CAP ...``: the capture folder and what the command printed."""
    cap = tmp_path_factory.mktemp("cli") / "capture"
    return cap, _ok(run_torchmocap("synth", "--out", cap, *SYNTH))


@pytest.fixture(scope="module")
def run_folder(capture) -> tuple[Path, str]:
    """``torchmocap run --capture CAP --out RUN [overrides]``: the run folder and its summary."""
    cap, _ = capture
    out = cap.parent / "run"
    return out, _ok(run_torchmocap("run", "--capture", cap, "--out", out, *FAST))


def _rig_close(a, b, atol=1e-9) -> None:
    assert a.names == b.names and torch.equal(a.sizes.cpu(), b.sizes.cpu())
    for k in ("K", "R", "t"):
        np.testing.assert_allclose(getattr(a, k).double().cpu().numpy(), getattr(b, k).double().cpu().numpy(),
                                   rtol=0, atol=atol, err_msg=k)


# ------------------------------------------------------------------------------------ the cases
def case_synth(request, tmp_path, variant):
    from torchmocap.analysis.evaluate import read_truth
    from torchmocap.calibration import read_calibration

    cap, stdout = request.getfixturevalue("capture")
    assert f"({T} frames, {CAMERAS} cameras, motion gait" in stdout
    cams = [f"cam{c:02d}" for c in range(1, CAMERAS + 1)]
    assert sorted(p.name for p in (cap / "images").iterdir()) == cams
    for cam in cams:
        frames = sorted((cap / "images" / cam).glob("*.png"))
        assert [f.name for f in frames] == [f"{t:06d}.png" for t in range(T)]
        img = cv2.imread(str(frames[0]))
        assert img.shape == (SIZE[1], SIZE[0], 3)
        assert (cap / "background" / f"{cam}.png").is_file()
    assert not (cap / "silhouettes").exists()  # --no-masks
    # the calibration written is the ring asked for (no calibration noise by default)
    _rig_close(read_calibration(cap / "calibration.toml"), ring_rig(CAMERAS, **RIG))
    tr = read_truth(cap / "ground_truth.csv")
    assert tr["joints"].shape == (T, names.NUM_JOINTS, 3) and np.isfinite(tr["joints"]).all()
    np.testing.assert_allclose(tr["times"], np.arange(T) / FPS, rtol=0, atol=1e-9)
    hip = tr["joints"][:, names.JOINTS.index("left_hip")]
    assert 0.7 < hip[:, 2].mean() < 1.1  # a standing adult's hip, metres above the floor
    # walking: the hips travel (gait at about 1 m/s for 5 frames at 30 fps: 0.1-0.3 m)
    assert 0.05 < np.linalg.norm(hip[-1, :2] - hip[0, :2]) < 0.5
    assert set(tr["angles"]) >= {"left_knee", "right_knee"}


def case_run(request, tmp_path, variant):
    from torchmocap.config import load_config
    from torchmocap.io.csv import read_angles_csv, read_joint_centers_csv
    from torchmocap.kinematics import LOWER_LIMB_JOINTS

    out, stdout = request.getfixturevalue("run_folder")
    assert f"frames tracked : {T}/{T}" in stdout
    jc, times, jn = read_joint_centers_csv(out / "joint_centers.csv")
    assert jn == list(names.JOINTS) and jc.shape == (T, names.NUM_JOINTS, 3) and np.isfinite(jc).all()
    np.testing.assert_allclose(times, np.arange(T) / FPS, rtol=0, atol=1e-9)
    ang, _, an = read_angles_csv(out / "angles.csv")
    assert an == list(LOWER_LIMB_JOINTS) and ang.shape == (T, len(LOWER_LIMB_JOINTS), 3)
    with np.load(out / "segment_poses.npz") as z:
        assert z["poses"].shape == (T, names.NUM_SEGMENTS, 4, 4)
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"] == list(range(T))
    # tracked model against the observed masks: measured 0.772-0.796 per camera; 0.70 leaves room
    # for other BLAS builds without letting a lost track (IoU < 0.6) pass
    assert set(rep["silhouette_iou_mean"]) == {f"cam{c:02d}" for c in range(1, CAMERAS + 1)}
    assert min(rep["silhouette_iou_mean"].values()) > 0.70, rep["silhouette_iou_mean"]
    # the resolved config holds the overrides (it reproduces the run)
    cfg = load_config(out / "config.yaml")
    assert cfg.hull.voxel_size == 0.02 and cfg.track.refine.passes == 0 and cfg.body.num_points == 1500
    assert not (out / "overlays").exists() and not (out / "plots").exists()  # output.overlays/plots=false
    # the animated body opens in trimesh, with one animation key per frame
    import trimesh

    from torchmocap.io.gltf import read_glb_json

    assert len(trimesh.load(out / "body.glb").geometry) == 1
    doc, _ = read_glb_json(out / "body.glb")
    assert {doc["accessors"][s["input"]]["count"] for s in doc["animations"][0]["samplers"]} == {T}


def case_evaluate(request, tmp_path, variant):
    from torchmocap.analysis.evaluate import read_truth
    from torchmocap.io.csv import read_joint_centers_csv

    cap, _ = request.getfixturevalue("capture")
    run, _ = request.getfixturevalue("run_folder")
    od = tmp_path / "evaluation"
    stdout = _ok(run_torchmocap("evaluate", "--run", run, "--truth", cap / "ground_truth.csv", "--out", od))
    ev = json.loads((od / "evaluation.json").read_text())
    assert ev["frames_evaluated"] == T
    # the number is the run's joint centres against the capture's truth, recomputed here
    jc, _, _ = read_joint_centers_csv(run / "joint_centers.csv")
    truth = read_truth(cap / "ground_truth.csv")["joints"]
    mine = float((np.linalg.norm(jc - truth, axis=-1) * 1000).mean())
    assert ev["mean_joint_error_mm"] == pytest.approx(mine, abs=1e-6)
    # measured 38.8 mm (tests/test_pipeline.py's similar capture: 40.1); 60 mm leaves room for other
    # BLAS builds, while a track that lost the subject or swapped its legs gives 100+ mm
    assert ev["mean_joint_error_mm"] < 60.0, ev["mean_joint_error_mm"]
    assert f"{ev['mean_joint_error_mm']:.1f} mm" in stdout
    assert "knee_flexion_error_deg" in ev  # the truth angles were found beside the truth file
    for png in ("joint_errors.png", "knee_flexion_vs_truth.png"):
        img = cv2.imread(str(od / png))
        assert img is not None and min(img.shape[:2]) > 100, png
    assert "mean joint-centre error" in (od / "evaluation.md").read_text()


def _calibration(request, variant) -> Path:
    if variant == "qca":
        if not QCA.is_file():
            pytest.skip(f"{QCA} is absent")
        return QCA
    cap, _ = request.getfixturevalue("capture")
    return cap / "calibration.toml"


def case_calib_show(request, tmp_path, variant):
    from torchmocap.calibration import read_calibration

    path = _calibration(request, variant)
    stdout = _ok(run_torchmocap("calib", "show", path))
    rig = read_calibration(path)
    lines = stdout.splitlines()
    assert f"{len(rig)} cameras" in lines[0]
    for row in rig.summary_rows():
        line = next(ln for ln in lines if ln.startswith(row["camera"] + " "))
        f = line.split()
        assert f[1] == f"{row['width']}x{row['height']}"
        np.testing.assert_allclose([float(v) for v in f[2:6]], [row[k] for k in ("fx", "fy", "cx", "cy")],
                                   rtol=0, atol=0.005)  # printed with 2 decimals
        np.testing.assert_allclose([float(v) for v in f[6:10]], [*row["center"], np.linalg.norm(row["center"])],
                                   rtol=0, atol=0.0005)  # 3 decimals
        if variant == "synth":  # the ring: 4 m from the vertical axis, 1.5 m high, 320x240
            assert np.hypot(float(f[6]), float(f[7])) == pytest.approx(4.0, abs=0.002)
            assert float(f[8]) == pytest.approx(1.5, abs=0.0005) and f[1] == "320x240"
    if variant == "qca":
        assert len(rig) == 4


def case_calib_convert(request, tmp_path, variant):
    from torchmocap.calibration import read_calibration

    path = _calibration(request, variant)
    out = tmp_path / ("calibration.yaml" if variant == "synth" else "calibration.toml")
    stdout = _ok(run_torchmocap("calib", "convert", path, out))
    src = read_calibration(path)
    assert f"wrote {len(src)} cameras" in stdout
    back = read_calibration(out)
    assert back.meta["format"] == ("opencv" if variant == "synth" else "pose2sim")
    _rig_close(back, src, atol=1e-9)
    np.testing.assert_allclose(back.dist.numpy(), src.dist.numpy(), rtol=0, atol=1e-12)
    if variant == "synth":  # and that is the ring the capture was rendered with
        _rig_close(back, ring_rig(CAMERAS, **RIG))


def case_angles(request, tmp_path, variant):
    """tests/test_kinematics.py checks these angles frame by frame; here: the command writes them.
    Variant ``run``: a run folder's own ``segments.c3d`` gives the run's ``angles.csv`` back (to
    0.01 deg: the frames are stored as float32 millimetre points)."""
    if variant == "run":
        from torchmocap.io.csv import read_angles_csv

        run, _ = request.getfixturevalue("run_folder")
        out = tmp_path / "angles.csv"
        _ok(run_torchmocap("angles", run / "segments.c3d", "--out", out))
        mine, t0, j0 = read_angles_csv(run / "angles.csv")
        back, t1, j1 = read_angles_csv(out)
        assert j1 == j0 and back.shape == mine.shape == (T, 6, 3)
        np.testing.assert_allclose(t1, t0, rtol=0, atol=1e-6)  # frame / rate against the run's times
        assert np.isfinite(mine).all()
        np.testing.assert_allclose(back, mine, rtol=0, atol=0.01)
        return
    if not C3D.is_file():
        pytest.skip(f"{C3D} is absent")
    from torchmocap.io.c3d import PIG_ANGLE_LABELS, read_c3d
    from torchmocap.io.csv import read_angles_csv
    from torchmocap.kinematics import LOWER_LIMB_JOINTS

    out = tmp_path / "angles.csv"
    _ok(run_torchmocap("angles", C3D, "--out", out))
    c3d = read_c3d(C3D)
    ang, times, jn = read_angles_csv(out)
    assert jn == list(LOWER_LIMB_JOINTS) and ang.shape == (c3d["frames"], 6, 3)
    np.testing.assert_allclose(times, np.arange(c3d["frames"]) / c3d["rate"], rtol=0, atol=1e-9)
    for k, j in enumerate(jn):  # against Vicon's own Plug-in Gait angles: within 1 deg RMS (measured < 0.5)
        ref = c3d["angles"][PIG_ANGLE_LABELS[j]]
        ok = np.isfinite(ang[:, k]).all(1) & np.isfinite(ref).all(1)
        assert ok.sum() >= 300
        assert np.sqrt(((ang[ok, k] - ref[ok]) ** 2).mean(0)).max() <= 1.0, j


def _signal(t: np.ndarray) -> np.ndarray:
    """A smooth, non-periodic curve (a chirp under a slow bump), as in tests/test_compare.py."""
    return np.sin(2 * np.pi * (0.8 * t + 0.35 * t ** 2)) + 0.6 * np.exp(-((t - 1.3) / 0.5) ** 2)


def case_compare(request, tmp_path, variant):
    """A 100 Hz C3D written here against a 30 fps run 0.4 s late, its left knee adduction 1.5 deg
    low (tests/test_compare.py's reference made without the shared data)."""
    from torchmocap.io.c3d import write_c3d
    from torchmocap.io.csv import write_angles_csv, write_joint_centers_csv

    t_ref = np.arange(300) / 100.0
    flex = 40 * (1 + _signal(t_ref))
    knee = np.stack([0.1 * t_ref, 0.2 + 0 * t_ref, 0.5 + 0.05 * _signal(t_ref)], 1)
    ang = np.stack([flex, 0.3 * flex, -0.1 * flex], 1)
    ref = tmp_path / "trial.c3d"
    write_c3d(ref, 100.0, points={"LFEO": knee}, angles={"LKneeAngles": ang, "RKneeAngles": ang})
    t_run = np.arange(0, 2.5, 1 / 30.0)
    tq = t_run + 0.4
    run_ang = np.stack([np.stack([np.interp(tq, t_ref, ang[:, k]) for k in range(3)], 1)] * 2, 1)
    run_ang[:, 0, 1] -= 1.5
    run = tmp_path / "run"
    run.mkdir()
    write_angles_csv(run / "angles.csv", run_ang, t_run, ["left_knee", "right_knee"])
    write_joint_centers_csv(run / "joint_centers.csv",
                            np.stack([np.interp(tq, t_ref, knee[:, k]) for k in range(3)], 1)[:, None],
                            t_run, ["left_knee"])
    stdout = _ok(run_torchmocap("compare", "--run", run, "--reference", ref))
    res = json.loads((run / "compare" / "compare.json").read_text())
    assert abs(res["sync"]["offset_s"] - 0.4) < 1 / 30.0  # within one run frame
    assert f"time offset {res['sync']['offset_s']:.4f} s" in stdout
    left, right = res["angles"]["left_knee"], res["angles"]["right_knee"]
    assert left["adduction"]["bias"] == pytest.approx(-1.5, abs=0.1)  # resampling error < 0.1 deg
    assert abs(right["adduction"]["bias"]) < 0.1 and abs(left["flexion"]["bias"]) < 0.1
    assert res["joint_centers"]["left_knee"]["rms_mm"] < 1.0
    assert "left_knee adduction" in (run / "compare" / "compare.md").read_text()
    for j in ("left_knee", "right_knee"):
        img = cv2.imread(str(run / "compare" / f"bland_altman_{j}.png"))
        assert img is not None and min(img.shape[:2]) > 100


def case_demo(request, tmp_path, variant):
    """``torchmocap demo`` with its defaults but 6 frames and 4 cameras, over an older demo folder
    (``--overwrite``), in a fresh working folder: the README's quick start writes ``runs/demo``."""
    from torchmocap.io.csv import read_joint_centers_csv

    old = tmp_path / "runs" / "demo"
    (old / "capture" / "images" / "cam08").mkdir(parents=True)  # an older 8-camera demo
    (old / "evaluation").mkdir()
    (old / "report.json").write_text("{}")
    stdout = _ok(run_torchmocap("demo", "--frames", T, "--cameras", 4, "--overwrite", cwd=tmp_path))
    assert f"frames tracked : {T}/{T}" in stdout
    assert not (old / "evaluation").exists()
    assert sorted(p.name for p in (old / "capture" / "images").iterdir()) == [f"cam0{c}" for c in range(1, 5)]
    assert len(list((old / "capture" / "images" / "cam01").glob("*.png"))) == T
    jc, _, _ = read_joint_centers_csv(old / "joint_centers.csv")
    assert jc.shape == (T, names.NUM_JOINTS, 3) and np.isfinite(jc).all()
    ev = json.loads((old / "report.json").read_text())["evaluation"]
    # against the subject's truth: measured 47.2 mm with 4 cameras and 6 frames (the 24-frame,
    # 8-camera default: 25.8); 80 mm leaves room for other BLAS builds, a lost track gives 300+
    assert ev["frames_evaluated"] == T and ev["mean_joint_error_mm"] < 80.0, ev["mean_joint_error_mm"]
    assert "joint error" in stdout and list((old / "overlays").glob("*.png"))


def case_subject(request, tmp_path, variant):
    """``torchmocap subject --capture TRIAL --out S.npz [overrides]`` fits the body (with the lab's
    stature given), then ``torchmocap run ... --subject S.npz`` tracks with it, as the README shows."""
    from torchmocap.body.subject import load_subject

    cap, _ = request.getfixturevalue("capture")
    truth = json.loads((cap / "subject.json").read_text())["stature_m"]
    sub = tmp_path / "anna.npz"
    stdout = _ok(run_torchmocap("subject", "--capture", cap, "--out", sub, *FAST, f"body.stature={truth:.3f}"))
    assert f"subject        : {sub}" in stdout and (tmp_path / "anna_run" / "report.json").is_file()
    s = load_subject(sub)
    assert s.stature == pytest.approx(truth, abs=0.006)  # the lab's stature constrains the fit (SD 5 mm)
    out = tmp_path / "walk"
    stdout = _ok(run_torchmocap("run", "--capture", cap, "--out", out, "--subject", sub, *FAST))
    rep = json.loads((out / "report.json").read_text())
    assert rep["model"]["subject"] == str(sub) and rep["model"]["stature"] == pytest.approx(s.stature, abs=2e-3)
    np.testing.assert_allclose(np.load(out / "segment_poses.npz")["rest_joints"], s.joints, atol=1e-6)
    assert f"from {sub}" in stdout


CASES = {
    "synth": case_synth, "run": case_run, "evaluate": case_evaluate, "calib show": case_calib_show,
    "calib convert": case_calib_convert, "angles": case_angles, "compare": case_compare, "demo": case_demo,
    "subject": case_subject,
}
VARIANTS = {"calib show": ["synth", "qca"], "calib convert": ["synth", "qca"], "angles": ["pycgm", "run"]}
PARAMS = [pytest.param(c, v, id=f"{c}-{v}" if v else c) for c in CASES for v in VARIANTS.get(c, [None])]


@pytest.mark.parametrize("command,variant", PARAMS)
def test_documented_command(command, variant, request, tmp_path):
    CASES[command](request, tmp_path, variant)


def readme_commands(text: str) -> set[str]:
    """The ``torchmocap <sub-command>`` of the README's fenced code blocks (``calib`` with its own
    sub-command)."""
    blocks = re.findall(r"^```[^\n]*\n(.*?)^```", text, flags=re.S | re.M)
    found = set()
    for block in blocks:
        for m in re.finditer(r"(?<![\w./-])torchmocap[ \t]+([a-z][\w-]*)(?:[ \t]+([a-z][\w-]*))?", block):
            found.add(f"{m[1]} {m[2]}" if m[1] == "calib" else m[1])
    return found


def _parser_commands() -> set[str]:
    def subs(p: argparse.ArgumentParser) -> dict:
        return next((a.choices for a in p._actions if isinstance(a, argparse._SubParsersAction)), {})

    out = set()
    for name, sp in subs(build_parser()).items():
        out |= {f"{name} {s}" for s in subs(sp)} or {name}
    return out


def test_readme_commands_are_all_tested():
    documented = readme_commands((REPO / "README.md").read_text())
    assert {"demo", "run", "synth", "evaluate", "calib show", "calib convert", "angles", "compare", "subject"} <= documented
    assert not documented - set(CASES), f"documented in README.md without a case in test_documented_command: " \
                                         f"{sorted(documented - set(CASES))}"
    # and every command the parser knows is documented, tested and given a bad input below
    assert _parser_commands() == documented == set(CASES) == set(BAD_INPUT)
    assert readme_commands("```bash\nx && torchmocap foo --a\ntorchmocap calib show f\nfrom torchmocap.x import y\n```"
                           ) == {"foo", "calib show"}


# ------------------------------------------------------------------------------------ user errors
def _calib_file(tmp_path) -> Path:
    from torchmocap.calibration import write_calibration

    return write_calibration(ring_rig(2, size=(64, 48)), tmp_path / "calibration.toml")


def _non_empty(tmp_path) -> Path:
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "keep.txt").write_text("x")
    return tmp_path / "old"


#: sub-command -> (arguments given a tmp_path, the file the message must name)
BAD_INPUT = {
    "demo": lambda p: (["demo", "--out", _non_empty(p)], "old"),  # refused: not empty, no --overwrite
    "run": lambda p: (["run", "--capture", p / "no_capture", "--out", p / "r"], "no_capture"),
    "subject": lambda p: (["subject", "--capture", p / "no_capture", "--out", p / "s.npz"], "no_capture"),
    "synth": lambda p: (["synth", "--out", p / "c", "--subject", "mannequin", "--frames", 1, "--cameras", 1,
                         "--bvh", p / "no_walk.bvh"], "no_walk.bvh"),
    "evaluate": lambda p: (["evaluate", "--run", p / "no_run", "--truth", p / "truth.csv"], "no_run"),
    "calib show": lambda p: (["calib", "show", p / "no_calib.toml"], "no_calib.toml"),
    "calib convert": lambda p: (["calib", "convert", p / "no_calib.toml", p / "out.yaml"], "no_calib.toml"),
    "angles": lambda p: (["angles", p / "no_trial.c3d", "--out", p / "a.csv"], "no_trial.c3d"),
    "compare": lambda p: (["compare", "--run", p / "no_run", "--reference", p / "trial.c3d"], "no_run"),
}
EXTRA_BAD_INPUT = {  # an OSError (here: writing into a folder that does not exist) is a user error too
    "calib convert": lambda p: (["calib", "convert", _calib_file(p), p / "no" / "dir" / "out.yaml"], "out.yaml"),
}


def _check_user_error(capsys, argv, name, command) -> str:
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if "frame/s" not in ln]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"torchmocap {command}: error: "), lines[0]
    assert name in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("command", list(BAD_INPUT))
def test_user_error_exits_2_with_one_line(command, tmp_path, capsys):
    argv, name = BAD_INPUT[command](tmp_path)
    _check_user_error(capsys, argv, name, command)
    if command in EXTRA_BAD_INPUT:
        argv, name = EXTRA_BAD_INPUT[command](tmp_path)
        _check_user_error(capsys, argv, name, command)


def test_user_error_through_the_console_script(tmp_path):
    """The same line and code from the installed entry point (the demo: its refusal, before any work)."""
    r = run_torchmocap("demo", "--out", _non_empty(tmp_path))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]
    assert r.stderr.startswith("torchmocap demo: error: --out ") and "--overwrite" in r.stderr
    assert (tmp_path / "old" / "keep.txt").read_text() == "x"


def test_bad_option_values_are_user_errors(tmp_path, capsys):
    _check_user_error(capsys, ["demo", "--out", tmp_path / "d", "--frames", 0], "--frames", "demo")
    _check_user_error(capsys, ["demo", "--out", tmp_path / "d", "--cameras", 1], "--cameras", "demo")
    assert not (tmp_path / "d").exists()  # checked before anything is written


# ------------------------------------------------------------------------------------ --overwrite
TINY = ["--subject", "mannequin", "--size", "48x32", "--joint-offset", 0, "--motion", "gait", "--fps", 30]


def test_synth_refuses_a_non_empty_out_and_overwrite_replaces_it(tmp_path, capsys):
    cap = tmp_path / "cap"
    assert main([str(a) for a in ["synth", "--out", cap, "--cameras", 3, "--frames", 3, *TINY]]) == 0
    (cap / "notes.txt").write_text("mine")
    before = sorted(p.relative_to(cap) for p in cap.rglob("*"))
    line = _check_user_error(capsys, ["synth", "--out", cap, "--cameras", 2, "--frames", 2, *TINY], str(cap),
                             "synth")
    assert "not empty" in line and "--overwrite" in line
    assert sorted(p.relative_to(cap) for p in cap.rglob("*")) == before  # untouched
    assert main([str(a) for a in ["synth", "--out", cap, "--cameras", 2, "--frames", 2, "--overwrite", *TINY]]) == 0
    # replaced whole: no third camera, no third frame, no old file
    assert sorted(p.name for p in (cap / "images").iterdir()) == ["cam01", "cam02"]
    assert sorted(p.name for p in (cap / "images" / "cam01").iterdir()) == ["000000.png", "000001.png"]
    assert sorted(p.name for p in (cap / "background").iterdir()) == ["cam01.png", "cam02.png"]
    assert not (cap / "notes.txt").exists()
    # an existing empty folder is fine without --overwrite
    (tmp_path / "empty").mkdir()
    assert main([str(a) for a in ["synth", "--out", tmp_path / "empty", "--cameras", 1, "--frames", 1, *TINY]]) == 0


def _old_run(out: Path) -> None:
    for d in ("evaluation", "compare", "plots", "overlays", "capture/images/cam01"):
        (out / d).mkdir(parents=True)
    for f in ("report.json", "joint_centers.csv", "config.yaml", "evaluation/evaluation.json",
              "compare/compare.json", "plots/residual.png", "overlays/cam01_000000.png", "stale.txt",
              "capture/images/cam01/000000.png", "capture/calibration.toml"):
        (out / f).write_text("old")


def test_run_overwrite_empties_the_old_run_folder_but_keeps_a_capture_in_it(tmp_path, capsys):
    from torchmocap.errors import TorchmocapError
    from torchmocap.outputs import prepare_run_folder

    out = tmp_path / "run"
    _old_run(out)
    with pytest.raises(TorchmocapError, match="already holds a run.*--overwrite"):
        prepare_run_folder(out, overwrite=False)
    # a bad capture is found before anything is deleted
    _check_user_error(capsys, ["run", "--capture", tmp_path / "no_capture", "--out", out, "--overwrite"],
                      "no_capture", "run")
    assert (out / "evaluation" / "evaluation.json").is_file()
    assert prepare_run_folder(out, overwrite=True) == out
    # evaluation/ and compare/ go with the rest; the capture inside (the demo's layout) stays
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == [
        "capture", "capture/calibration.toml", "capture/images", "capture/images/cam01",
        "capture/images/cam01/000000.png"]
    # a run folder that is itself a capture folder is not emptied
    both = tmp_path / "both"
    (both / "images").mkdir(parents=True)
    (both / "report.json").write_text("{}")
    with pytest.raises(TorchmocapError, match="capture folder"):
        prepare_run_folder(both, overwrite=True)
    assert (both / "images").is_dir()


def test_demo_defaults_match_the_readme_quick_start():
    a = build_parser().parse_args(["demo"])
    assert a.out == "runs/demo" and a.overwrite is False


def test_fresh_folder(tmp_path, monkeypatch):
    from torchmocap.errors import TorchmocapError
    from torchmocap.utils import fresh_folder

    assert fresh_folder(tmp_path / "a" / "b", overwrite=False).is_dir()  # created, parents too
    (tmp_path / "f").write_text("x")
    with pytest.raises(TorchmocapError, match="not a folder"):
        fresh_folder(tmp_path / "f", overwrite=True)
    monkeypatch.chdir(tmp_path / "a" / "b")
    with pytest.raises(TorchmocapError, match="current folder"):
        fresh_folder(tmp_path, overwrite=True)  # holds the working folder: never deleted
    assert (tmp_path / "f").is_file()
