"""Benchmark the soft-joint articulated ICP against a straightforward reference solver.

The reference (baseline) is what one writes first: per frame and per iteration, rebuild a
scipy k-d tree on the hull, query it, form the dense (3M + 3J) x 90 Jacobian
(:func:`torchmocap.track.terms.jacobian`), and solve its normal equations. Both run the same number of
iterations (convergence tests off) on the same data, in the same run, so the ratio is fair.

Usage::

    python scripts/bench_icp.py [--devices cpu cuda] [--quick] [--threads 1]

Each record is ``{"stage": "icp", "config": str, "device": str, "ms_per_frame": float,
"baseline_ms_per_frame": float}``; ``config`` names the backend, the batch size and the sizes.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import roma
import torch

from torchmocap.utils import torch_threads
from torchmocap.track.correspond import Correspondences
from torchmocap.synthetic.procedural import forward_kinematics, procedural_body
from torchmocap.track import apply_increment, jacobian, residuals, segment_centroids, solve_pose, transform_points
from torchmocap.track.options import SolveOptions
from torchmocap.names import NUM_SEGMENTS

S = NUM_SEGMENTS


def _data(B: int, n_model: int, n_hull: int, device: str, seed: int = 0):
    model = procedural_body(n_model, seed=2)
    subject = procedural_body(n_hull, seed=1)
    g = torch.Generator().manual_seed(seed)
    rv = torch.randn(B, S, 3, generator=g, dtype=torch.float64) * 0.2
    root = torch.randn(B, 3, generator=g, dtype=torch.float64) * 0.5
    truth = forward_kinematics(roma.rotvec_to_rotmat(rv), root, subject.joints)
    hull = transform_points(truth, subject.points, subject.labels).float()
    # Start a few degrees / centimetres off, as a tracker does from the previous frame.
    d = torch.randn(B, S, 6, generator=g, dtype=torch.float64)
    d[..., :3] *= math.radians(3) / math.sqrt(3)
    d[..., 3:] *= 0.01 / math.sqrt(3)
    cen = segment_centroids(model.points, model.labels)
    c = torch.einsum("bsij,sj->bsi", truth[..., :3, :3], cen) + truth[..., :3, 3]
    init = apply_increment(truth, d, c)
    dev = torch.device(device)
    return (
        model.points.float().to(dev),
        model.labels.to(dev),
        model.joints.float().to(dev),
        hull.to(dev),
        init.float().to(dev),
    )


def baseline_solve(points, labels, joints, hull, init, iterations: int, w_G: float = 100.0) -> torch.Tensor:
    """Reference ICP: k-d tree rebuilt each iteration, dense Jacobian, one sample at a time."""
    from scipy.spatial import cKDTree

    out = []
    P64 = points.double().cpu()
    lab = labels.cpu()
    J64 = joints.double().cpu()
    jw = torch.full((joints.shape[0],), w_G, dtype=torch.float64)
    for b in range(hull.shape[0]):
        poses = init[b:b + 1].double().cpu()
        z = hull[b].double().cpu()
        M = P64.shape[0]
        for _ in range(iterations):
            posed = transform_points(poses, P64, lab)[0]
            tree = cKDTree(z.numpy())
            _, idx = tree.query(posed.numpy())
            idx = torch.from_numpy(idx)
            corr = Correspondences(
                torch.arange(M)[None], z[idx][None], torch.ones(1, M, dtype=torch.float64), torch.zeros(1, M)
            )
            Jd = jacobian(poses, P64, lab, corr, J64, None, 1.0, jw)[0]
            r = residuals(torch.zeros(1, S, 6, dtype=torch.float64), poses, P64, lab, corr, J64, None, 1.0, jw)[0]
            A = Jd.T @ Jd + 1e-6 * torch.eye(6 * S, dtype=torch.float64)
            delta = -torch.linalg.solve(A, Jd.T @ r)
            cen = segment_centroids(P64, lab)
            c = torch.einsum("bsij,sj->bsi", poses[..., :3, :3], cen) + poses[..., :3, 3]
            poses = apply_increment(poses, delta.reshape(1, S, 6), c)
        out.append(poses)
    return torch.cat(out)


def _time(fn, repeats: int, device: str) -> float:
    fn()  # warm-up
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / repeats


def run(devices: list[str], quick: bool = False, threads: int | None = 1) -> list[dict]:
    """Time the solver per nearest-neighbour backend and batch size on each device.

    Args:
        devices: e.g. ``["cpu"]`` or ``["cpu", "cuda"]``; unavailable CUDA is skipped.
        quick: small sizes and one repeat (a smoke run).
        threads: torch CPU threads during the run (restored afterwards); None keeps the setting.

    Returns:
        One record per (device, config).
    """
    n_model, n_hull, iters = (1500, 5000, 5) if quick else (3000, 15000, 15)
    batch = 4 if quick else 32
    repeats = 1 if quick else 3
    records: list[dict] = []
    with torch_threads(threads or None):
        for device in devices:
            if device.startswith("cuda") and not torch.cuda.is_available():
                print(f"skipping {device}: CUDA not available")
                continue
            backends = ["brute", "voxel"] if device.startswith("cuda") else ["kdtree", "voxel", "brute"]
            # The baseline is per frame and CPU-only; measure it once per device run.
            pts, lab, jts, hull1, init1 = _data(1, n_model, n_hull, "cpu")
            base = _time(lambda: baseline_solve(pts, lab, jts, hull1, init1, iters), repeats, "cpu")
            for B in (1, batch):
                pts, lab, jts, hull, init = _data(B, n_model, n_hull, device)
                for nn in backends:
                    if nn == "brute" and B > 1 and not device.startswith("cuda"):
                        continue  # O(M N) per iteration: a GPU backend; one frame on the CPU is enough
                    # no gate and no normal test (the procedural hull has no normals); damping 1e-4
                    opt = SolveOptions(backend=nn, iterations=iters, xtol=0.0, ftol=0.0, damping=1e-4,
                                       max_distance=math.inf, max_normal_angle_deg=None, nn_voxel_size=0.02)
                    reps = repeats if B == 1 else 1
                    sec = _time(lambda: solve_pose(pts, lab, jts, hull, init_poses=init, options=opt), reps, device)
                    rec = {
                        "stage": "icp",
                        "config": f"{nn} B={B} M={pts.shape[0]} N={hull.shape[1]} it={iters}",
                        "device": device,
                        "ms_per_frame": 1000 * sec / B,
                        "baseline_ms_per_frame": 1000 * base,
                    }
                    records.append(rec)
                    print(
                        f"{device:5s} {rec['config']:40s} {rec['ms_per_frame']:9.1f} ms/frame   "
                        f"baseline {rec['baseline_ms_per_frame']:8.1f}   x{base * B / sec:5.1f}"
                    )
    return records


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", nargs="+", default=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (0 keeps the default)")
    ap.add_argument("--json", help="write the records to this file")
    a = ap.parse_args()
    recs = run(a.devices, quick=a.quick, threads=a.threads or None)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(recs, f, indent=1)


if __name__ == "__main__":
    main()
