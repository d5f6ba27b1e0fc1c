"""End-to-end speed of what users run: the default ``Pipeline`` on synthetic VGA captures, per stage,
with the same run's joint error, against a baseline measured in the same invocation.

    python scripts/bench_e2e.py                                  # 8 and 4 cameras, 48 frames, CPU
    python scripts/bench_e2e.py --baseline-ref d373a6b --json runs/e2e.json   # and that commit's code
    python scripts/bench_e2e.py --quick                          # 8 frames at 320x240, a smoke run
    python scripts/bench_e2e.py --device cuda                    # on a GPU

Captures (written once into ``--work``, reused): repository bodies with plates, as a user's videos
come; 8 ring cameras with a gait, 4 with a squat (the speed issue's table). Each run is a fresh
process (``--worker``), so a version's import and model load are inside its wall time but not in
the stage times. With ``--baseline-ref REF`` the script checks out REF into a git worktree and runs
the same worker with that code (``PYTHONPATH``), alternating baseline and current capture by
capture, so that both see the same machine. Records follow ``scripts/bench.py`` (``stage: "e2e"``,
``config``, ``device``, ``ms_per_frame``, ``baseline_ms_per_frame``) plus ``cameras``, ``frames``,
``stages_ms_per_frame``, ``joint_error_mm`` and the baseline's.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CELLS = {8: ("gait", 3), 4: ("squat", 40)}  # cameras -> (motion, repository subject)


def make_capture(work: Path, cameras: int, frames: int, size: tuple[int, int]) -> Path:
    from torchmocap.body import load_repository
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import synthesize
    from torchmocap.utils import torch_threads

    motion, subject = CELLS[cameras]
    out = work / f"c{cameras}_{motion}_s{subject:03d}_{frames}f_{size[0]}x{size[1]}"
    if not (out / "ground_truth.csv").is_file():
        with torch_threads(1):
            synthesize(out, load_repository().model(subject).double(), get_motion(motion, frames, 30),
                       ring_rig(cameras, size=size), write_masks=False)
    return out


def worker(capture: str, out: str, device: str, overrides: list[str]) -> dict:
    """One default run (the code on ``sys.path``): stage times and the joint error, as JSON."""
    t0 = time.perf_counter()
    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline

    cfg = load_config(None, [f"device={device}", *overrides])
    pipe = Pipeline(cfg, progress=False)
    t1 = time.perf_counter()
    res = pipe.run(capture, out, overwrite=True, truth=str(Path(capture) / "ground_truth.csv"))
    t2 = time.perf_counter()
    rep = res.report
    import torchmocap

    return {"code": str(Path(torchmocap.__file__).resolve().parents[1]), "timings_s": rep["timings_s"], "run_s": t2 - t1, "process_s": t2 - t0,
            "frames": len(res.valid), "joint_error_mm": rep["evaluation"]["mean_joint_error_mm"],
            "iou_mean": {k: v for k, v in rep["silhouette_iou_mean"].items()}}


def _run_worker(code: Path, capture: Path, out: Path, device: str, overrides: list[str]) -> dict:
    env = dict(os.environ, PYTHONPATH=str(code), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(capture), str(out), "--device", device,
           *sum((["--set", o] for o in overrides), [])]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=str(code))
    if r.returncode != 0:
        raise SystemExit(f"worker failed ({code}):\n{r.stderr[-4000:]}")
    got = json.loads(r.stdout.strip().splitlines()[-1])
    if Path(got["code"]) != code.resolve():
        raise SystemExit(f"the worker imported torchmocap from {got['code']}, not {code}")
    return got


def _git(*args) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", nargs=2, metavar=("CAPTURE", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--cameras", type=int, nargs="+", default=[8, 4], choices=sorted(CELLS))
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override (default: the default config)")
    ap.add_argument("--baseline-ref", default=None, help="a git commit whose code is the baseline, in the same run")
    ap.add_argument("--work", type=Path, default=Path("runs/bench_e2e"))
    ap.add_argument("--quick", action="store_true", help="8 frames at 320x240")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(*a.worker, a.device, a.overrides)))
        return 0
    if a.quick:
        a.frames, a.size = 8, "320x240"
    w, h = (int(v) for v in a.size.lower().split("x"))
    a.work = a.work.resolve()
    a.work.mkdir(parents=True, exist_ok=True)
    versions = {"current": (REPO, _git("rev-parse", "--short", "HEAD") + ("+" if _git("status", "--porcelain",
                                                                                     "--untracked-files=no") else ""))}
    tmp = None
    if a.baseline_ref:
        tmp = tempfile.mkdtemp(prefix="bench_e2e_base_")
        subprocess.run(["git", "worktree", "add", "--detach", tmp, a.baseline_ref], cwd=REPO, check=True,
                       capture_output=True)
        versions = {"baseline": (Path(tmp), _git("rev-parse", "--short", a.baseline_ref)), **versions}
    records = []
    try:
        for cams in a.cameras:
            cap = make_capture(a.work / "captures", cams, a.frames, (w, h))
            got = {}
            for name, (code, rev) in versions.items():
                print(f"{cams} cameras, {a.frames} frames: {name} ({rev}) ...", flush=True)
                got[name] = _run_worker(code, cap, a.work / f"run_{name}_c{cams}", a.device, a.overrides)
                g = got[name]
                print(f"  {1000 * g['run_s'] / g['frames']:.0f} ms/frame, joint error {g['joint_error_mm']:.1f} mm",
                      flush=True)
            cur = got["current"]
            base = got.get("baseline", cur)
            rec = {"stage": "e2e", "config": "default" + (" + " + " ".join(a.overrides) if a.overrides else ""),
                   "device": a.device, "cameras": cams, "frames": cur["frames"], "size": f"{w}x{h}",
                   "motion": CELLS[cams][0], "code": versions["current"][1],
                   "ms_per_frame": 1000 * cur["run_s"] / cur["frames"],
                   "baseline_ms_per_frame": 1000 * base["run_s"] / base["frames"],
                   "baseline_code": versions.get("baseline", versions["current"])[1],
                   "stages_ms_per_frame": {k: 1000 * v / cur["frames"] for k, v in cur["timings_s"].items()},
                   "baseline_stages_ms_per_frame": {k: 1000 * v / base["frames"] for k, v in base["timings_s"].items()},
                   "joint_error_mm": cur["joint_error_mm"], "baseline_joint_error_mm": base["joint_error_mm"],
                   "iou_mean": cur["iou_mean"], "baseline_iou_mean": base["iou_mean"],
                   "process_s": cur["process_s"], "threads_env": os.environ.get("OMP_NUM_THREADS", "1")}
            records.append(rec)
    finally:
        if tmp:
            subprocess.run(["git", "worktree", "remove", "--force", tmp], cwd=REPO, capture_output=True)
    stages = sorted({k for r in records for k in r["stages_ms_per_frame"]} - {"total"},
                    key=lambda k: list(records[0]["stages_ms_per_frame"]).index(k)
                    if k in records[0]["stages_ms_per_frame"] else 99)
    print("\n| cameras | code | ms/frame | " + " | ".join(stages) + " | joint error (mm) |")
    print("|---:|---|---:|" + "---:|" * len(stages) + "---:|")
    for r in records:
        rows = [("baseline", r["baseline_code"], r["baseline_ms_per_frame"], r["baseline_stages_ms_per_frame"],
                 r["baseline_joint_error_mm"])] if a.baseline_ref else []
        rows.append(("current", r["code"], r["ms_per_frame"], r["stages_ms_per_frame"], r["joint_error_mm"]))
        for _, code, ms, st, err in rows:
            print(f"| {r['cameras']} | {code} | {ms:.0f} | " + " | ".join(f"{st.get(k, 0):.0f}" for k in stages)
                  + f" | {err:.1f} |")
        if a.baseline_ref:
            print(f"| {r['cameras']} | speed-up | {r['baseline_ms_per_frame'] / r['ms_per_frame']:.2f}x |"
                  + " |" * len(stages) + " |")
    print(f"\n{a.frames} frames at {w}x{h}, device {a.device}, {os.cpu_count()} CPU cores; "
          "ms/frame = the run's wall time (Pipeline.run, run folder written) / frames")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(records, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
