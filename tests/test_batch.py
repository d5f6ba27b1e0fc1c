"""Many captures: ``torchmocap run`` over a list, under torchrun (2 CPU processes, gloo), with a broken
capture, killed and resumed; and ``CaptureFrames`` with ``DistributedSampler`` under DDP.

Four tiny synthetic captures (4 cameras at 160x120, 8 frames, exact masks) are tracked once in one
process: the reference every other run's ``joint_centers.csv`` must equal byte for byte (a capture's
result may not depend on the rank or the order it ran in).
"""
from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from _cli import run_torchmocap, torchmocap
from torchmocap.batch import (SUMMARY_COLUMNS, DistEnv, assign_captures, read_capture_list, read_summary,
                              run_folder_names)
from torchmocap.errors import TorchmocapError
from torchmocap.outputs import RUN_COMPLETE

REPO = Path(__file__).resolve().parents[1]
T = 8
# a run of seconds (as tests/test_cli.py's FAST, and no shape fit)
FAST = ["hull.voxel_size=0.02", "body.num_points=1500", "track.solve.iterations=8", "track.first_frame.iterations=20",
        "track.refine.passes=0", "output.overlays=false", "output.plots=false", "body.fit=none"]
NAMES = ["s03_gait", "s10_squat", "s21_gait", "s40_squat"]


def _env() -> dict:
    return dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def _torchrun(*args, timeout: float = 300, retry: bool = False) -> subprocess.CompletedProcess:
    """``torchrun --standalone --nproc_per_node=2 ARGS`` (torch's launcher, as a user runs it).

    ``retry``: launch once more if the first launch hangs past ``timeout`` or fails. Once, in a
    fresh-clone CI run, the DDP toy's launch hung for 600 s, after the batch tests' launches, and
    passed alone in 21 s in the same environment; the second launch must succeed on its own.
    """
    exe = shutil.which("torchrun") or str(Path(sys.executable).parent / "torchrun")
    launcher = [exe] if Path(exe).is_file() else [sys.executable, "-m", "torch.distributed.run"]
    cmd = [*launcher, "--standalone", "--nproc_per_node=2", *map(str, args)]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=timeout)
        if r.returncode == 0 or not retry:
            return r
    except subprocess.TimeoutExpired:
        if not retry:
            raise
    return subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=timeout)


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> tuple[Path, list[Path]]:
    """Four capture folders and a list file naming them (relative to the list, with a comment)."""
    from torchmocap.body import load_repository
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import synthesize
    from torchmocap.utils import torch_threads

    root = tmp_path_factory.mktemp("batch")
    repo = load_repository()
    caps = []
    with torch_threads(1):
        for name in NAMES:
            subject, motion = int(name[1:3]), name.split("_")[1]
            synthesize(root / "caps" / name, repo.model(subject).double(), get_motion(motion, T, 30),
                       ring_rig(4, size=(160, 120)), write_masks=True)
            caps.append(root / "caps" / name)
    lst = root / "caps" / "trials.txt"
    lst.write_text("# four trials\n" + "\n".join(f"{n}  # trial {k}" if k % 2 else n for k, n in enumerate(NAMES))
                   + "\n\n")
    return lst, caps


@pytest.fixture(scope="module")
def reference(captures) -> Path:
    """The four captures run in one process (``--captures-from``)."""
    lst, _ = captures
    out = lst.parent.parent / "single"
    r = run_torchmocap("run", "--captures-from", lst, "--out", out, *FAST, timeout=600)
    assert r.returncode == 0, r.stderr
    return out


def _jc(run: Path) -> bytes:
    return (run / "joint_centers.csv").read_bytes()


def _iou_mean(run: Path) -> float:
    rep = json.loads((run / "report.json").read_text())
    return float(np.mean([v for v in rep["silhouette_iou_mean"].values()]))


# ------------------------------------------------------------------------------------ the plan
def test_assignment_is_balanced_and_deterministic():
    # the LPT schedule by hand: 10 -> r0; 9 -> r1; 8 -> r1 (9 < 10); 1, 1, 1 -> r0 (10, 11, 12 < 17)
    assert assign_captures([10, 9, 8, 1, 1, 1], 2) == [[0, 3, 4, 5], [1, 2]]
    assert assign_captures([5, 5, 5, 5], 2) == [[0, 2], [1, 3]]  # ties: the lowest rank
    assert assign_captures([3, 2], 4) == [[0], [1], [], []]
    assert assign_captures([4, 2, 7], 1) == [[0, 1, 2]]
    rng = np.random.default_rng(0)
    for _ in range(40):
        frames = rng.integers(1, 600, size=int(rng.integers(1, 9))).tolist()
        world = int(rng.integers(1, 4))
        plan = assign_captures(frames, world)
        assert sorted(i for s in plan for i in s) == list(range(len(frames)))
        assert plan == assign_captures(frames, world)
        # against the best schedule, by brute force: LPT is within 4/3 of it (Graham 1969)
        best = min(max(sum(f for f, r in zip(frames, who) if r == k) for k in range(world))
                   for who in itertools.product(range(world), repeat=len(frames)))
        assert max(sum(frames[i] for i in s) for s in plan) <= 4 / 3 * best + 1e-9


