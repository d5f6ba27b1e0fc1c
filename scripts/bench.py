"""Speed benchmarks of the carve and the ICP, each as a ratio to a baseline measured in the same run.

    python scripts/bench.py                      # both stages, CPU (and CUDA when available)
    python scripts/bench.py --stage carve --json runs/bench.json
    python scripts/bench.py --quick              # small sizes, a smoke run

Stages (see their own scripts for the setups):
    carve: scripts/bench_carve.py (8 VGA ring cameras, 2 cm and 1 cm, dense and coarse-to-fine,
           against a plain per-camera dense loop);
    icp:   scripts/bench_icp.py (~3000 model points, ~14k hull points, 15 iterations, per NN
           backend, B = 1 and 32, against a dense-Jacobian solver that rebuilds its k-d tree
           every iteration).

Each record has ``stage``, ``config``, ``device``, ``ms_per_frame`` and ``baseline_ms_per_frame``.
The machines are noisy: quote ratios, and rerun the baseline in the same run (this script does).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_carve  # noqa: E402
import bench_icp  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stage", choices=["all", "carve", "icp"], default="all")
    ap.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--json", type=Path, default=None, help="write the records to this file")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    records: list[dict] = []
    if a.stage in ("all", "carve"):
        records += bench_carve.run(a.devices, quick=a.quick)
    if a.stage in ("all", "icp"):
        records += bench_icp.run(a.devices, quick=a.quick, threads=a.threads or None)
    print("\n| stage | config | device | ms/frame | baseline ms/frame | speed-up |")
    print("|---|---|---|---:|---:|---:|")
    for r in records:
        print(f"| {r['stage']} | {r['config']} | {r['device']} | {r['ms_per_frame']:.1f} | "
              f"{r['baseline_ms_per_frame']:.1f} | {r['baseline_ms_per_frame'] / r['ms_per_frame']:.1f}x |")
    print(f"\ntorch {torch.__version__}, {torch.get_num_threads()} CPU thread(s)")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(records, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
