"""Benchmark the voxel carve: 8 VGA ring cameras, 2 cm and 1 cm over a 2.5 x 2.5 x 2.2 m volume.

For each device and voxel size it times, in the same run and on the same masks,

- ``baseline``: :func:`torchmocap.hull.carve_reference`, a plain per-frame, per-camera dense loop
  over :meth:`CameraRig.project` (the straightforward implementation);
- ``dense``: :func:`torchmocap.hull.carve_dense`, batched over frames and cameras;
- ``c2f``: :func:`torchmocap.hull.carve_coarse_to_fine`, batched over frames;

and checks that the three agree voxel for voxel. The scene is a standing human-like blob (a union
of ellipsoids) that moves a little from frame to frame; masks are rendered exactly by ray casting.

Usage::

    python scripts/bench_carve.py [--devices cpu cuda] [--quick] [--threads N] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchmocap.cameras import CameraRig, ring_rig  # noqa: E402
from torchmocap.hull import VoxelGrid, carve_coarse_to_fine, carve_dense, carve_reference  # noqa: E402

#: (centre xyz, semi-axes xyz) of the blob's ellipsoids, metres, standing at the origin.
BODY = [
    ((0.0, 0.0, 1.63), (0.10, 0.11, 0.12)),  # head
    ((0.0, 0.0, 1.25), (0.18, 0.11, 0.28)),  # trunk
    ((0.0, 0.0, 0.93), (0.17, 0.12, 0.12)),  # pelvis
    ((-0.10, 0.0, 0.48), (0.075, 0.075, 0.44)),  # legs
    ((0.10, 0.0, 0.48), (0.075, 0.075, 0.44)),
    ((-0.10, 0.06, 0.04), (0.05, 0.13, 0.04)),  # feet
    ((0.10, 0.06, 0.04), (0.05, 0.13, 0.04)),
    ((-0.48, 0.0, 1.43), (0.30, 0.05, 0.05)),  # arms (T-pose)
    ((0.48, 0.0, 1.43), (0.30, 0.05, 0.05)),
]


def render_blob(rig: CameraRig, offsets: torch.Tensor) -> torch.Tensor:
    """Exact masks (B, C, H, W) of the blob translated by ``offsets`` (B, 3), by ray casting."""
    r64 = rig.to(dtype=torch.float64, device="cpu")
    W, H = int(r64.sizes[0, 0]), int(r64.sizes[0, 1])
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    pix = torch.stack([u, v], -1).reshape(1, -1, 2).expand(len(r64), -1, -1)
    o, d = r64.pixel_to_ray(pix)  # (C, 3), (C, HW, 3)
    o = o.unsqueeze(1)
    out = []
    for off in offsets.to(torch.float64):
        hit = torch.zeros(d.shape[:2], dtype=torch.bool)
        for c, s in BODY:
            c = torch.tensor(c, dtype=torch.float64) + off
            s = torch.tensor(s, dtype=torch.float64)
            oo = (o - c) / s
            dd = d / s
            a = (dd * dd).sum(-1)
            b = (dd * oo).sum(-1)
            cc = (oo * oo).sum(-1) - 1
            disc = b * b - a * cc
            hit |= (disc >= 0) & (-b + disc.clamp(min=0).sqrt() > 0)
        out.append(hit.reshape(len(r64), H, W))
    return torch.stack(out)


def _time(fn, repeats: int, device: str) -> tuple[float, float, object]:
    """Best wall-clock seconds, the process CPU seconds of that run, and the result."""
    best, cpu, res = float("inf"), float("nan"), None
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t, p = time.perf_counter(), time.process_time()
        res = fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        dt = time.perf_counter() - t
        if dt < best:
            best, cpu = dt, time.process_time() - p
    return best, cpu, res


def run(devices: list[str], quick: bool = False) -> list[dict]:
    """Time the carves on each device; return one record per (device, voxel size, method).

    Args:
        devices: e.g. ``["cpu"]`` or ``["cpu", "cuda"]``.
        quick: fewer frames and repeats (the baseline still runs once per voxel size).

    Returns:
        records ``{"stage": "carve", "config", "device", "ms_per_frame", "baseline_ms_per_frame",
        "speedup", "cpu_ms_per_frame", "agrees", "voxels_kept_frame0"}``: wall-clock ms per frame
        (best of the repeats), ``speedup`` = baseline / ms_per_frame, the process CPU time of the
        same run (all threads; on a shared machine it is less than wall time), and ``agrees`` =
        equal to the baseline voxel for voxel on the frame the baseline carved.
    """
    B = 2 if quick else 4
    repeats = 2 if quick else 5
    rig64 = ring_rig(8, radius=4.0, height=1.5, target_height=1.0, size=(640, 480), fov_deg=60.0)
    t = torch.arange(B, dtype=torch.float64)
    offsets = torch.stack([0.08 * t - 0.1, 0.05 * torch.sin(t), torch.zeros_like(t)], -1)
    masks_cpu = render_blob(rig64, offsets)
    records: list[dict] = []
    for device in devices:
        if device.startswith("cuda") and not torch.cuda.is_available():
            print(f"skipping {device}: CUDA is not available")
            continue
        rig = rig64.to(device=device, dtype=torch.float32)
        masks = masks_cpu.to(device)
        for vs in (0.02, 0.01):
            grid = VoxelGrid.from_bounds((-1.25, -1.25, 0.0), (1.25, 1.25, 2.2), vs)
            tag = f"8xVGA {vs * 100:.0f}cm {grid.shape[0]}x{grid.shape[1]}x{grid.shape[2]} B={B}"
            base_s, base_cpu, base = _time(lambda: carve_reference(masks[:1], rig, grid), 1, device)
            base_ms = 1000 * base_s
            carve_coarse_to_fine(masks, rig, grid)  # warm-up
            c2f_s, c2f_cpu, c2f = _time(lambda: carve_coarse_to_fine(masks, rig, grid), repeats, device)
            dense_s, dense_cpu, dense = _time(lambda: carve_dense(masks, rig, grid), 1 if quick or vs < 0.015 else 2, device)
            same_dense = bool(torch.equal(dense.occupancy, c2f.occupancy))
            for name, secs, cpu, n, occ in (("baseline loop", base_s, base_cpu, 1, base[0]),
                                            ("dense", dense_s, dense_cpu, B, dense.occupancy[0]),
                                            ("c2f", c2f_s, c2f_cpu, B, c2f.occupancy[0])):
                ms = 1000 * secs / n
                records.append({
                    "stage": "carve",
                    "config": f"{tag} {name}",
                    "device": device,
                    "ms_per_frame": round(ms, 2),
                    "baseline_ms_per_frame": round(base_ms, 2),
                    "speedup": round(base_ms / ms, 1),
                    "cpu_ms_per_frame": round(1000 * cpu / n, 2),
                    "agrees": bool(torch.equal(occ, base[0])) and same_dense,
                    "voxels_kept_frame0": int(occ.sum()),
                })
    return records


def _table(records: list[dict]) -> str:
    rows = ["| config | device | ms/frame (wall) | process CPU ms/frame | baseline ms/frame | speed-up | agrees |",
            "|---|---|---:|---:|---:|---:|---|"]
    for r in records:
        rows.append(f"| {r['config']} | {r['device']} | {r['ms_per_frame']:.1f} | {r['cpu_ms_per_frame']:.1f} "
                    f"| {r['baseline_ms_per_frame']:.1f} | {r['speedup']:.1f}x | {r['agrees']} |")
    return "\n".join(rows)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--json", type=Path, default=None, help="also write the records here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU thread(s)")
    recs = run(args.devices, quick=args.quick)
    print(_table(recs))
    if args.json:
        args.json.write_text(json.dumps(recs, indent=2))
