"""Overlay pictures of the accuracy benchmark: the tracked model over camera frames, per motion.

For every benchmark motion this runs ONE cell of the benchmark grid (8 cameras, clean, soft
joints; the first subject of the split that holds the motion) exactly as
``scripts/benchmark_accuracy.py`` does (:func:`grid_cells` and :func:`run_cell` of that script,
nothing re-implemented), with the pipeline's overlays switched on (``output.overlays=true``), at
a reduced frame count. From the run folder's ``overlays/overlay_*.png`` (all cameras of one
frame tiled, :func:`torchmocap.outputs.write_overlays`) it cuts the tiles of a few cameras,
crops them around the subject (its projected truth joints) and saves one compact picture per
motion: rows = overlay frames, columns = cameras.

The overlay colours are the pipeline's (:func:`torchmocap.outputs.draw_overlay`): the posed
model's silhouette tinted light blue with a cyan outline, the skeleton's left side red, right
side green, midline orange. Whatever of the subject shows untinted is silhouette the model misses.

Usage::

    python scripts/benchmark_overlays.py                      # 12 frames, docs/figures/
    python scripts/benchmark_overlays.py --frames 12 --cams cam01 cam03 cam05 cam07 --out runs/overlays

Writes ``FIGURES/accuracy_overlay_<motion>.png`` and prints each cell's joint error and
silhouette IoU (the numbers beside the pictures in ``docs/accuracy_overlays.md``).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))


def _load_benchmark():
    """``scripts/benchmark_accuracy.py`` as a module (``scripts/`` is not a package)."""
    name = "benchmark_accuracy"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().with_name(f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


ba = _load_benchmark()

DEFAULT_FRAMES = 12
#: Cameras shown (of the 8-camera ring: cam01 on +x, then every 45° counter-clockwise; the subject
#: faces +x at rest, so cam01 sees its front, cam03 its left side, cam05 its back, cam07 its right).
DEFAULT_CAMS = ("cam01", "cam03", "cam05", "cam07")
#: Overlay frames per motion (evenly spaced over the tracked frames).
DEFAULT_OVERLAY_FRAMES = 3
#: Height of one cropped tile in the saved picture, pixels.
TILE_HEIGHT = 200
MAX_PNG_BYTES = 400_000


def overlay_cells(frames: int = DEFAULT_FRAMES, size: tuple[int, int] = ba.DEFAULT_SIZE) -> list:
    """One 8-camera clean soft-joint cell per benchmark motion (its split's first subject)."""
    cells = []
    for split in ("tuning", "heldout"):
        grid = ba.grid_cells(split, frames, size, cameras=(8,), noises=("clean",), hard_joints=False)
        first = grid[0].subject
        cells += [c for c in grid if c.subject == first]
    return cells


def _crop_box(joints_px: np.ndarray, w: int, h: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) around projected joints (J, 2): margins for head, hands and feet, 2:3 aspect."""
    ok = np.isfinite(joints_px).all(-1)
    p = joints_px[ok]
    if not len(p):
        return 0, 0, w, h
    (x0, y0), (x1, y1) = p.min(0), p.max(0)
    span = max(y1 - y0, x1 - x0, 1.0)
    y0, y1 = y0 - 0.35 * span, y1 + 0.15 * span  # the head is above the neck joint; feet below ankles
    x0, x1 = x0 - 0.2 * span, x1 + 0.2 * span
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    bh = max(y1 - y0, 1.5 * (x1 - x0))
    bw = bh / 1.5
    x0, x1, y0, y1 = cx - bw / 2, cx + bw / 2, cy - bh / 2, cy + bh / 2
    return (int(max(0, np.floor(x0))), int(max(0, np.floor(y0))),
            int(min(w, np.ceil(x1))), int(min(h, np.ceil(y1))))


def compose(run: Path, capture: Path, cams: Sequence[str], tile_height: int = TILE_HEIGHT) -> np.ndarray:
    """The picture (rows = overlay frames, columns = ``cams``) from a run's overlay mosaics.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    import cv2

    from torchmocap.calibration import read_calibration
    from torchmocap.synthetic.synth import read_ground_truth

    rig = read_calibration(capture / "calibration.toml")
    names_ = list(rig.names)
    missing = [c for c in cams if c not in names_]
    if missing:
        raise ValueError(f"--cams: {missing} not in the capture's cameras {names_}")
    truth, _ = read_ground_truth(capture / "ground_truth.csv")
    paths = sorted((run / "overlays").glob("overlay_*.png"))
    if not paths:
        raise FileNotFoundError(f"{run / 'overlays'}: no overlay_*.png (did the run track any frame?)")
    W0, H0 = (int(v) for v in rig.sizes[0])
    rows = []
    for p in paths:
        frame = int(p.stem.split("_")[1])
        mosaic = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
        tw = mosaic.shape[1] / len(names_)
        s = mosaic.shape[0] / H0  # mosaic pixels per image pixel
        jpx, _ = rig.project(truth[frame])
        tiles = []
        for cam in cams:
            c = names_.index(cam)
            x0, y0, x1, y1 = _crop_box(jpx[c].numpy() * s, int(round(tw)), mosaic.shape[0])
            off = int(round(c * tw))
            crop = mosaic[y0:y1, off + x0:off + x1]
            crop = cv2.resize(crop, (max(1, round(crop.shape[1] * tile_height / crop.shape[0])), tile_height),
                              interpolation=cv2.INTER_AREA if crop.shape[0] > tile_height else cv2.INTER_LINEAR)
            cv2.putText(crop, f"{cam} f{frame}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                        cv2.LINE_AA)
            tiles.append(crop)
        width = max(t.shape[1] for t in tiles)
        tiles = [np.pad(t, ((0, 0), (0, width - t.shape[1]), (0, 0))) for t in tiles]
        rows.append(np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0)), constant_values=255) for t in tiles], 1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return np.concatenate(rows, 0)