def test_capture_list_and_names(tmp_path):
    (tmp_path / "a" / "walk").mkdir(parents=True)
    (tmp_path / "b" / "walk").mkdir(parents=True)
    lst = tmp_path / "list.txt"
    lst.write_text("a/walk   # relative to the list\n\n# a comment\n" + str(tmp_path / "b" / "walk") + "\n")
    assert read_capture_list(lst) == [tmp_path / "a" / "walk", tmp_path / "b" / "walk"]
    with pytest.raises(TorchmocapError, match=r"a/walk and .*b/walk would both write the run folder OUT/walk"):
        run_folder_names(read_capture_list(lst))
    lst.write_text("a/walk\na/run\n")
    with pytest.raises(TorchmocapError, match=r"list.txt, line 2: capture folder not found: a/run"):
        read_capture_list(lst)
    lst.write_text("# nothing\n")
    with pytest.raises(TorchmocapError, match="lists no capture folder"):
        read_capture_list(lst)
    assert run_folder_names([tmp_path / "a" / "walk", tmp_path / "a"]) == ["walk", "a"]


def test_torchrun_environment():
    assert DistEnv.from_env({}) == DistEnv(0, 1, 0)
    assert DistEnv.from_env({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1"}) == DistEnv(3, 4, 1)
    with pytest.raises(TorchmocapError, match="inconsistent torchrun environment"):
        DistEnv.from_env({"RANK": "4", "WORLD_SIZE": "4"})


def test_a_wrong_plan_stops_before_any_work(captures, tmp_path):
    lst, caps = captures
    twin = tmp_path / "elsewhere" / caps[0].name
    shutil.copytree(caps[0], twin)
    out = tmp_path / "out"
    r = run_torchmocap("run", "--capture", caps[0], "--capture", twin, "--out", out, *FAST)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"would both write the run folder OUT/{caps[0].name}" in r.stderr
    assert not out.exists()


# ------------------------------------------------------------------------------------ the runs
def test_single_process_batch(reference, captures):
    _, caps = captures
    rows = read_summary(reference / "summary.csv")
    assert list(rows[0]) == list(SUMMARY_COLUMNS)
    assert [Path(r["capture"]).name for r in rows] == NAMES  # the list's order
    for r, cap in zip(rows, caps):
        run = reference / cap.name
        assert r["status"] == "ok" and r["rank"] == "0" and r["error"] == "" and int(r["frames"]) == T
        assert (run / RUN_COMPLETE).is_file()
        rep = json.loads((run / "report.json").read_text())
        assert int(r["flagged_frames"]) == len({f["frame"] for f in rep["frame_flags"]})
        assert float(r["mean_iou"]) == pytest.approx(_iou_mean(run), abs=1e-4)
        assert _iou_mean(run) > 0.7  # measured 0.80-0.88: the captures were tracked, not just run


def test_torchrun_two_ranks_give_the_single_process_results(reference, captures, tmp_path):
    lst, caps = captures
    out = tmp_path / "dist"
    r = _torchrun("-m", "torchmocap", "run", "--captures-from", lst, "--out", out, *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = read_summary(out / "summary.csv")
    assert [r["status"] for r in rows] == ["ok"] * 4
    assert {r["rank"] for r in rows} == {"0", "1"}
    assert sorted(r["rank"] for r in rows) == ["0", "0", "1", "1"]  # 4 captures of 8 frames: 2 each
    for cap in caps:
        assert _jc(out / cap.name) == _jc(reference / cap.name), cap.name
    assert "4 captures on 2 rank(s): 4 ok, 0 skipped, 0 failed" in r.stdout


def test_one_broken_capture_does_not_stop_the_others(reference, captures, tmp_path):
    lst, caps = captures
    broken = tmp_path / "caps" / "s99_broken"
    shutil.copytree(caps[1], broken)
    (broken / "calibration.toml").write_text("[cam01\nK = ")
    mixed = tmp_path / "caps" / "mixed.txt"
    mixed.write_text("\n".join(str(p) for p in [caps[0], broken, caps[2], caps[3]]) + "\n")
    out = tmp_path / "mixed"
    r = _torchrun("-m", "torchmocap", "run", "--captures-from", mixed, "--out", out, *FAST)
    assert r.returncode != 0
    rows = {Path(r["capture"]).name: r for r in read_summary(out / "summary.csv")}
    assert [rows[n]["status"] for n in (caps[0].name, "s99_broken", caps[2].name, caps[3].name)] == \
        ["ok", "failed", "ok", "ok"]
    bad = rows["s99_broken"]
    assert "s99_broken/calibration.toml" in bad["error"] and "not valid TOML" in bad["error"]
    assert not (out / "s99_broken").exists()  # a failed capture leaves no half-written run folder
    assert f"s99_broken: {bad['error']}" in r.stderr  # named at the end, once, by rank 0
    for cap in (caps[0], caps[2], caps[3]):
        assert _jc(out / cap.name) == _jc(reference / cap.name)


def test_resume_redoes_only_what_is_missing(reference, captures, tmp_path):
    lst, caps = captures
    out = tmp_path / "killed"
    p = subprocess.Popen([*torchmocap(), "run", "--captures-from", str(lst), "--out", str(out), *FAST],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env())
    first = out / caps[0].name / RUN_COMPLETE
    t0 = time.monotonic()
    while not first.exists() and p.poll() is None and time.monotonic() - t0 < 300:
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    complete = [c.name for c in caps if (out / c.name / RUN_COMPLETE).exists()]
    assert complete and complete[0] == caps[0].name and len(complete) < 4, complete
    kept = {n: (out / n / "joint_centers.csv").stat().st_mtime_ns for n in complete}
    # without --resume the existing run folder is refused, and nothing is touched
    r = run_torchmocap("run", "--captures-from", lst, "--out", out, *FAST)
    assert r.returncode == 2 and "pass --resume" in r.stderr
    r = run_torchmocap("run", "--captures-from", lst, "--out", out, "--resume", *FAST, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = read_summary(out / "summary.csv")
    assert [r["status"] for r in rows] == ["skipped" if c.name in complete else "ok" for c in caps]
    assert {n: (out / n / "joint_centers.csv").stat().st_mtime_ns for n in complete} == kept
    for cap in caps:
        assert _jc(out / cap.name) == _jc(reference / cap.name)
        assert not (out / cap.name / ".torchmocap-partial").exists()
    skipped = rows[0]
    assert int(skipped["frames"]) == T and float(skipped["mean_iou"]) == pytest.approx(
        _iou_mean(out / caps[0].name), abs=1e-4)


# ------------------------------------------------------------------------------------ learning
def test_distributed_sampler_and_ddp_train_as_one_process(captures, tmp_path):
    """scripts/train_ddp_toy.py under torchrun (2 ranks, 4 frames each a step) against one process (8
    frames a step): the same frames per step, so the same weights; each epoch the ranks' frames are
    disjoint and together all of them."""
    _, caps = captures
    script = REPO / "scripts" / "train_ddp_toy.py"
    args = ["--capture", caps[0], "--capture", caps[1], "--epochs", 6]
    one = subprocess.run([sys.executable, script, *map(str, args), "--batch-size", "8", "--out", tmp_path / "one.json"],
                         capture_output=True, text=True, env=_env(), timeout=600)
    assert one.returncode == 0, one.stderr[-3000:]
    r = _torchrun(script, *args, "--batch-size", 4, "--out", tmp_path / "two.json", retry=True)
    assert r.returncode == 0, r.stderr[-3000:]
    a = json.loads((tmp_path / "one.json").read_text())
    b = json.loads((tmp_path / "two.json").read_text())
    assert a["frames"] == b["frames"] == 2 * T and b["world_size"] == 2
    np.testing.assert_allclose(b["loss"], a["loss"], rtol=1e-9)
    assert b["loss"][-1] < 0.8 * b["loss"][0]  # it learns (measured 0.0033 -> 0.0022 m^2)
    w1 = np.array(a["ranks"][0]["weights"])
    for rk in b["ranks"]:
        np.testing.assert_allclose(rk["weights"], w1, rtol=1e-9, atol=1e-12)
    for epoch in range(6):
        seen = [sorted(map(tuple, rk["seen"][epoch])) for rk in b["ranks"]]
        assert not set(seen[0]) & set(seen[1])
        assert sorted(seen[0] + seen[1]) == sorted(map(tuple, a["ranks"][0]["seen"][epoch])) == \
            sorted((c, f) for c in range(2) for f in range(T))
