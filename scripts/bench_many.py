"""Wall time of one batch of captures in one process against torchrun's N processes (the same run).

    python scripts/bench_many.py                          # 4 captures x 24 frames, 1 vs 2 processes
    python scripts/bench_many.py --captures 8 --frames 48 --procs 1 2 --json runs/bench_many.json
    python scripts/bench_many.py --set track.refine.passes=0 --quick   # a smoke run

Writes synthetic captures (repository bodies, gait and squat, 4 ring cameras) into ``--work``, then
times ``torchmocap run --captures-from LIST --out OUT`` with the default config (plus ``--set``
overrides) once per process count: ``torchmocap run`` itself for 1, ``torchrun --standalone
--nproc_per_node=N -m torchmocap run`` for N > 1, each a fresh process, the runs one after another on
the same machine. It checks that every run folder's ``joint_centers.csv`` equals the one-process
run's, and prints the wall times and their ratio to the one-process run (the baseline, measured in
the same invocation). Records are in the format of ``scripts/bench.py`` (``ms_per_frame`` is the
wall time over all frames of all captures), with ``stage: "batch"``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path


def _launcher(n: int) -> list[str]:
    bindir = Path(sys.executable).parent
    if n == 1:
        exe = shutil.which("torchmocap") or str(bindir / "torchmocap")
        return [exe] if Path(exe).is_file() else [sys.executable, "-m", "torchmocap"]
    exe = shutil.which("torchrun") or str(bindir / "torchrun")
    run = [exe] if Path(exe).is_file() else [sys.executable, "-m", "torch.distributed.run"]
    return [*run, "--standalone", f"--nproc_per_node={n}", "-m", "torchmocap"]


def make_captures(work: Path, count: int, frames: int, size: tuple[int, int]) -> Path:
    """``count`` synthetic captures and ``work/captures.txt`` listing them."""
    from torchmocap.body import load_repository
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import synthesize
    from torchmocap.utils import torch_threads

    repo = load_repository()
    names = []
    with torch_threads(1):
        for k in range(count):
            subject, motion = (3 + 17 * k) % len(repo), ("gait", "squat")[k % 2]
            name = f"s{subject:03d}_{motion}"
            if not (work / name / "calibration.toml").is_file():
                synthesize(work / name, repo.model(subject).double(), get_motion(motion, frames, 30),
                           ring_rig(4, size=size), write_masks=False)
            names.append(name)
    (work / "captures.txt").write_text("\n".join(names) + "\n")
    return work / "captures.txt"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--captures", type=int, default=4)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", default="640x480", help="camera image size WxH (default VGA)")
    ap.add_argument("--procs", type=int, nargs="+", default=[1, 2], help="process counts; 1 is the baseline")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for every run (default: the default config)")
    ap.add_argument("--work", type=Path, default=Path("runs/bench_many"), help="captures and run folders")
    ap.add_argument("--quick", action="store_true", help="2 captures x 6 frames at 320x240")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.quick:
        a.captures, a.frames, a.size = 2, 6, "320x240"
    if 1 not in a.procs:
        a.procs = [1, *a.procs]
    w, h = (int(v) for v in a.size.lower().split("x"))
    a.work.mkdir(parents=True, exist_ok=True)
    lst = make_captures(a.work / "captures", a.captures, a.frames, (w, h))
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    total_frames = a.captures * a.frames
    records, walls = [], {}
    for n in a.procs:
        out = a.work / f"runs_{n}proc"
        shutil.rmtree(out, ignore_errors=True)
        cmd = [*_launcher(n), "run", "--captures-from", str(lst), "--out", str(out), *a.overrides]
        print("$ " + " ".join(cmd), flush=True)
        t0 = time.perf_counter()
        r = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        walls[n] = time.perf_counter() - t0
        if r.returncode != 0:
            print(r.stderr[-4000:], file=sys.stderr)
            return 1
        print(f"  {n} process(es): {walls[n]:.1f} s", flush=True)
    base = a.work / "runs_1proc"
    for n in a.procs:
        same = all((a.work / f"runs_{n}proc" / p.name / "joint_centers.csv").read_bytes()
                   == (base / p.name / "joint_centers.csv").read_bytes()
                   for p in sorted(base.iterdir()) if p.is_dir())
        records.append({"stage": "batch", "config": f"{a.captures} captures x {a.frames} frames, 4 cameras "
                                                     f"{w}x{h}, default config" + (f" + {' '.join(a.overrides)}"
                                                                                   if a.overrides else ""),
                        "device": f"cpu x {n} process(es)", "processes": n, "wall_s": round(walls[n], 2),
                        "ms_per_frame": 1000 * walls[n] / total_frames,
                        "baseline_ms_per_frame": 1000 * walls[1] / total_frames,
                        "joint_centers_identical": same, "cpu_count": os.cpu_count(),
                        "machine": platform.processor() or platform.machine()})
    print("\n| processes | wall (s) | ms/frame | speed-up vs 1 | joint_centers.csv as 1 process |")
    print("|---:|---:|---:|---:|---|")
    for r in records:
        print(f"| {r['processes']} | {r['wall_s']:.1f} | {r['ms_per_frame']:.0f} | "
              f"{r['baseline_ms_per_frame'] / r['ms_per_frame']:.2f}x | {'identical' if r['joint_centers_identical'] else 'DIFFERENT'} |")
    print(f"\n{a.captures} captures x {a.frames} frames, {os.cpu_count()} CPU cores")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(records, indent=1))
    return 0 if all(r["joint_centers_identical"] for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