def save_png(path: Path, img: np.ndarray, max_bytes: int = MAX_PNG_BYTES) -> int:
    """Write an RGB PNG, halving its size until it is under ``max_bytes``; returns the bytes."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
        if not ok:
            raise RuntimeError(f"could not encode {path}")
        if len(buf) <= max_bytes or min(img.shape[:2]) < 64:
            path.write_bytes(buf.tobytes())
            return len(buf)
        img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help=f"frames per cell (default {DEFAULT_FRAMES})")
    ap.add_argument("--size", type=ba._size, default=ba.DEFAULT_SIZE,
                    help=f"image size WxH (default the benchmark's {ba.DEFAULT_SIZE[0]}x{ba.DEFAULT_SIZE[1]})")
    ap.add_argument("--overlay-frames", type=int, default=DEFAULT_OVERLAY_FRAMES, help="rows per picture")
    ap.add_argument("--cams", nargs="+", default=list(DEFAULT_CAMS), help="cameras shown (columns)")
    ap.add_argument("--motions", nargs="+", default=None, help="only these motions")
    ap.add_argument("--config", default=None, help="pipeline YAML (default: the benchmark's)")
    ap.add_argument("--out", default="runs/overlays", help="captures and runs (default runs/overlays)")
    ap.add_argument("--figures", default=str(ROOT / "docs" / "figures"), help="where the PNGs go")
    args = ap.parse_args(argv)
    if args.frames < 2:
        ap.error(f"--frames: expected at least 2, got {args.frames}")

    from torchmocap.body import load_repository
    from torchmocap.utils import torch_threads

    cells = overlay_cells(args.frames, args.size)
    if args.motions:
        cells = [c for c in cells if c.motion in args.motions]
    out = Path(args.out)
    config = args.config
    if config is None:
        p = ROOT / "torchmocap" / "configs" / "demo.yaml"
        config = p if p.is_file() else None
    overrides = ("output.overlays=true", f"output.overlay_frames={args.overlay_frames}")
    repo = load_repository()
    status = 0
    summary = []
    with torch_threads(1):
        for cell in cells:
            rec = ba.run_cell(cell, out, repo, config, overrides)
            if rec["status"] != "ok":
                print(f"{cell.name}: FAILED {rec.get('error')}", file=sys.stderr)
                status = 1
                continue
            run = Path(rec["run"])
            img = compose(run, Path(rec["capture"]), args.cams)
            fig = Path(args.figures) / f"accuracy_overlay_{cell.motion}.png"
            nbytes = save_png(fig, img)
            rep = json.loads((run / "report.json").read_text())
            iou = rep.get("silhouette_iou_mean", {})
            row = {"motion": cell.motion, "cell": cell.name, "figure": str(fig), "kB": nbytes // 1000,
                   "mean_joint_error_mm": rec["mean_joint_error_mm"], "per_joint_mm": rec["per_joint_mm"],
                   "knee_flexion_error_deg": rec.get("knee_flexion_error_deg"),
                   "knee_adduction_error_deg": rec.get("knee_adduction_error_deg"),
                   "silhouette_iou_mean": iou, "overlay_frames": rep.get("overlays")}
            summary.append(row)
            print(json.dumps(row), flush=True)
    (out / "overlays.json").write_text(json.dumps(summary, indent=1))
    return status


if __name__ == "__main__":
    sys.exit(main())
