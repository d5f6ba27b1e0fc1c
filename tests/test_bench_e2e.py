"""scripts/bench_e2e.py, on a tiny capture: its records are the run's own stage times and joint
error (recomputed here from the run folder it wrote), and ``--baseline-ref`` really runs that
commit's code (a git worktree) in the same invocation."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
FAST = ["hull.voxel_size=0.02", "body.num_points=1500", "track.solve.iterations=8", "track.first_frame.iterations=20",
        "track.refine.passes=0", "output.overlays=false", "output.plots=false", "body.fit=none"]


def test_bench_e2e_records_the_run_it_timed(tmp_path):
    if subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True).returncode != 0:
        pytest.skip("needs the git checkout (for --baseline-ref)")
    from torchmocap.analysis.evaluate import read_truth
    from torchmocap.io.csv import read_joint_centers_csv

    out = tmp_path / "e2e.json"
    cmd = [sys.executable, str(REPO / "scripts" / "bench_e2e.py"), "--cameras", "4", "--frames", "6", "--size",
           "320x240", "--work", str(tmp_path / "work"), "--baseline-ref", "HEAD", "--json", str(out),
           *sum((["--set", o] for o in FAST), [])]
    r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    (rec,) = json.loads(out.read_text())
    assert rec["stage"] == "e2e" and rec["cameras"] == 4 and rec["frames"] == 6 and rec["device"] == "cpu"
    # the stages are parts of the run's wall time
    st = rec["stages_ms_per_frame"]
    assert sum(v for k, v in st.items() if k != "total") <= rec["ms_per_frame"] + 1e-6
    assert st["track"] > 0 and st["silhouettes"] > 0 and st["hull"] > 0
    # the joint error is the run folder's joint centres against the capture's truth
    cap = next((tmp_path / "work" / "captures").iterdir())
    jc, _, _ = read_joint_centers_csv(tmp_path / "work" / "run_current_c4" / "joint_centers.csv")
    truth = read_truth(cap / "ground_truth.csv")["joints"]
    assert rec["joint_error_mm"] == pytest.approx(float(np.nanmean(np.linalg.norm(jc - truth, axis=-1)) * 1000), abs=1e-3)
    # the baseline ran HEAD's code from a worktree (removed afterwards), and gave the run its own numbers
    assert rec["baseline_code"] == subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                                                  capture_output=True, text=True).stdout.strip()
    assert rec["baseline_ms_per_frame"] > 0 and rec["baseline_joint_error_mm"] > 0
    assert "speed-up" in r.stdout
    wt = subprocess.run(["git", "worktree", "list"], cwd=REPO, capture_output=True, text=True).stdout
    assert "bench_e2e_base_" not in wt
