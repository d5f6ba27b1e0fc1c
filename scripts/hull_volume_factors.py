"""How much a visual hull over-estimates a body, by camera count: the volume factor and the stature error.

A visual hull is a superset of the body: more so with fewer cameras (the phantom volume between
the views) and coarser voxels. Model selection divides the hull volume by a factor, so the factor
must depend on the camera count. This script measures it on synthetic bodies with exact masks:

- bodies: shipped repository models, split ONCE, here, into FIT bodies (which set the factors) and
  HELD-OUT bodies (on which the corrected volume is checked), both sexes and a spread of sizes in
  each;
- poses: standing with the arms down, mid-stance of gait, the bottom of a squat, each turned to
  three headings (0, 30, 60 deg);
- rigs: rings of 4, 6 and 8 cameras (radius 4 m, aimed at 0.9 m) at two heights (1.0 and 2.2 m),
  480x360, 50 deg field of view;
- the carve: :func:`torchmocap.hull.carve_coarse_to_fine` at 1 cm (the default) of the exact
  rasterised masks, strict (``max_background=0``), in a box around the body.

Per sample: ``ratio = hull volume / body volume`` (the posed mesh's divergence-theorem volume) and
``top error = hull top - body top`` (the posed mesh's highest vertex). The factors are the FIT
bodies' mean ratio per camera count, with its SD as the band; the HELD-OUT rows give the corrected
volume error ``hull volume / factor / body volume - 1``.

Usage::

    python scripts/hull_volume_factors.py --out runs/hull_factors        # ~5-10 min on 2 cores
    python scripts/hull_volume_factors.py --quick --out /tmp/hf           # 1 body, 1 pose, seconds

Writes ``OUT/hull_volume_factors.json`` (samples and summary) and ``OUT/hull_volume_factors.md``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from torchmocap.body import load_repository  # noqa: E402
from torchmocap.body.model import mesh_volume  # noqa: E402
from torchmocap.cameras import ring_rig  # noqa: E402
from torchmocap.hull import VoxelGrid, carve_coarse_to_fine, hull_stats  # noqa: E402
from torchmocap.render import rasterize  # noqa: E402
from torchmocap.synthetic.motions import ground, get_motion  # noqa: E402
from torchmocap.synthetic.synth import pose_sequence  # noqa: E402
from torchmocap.utils import torch_threads  # noqa: E402

#: FIT bodies (repository index): both sexes, small to large. Fixed before any measurement.
FIT_BODIES = (3, 20, 41, 57, 66, 87, 100, 118)
#: HELD-OUT bodies: never used to set a factor.
HELDOUT_BODIES = (10, 28, 49, 77, 95, 110)
CAMERAS = (4, 6, 8)
HEIGHTS = (1.0, 2.2)
POSES = ("stand", "gait", "squat")
YAWS = (0.0, 30.0, 60.0)
SIZE = (480, 360)
VOXEL = 0.01


def _posed(model, pose: str) -> torch.Tensor:
    """(V, 3) world vertices of the model in one frame of ``pose``, on the floor."""
    motion = {"stand": lambda: get_motion("stand", 1, 30, arm_adduction_deg=60.0),
              "gait": lambda: get_motion("gait", 12, 30),
              "squat": lambda: get_motion("squat", 24, 30)}[pose]()
    motion = ground(motion, model)
    t = {"stand": 0, "gait": 3, "squat": 12}[pose]
    poses, _ = pose_sequence(model, motion)
    v = model.pose_lbs(poses[t])
    return v - torch.tensor([float(v[:, 0].mean()), float(v[:, 1].mean()), 0.0], dtype=v.dtype)


def _yawed(v: torch.Tensor, deg: float) -> torch.Tensor:
    a = math.radians(deg)
    R = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]], dtype=v.dtype)
    return v @ R.T


def sample(v: torch.Tensor, faces: torch.Tensor, C: int, height: float) -> dict:
    rig = ring_rig(C, radius=4.0, height=height, target_height=0.9, size=SIZE, dtype=torch.float64)
    masks = rasterize(v, faces, rig, cull_backfaces=True).mask[None]
    lo = v.amin(0) - 0.3
    hi = v.amax(0) + 0.3
    lo[2] = 0.0
    grid = VoxelGrid.from_bounds(lo.tolist(), hi.tolist(), VOXEL)
    carved = carve_coarse_to_fine(masks, rig.to(dtype=torch.float32), grid)
    st = hull_stats(carved, dtype=torch.float64)
    body_v = float(mesh_volume(v[None], faces)[0])
    return {"cameras": C, "height": height, "hull_volume": float(st.volume[0]), "body_volume": body_v,
            "ratio": float(st.volume[0]) / body_v, "top_error_m": float(st.top[0]) - float(v[:, 2].max())}


def summarize(samples: list[dict]) -> dict:
    out = {}
    for C in sorted({s["cameras"] for s in samples}):
        fit = np.array([s["ratio"] for s in samples if s["cameras"] == C and s["split"] == "fit"])
        factor = float(fit.mean()) if len(fit) else float("nan")
        row = {"factor": round(factor, 4), "factor_sd": round(float(fit.std()), 4) if len(fit) else None,
               "fit_samples": int(len(fit))}
        for split in ("fit", "heldout"):
            ss = [s for s in samples if s["cameras"] == C and s["split"] == split]
            if not ss:
                continue
            err = np.array([s["ratio"] / factor - 1 for s in ss])
            top = np.array([s["top_error_m"] for s in ss])
            row[split] = {"samples": len(ss), "corrected_volume_error_mean_pct": round(100 * float(err.mean()), 2),
                          "corrected_volume_error_abs_max_pct": round(100 * float(np.abs(err).max()), 2),
                          "ratio_min": round(float(min(s["ratio"] for s in ss)), 3),
                          "ratio_max": round(float(max(s["ratio"] for s in ss)), 3),
                          "top_error_mean_cm": round(100 * float(top.mean()), 2),
                          "top_error_max_cm": round(100 * float(top.max()), 2)}
        out[str(C)] = row
    return out


def write_md(path: Path, summary: dict, seconds: float, args) -> None:
    lines = ["# Visual-hull volume factors and stature errors by camera count", "",
             f"`python scripts/hull_volume_factors.py{' --quick' if args.quick else ''} --out {args.out}` "
             f"({seconds:.0f} s). Exact rasterised masks, 1 cm strict carve, rings of cameras at "
             f"{', '.join(str(h) for h in HEIGHTS)} m, poses {', '.join(POSES)} at headings "
             f"{', '.join(str(int(y)) for y in YAWS)} deg; FIT bodies {list(FIT_BODIES)}, HELD-OUT {list(HELDOUT_BODIES)} "
             "(repository indices).", "",
             "| cameras | factor (FIT mean) | SD | held-out corrected volume error: mean / max abs | held-out ratio range | "
             "held-out top error: mean / max |", "|---|---|---|---|---|---|"]
    for C, r in summary.items():
        h = r.get("heldout") or r.get("fit")
        lines.append(f"| {C} | {r['factor']:.3f} | {r['factor_sd']:.3f} | {h['corrected_volume_error_mean_pct']:+.1f} % / "
                     f"{h['corrected_volume_error_abs_max_pct']:.1f} % | {h['ratio_min']:.3f}–{h['ratio_max']:.3f} | "
                     f"{h['top_error_mean_cm']:+.1f} / {h['top_error_max_cm']:+.1f} cm |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--quick", action="store_true", help="one FIT and one HELD-OUT body, one pose and heading")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    repo = load_repository()
    bodies = [(i, "fit") for i in FIT_BODIES] + [(i, "heldout") for i in HELDOUT_BODIES]
    poses, yaws = POSES, YAWS
    if args.quick:
        bodies, poses, yaws = [(FIT_BODIES[0], "fit"), (HELDOUT_BODIES[0], "heldout")], ("stand",), (0.0,)
    samples = []
    t0 = time.perf_counter()
    with torch_threads(1):
        for i, split in bodies:
            model = repo.model(i, dtype=torch.float64)
            faces = model.faces
            for pose in poses:
                base = _posed(model, pose)
                for yaw in yaws:
                    v = _yawed(base, yaw)
                    for C in CAMERAS:
                        for h in HEIGHTS:
                            s = sample(v, faces, C, h)
                            s.update(body=i, split=split, sex=str(repo.sex[i]), stature=float(repo.stature[i]),
                                     pose=pose, yaw=yaw)
                            samples.append(s)
            print(f"body {i} ({split}, {repo.sex[i]}, {repo.stature[i]:.2f} m): {time.perf_counter() - t0:.0f} s",
                  flush=True)
    summary = summarize(samples)
    seconds = time.perf_counter() - t0
    (args.out / "hull_volume_factors.json").write_text(json.dumps({"summary": summary, "samples": samples}, indent=1))
    write_md(args.out / "hull_volume_factors.md", summary, seconds, args)
    print((args.out / "hull_volume_factors.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
