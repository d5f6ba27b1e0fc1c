"""Off-grid bodies: the shape fit against the selected repository model, on subjects the repository
has never seen (needs the anny extra: ``pip install -e ".[anny]"``).

The 8 subjects of ``scripts/offgrid_subjects.json`` are anny bodies with continuous phenotypes and
the local changes of :data:`torchmocap.body.build.BODY_CHANGES` (belly, girths, limb lengths),
drawn once (``--make-subjects``: seed 2026, 400 candidates, one per sex and BMI band with statures
1.50-1.95 m) and split before any tuning: tuning 0, 1, 4, 5 and held out 2, 3, 6, 7, both sexes in
each. Their joints are anny's own (no displaced chain: ``benchmark_accuracy.py`` keeps those).

Each subject has two cells, 48 frames at 480x360 each, rendered colour video with plates:

- subjects 0, 2, 4, 6: gait with 8 cameras, a deep squat with 4;
- subjects 1, 3, 5, 7: a turn in place with 8 cameras, a lunge with 4, in 25 mm of loose clothing
  (the ``clothed`` noise of ``benchmark_accuracy.py``);
- the 8-camera ring at 1.6 m (subjects 0-3) or 2.2 m (4-7), the 4-camera ring at 1.0 m (0-3) or
  1.6 m (4-7).

Each cell is tracked with the default config (plate silhouettes) twice: ``body.fit=none`` (the
selected, scaled repository model) and ``body.fit=shape``. Per run: the mean error of the 12 limb
joints, hip/knee/ankle angle errors in three planes, the fitted stature, volume and hip width
against the truth, the silhouette IoU, flagged frames and seconds.

Usage:
    python scripts/benchmark_shapes.py --split tuning --out runs/shapes [--configs none shape]
    python scripts/benchmark_shapes.py --report runs/shapes     (the tables of every results file)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

SUBJECTS_FILE = ROOT / "scripts" / "offgrid_subjects.json"
FRAMES = 48
SIZE = (480, 360)
SPLITS = {"tuning": (0, 1, 4, 5), "heldout": (2, 3, 6, 7)}
LIMB_JOINTS = ("left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist",
               "left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle")
BASE = ("silhouettes.method=plate", "output.overlays=false", "output.plots=false")


def cells(split: str) -> list[dict[str, Any]]:
    out = []
    for k in (SPLITS["tuning"] + SPLITS["heldout"] if split == "all" else SPLITS[split]):
        low = k < 4
        moves = ("gait", "squat") if k % 2 == 0 else ("turn", "lunge")
        noise = "clean" if k % 2 == 0 else "clothed"
        for motion, cams, height in ((moves[0], 8, 1.6 if low else 2.2), (moves[1], 4, 1.0 if low else 1.6)):
            out.append(dict(subject=k, split="tuning" if k in SPLITS["tuning"] else "heldout", motion=motion,
                            cameras=cams, height=height, noise=noise,
                            name=f"o{k}_{motion}_c{cams}_h{int(height * 10):02d}_{noise}"))
    return out


def make_subjects(path: Path = SUBJECTS_FILE) -> list[dict]:
    """Draw the 8 subjects (once; the file is then fixed): 400 candidates of
    :func:`~torchmocap.body.build.sample_body_parameters` (seed 2026, local-change SD 0.3, anny height
    0-0.8), per sex the first in each BMI band 18-22, 22-26.5, 26.5-30.5, 30.5-35 within a stature
    band, alternating men and women."""
    from torchmocap.body import build
    from torchmocap.body.model import mesh_volume, stature

    m = build.load_anny_body()
    cand = build.sample_body_parameters(400, seed=2026, change_sd=0.3, height=(0.0, 0.8))
    v, _ = build.body_rest(m, cand)
    s = stature(v).numpy()
    vol = mesh_volume(v, m.faces.long()).numpy()
    bmi = vol * 1010 / s ** 2
    bins = [(18, 22), (22, 26.5), (26.5, 30.5), (30.5, 35)]
    stat = {"male": [(1.60, 1.75), (1.75, 1.95), (1.65, 1.80), (1.80, 1.95)],
            "female": [(1.50, 1.62), (1.62, 1.80), (1.55, 1.70), (1.50, 1.65)]}
    picked: dict[str, list] = {"male": [], "female": []}
    for sex in picked:
        for b, sb in zip(bins, stat[sex]):
            i = next(i for i, p in enumerate(cand) if (p["gender"] > 0.5) == (sex == "female")
                     and b[0] <= bmi[i] < b[1] and sb[0] <= s[i] < sb[1])
            picked[sex].append(dict(index=i, stature=float(s[i]), bmi=float(bmi[i]), volume=float(vol[i]), sex=sex,
                                    params=cand[i]))
    subs = [x for pair in zip(picked["male"], picked["female"]) for x in pair]
    for k, x in enumerate(subs):
        x["split"] = "tuning" if k in SPLITS["tuning"] else "heldout"
    path.write_text(json.dumps(subs, indent=1))
    return subs


def make_capture(cell: dict, out: Path, anny_model) -> tuple[Path, dict]:
    """Render the cell's capture (reused when complete) and its truth shape."""
    import benchmark_accuracy as B
    from torchmocap.body import build
    from torchmocap.body.shape_space import hip_width
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import NoiseOptions, synthesize
    from torchmocap.utils import torch_threads

    folder = out / "captures" / cell["name"]
    truth_file = folder / "truth_shape.json"
    if truth_file.is_file() and (folder / "ground_truth.csv").is_file():
        return folder, json.loads(truth_file.read_text())
    subs = json.loads(SUBJECTS_FILE.read_text())
    body = build.body_model(anny_model, subs[cell["subject"]]["params"], name=f"offgrid{cell['subject']}")
    fps = FRAMES / B.MOTION_SPAN_S[cell["motion"]]
    rig = ring_rig(cell["cameras"], size=SIZE, radius=4.0, height=cell["height"], target_height=0.9)
    with torch_threads(1):
        synthesize(folder, body, get_motion(cell["motion"], FRAMES, fps), rig, seed=cell["subject"],
                   noise=NoiseOptions.parse(B.NOISE_PRESETS[cell["noise"]]), write_masks=False)
    truth = dict(stature=float(body.stature), volume=float(body.volume), hip_width=float(hip_width(body.joints)),
                 sex=body.sex)
    truth_file.write_text(json.dumps(truth))
    return folder, truth


def run(cell: dict, cap: Path, truth: dict, fit: str, out: Path) -> dict[str, Any]:
    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline
    from torchmocap.utils import torch_threads

    rec: dict[str, Any] = {**cell, "fit": fit, "truth": truth, "status": "failed"}
    t0 = time.perf_counter()
    try:
        cfg = load_config(None, [*BASE, f"body.fit={fit}"])
        with torch_threads(1):
            res = Pipeline(cfg, progress=False).run(cap, out / "runs" / f"{cell['name']}_{fit}", overwrite=True,
                                                    truth=cap / "ground_truth.csv")
        r = res.report
        ev = r["evaluation"]
        m = r["model"]
        f = m.get("fit") or {}
        body = f if f else dict(stature=m.get("scaled_stature", m["stature"]),
                                volume=m["volume"] * m.get("scale", 1.0) ** 3, hip_width=None)
        if body.get("hip_width") is None:
            sub = res.subject
            body["hip_width"] = sub.hip_width
        ang = {j: {p: ev["angles"][j][p]["mae_deg"] for p in ("flexion", "adduction", "rotation")}
               for j in ev["angles"]}
        rec.update(
            status="ok", seconds=time.perf_counter() - t0,
            joint_error_mm=float(np.mean([ev["per_joint"][j]["mean_mm"] for j in LIMB_JOINTS])),
            joint_error_all_mm=ev["mean_joint_error_mm"], angles_mae_deg=ang,
            knee_flexion_deg=ev["knee_flexion_error_deg"], knee_adduction_deg=ev["knee_adduction_error_deg"],
            stature_error_mm=1000 * (body["stature"] - truth["stature"]),
            hip_width_error_mm=1000 * (body["hip_width"] - truth["hip_width"]),
            volume_error_pct=100 * (body["volume"] / truth["volume"] - 1),
            selected=m.get("selected_name", m.get("name")), selected_sex=m.get("sex"),
            iou_mean=float(np.nanmean([v for v in r["silhouette_iou_mean"].values() if v is not None])),
            flagged_frames=len(r.get("frame_flags", [])), timings_s=r["timings_s"],
        )
    except Exception as err:  # noqa: BLE001 - a failed cell is a result
        rec.update(error=f"{type(err).__name__}: {err}", seconds=time.perf_counter() - t0)
    return rec


def table(records: Sequence[dict]) -> str:
    """Markdown: one row per split x cameras x clothing x fit (means over cells), then every cell."""
    ok = [r for r in records if r["status"] == "ok"]
    groups: dict[tuple, list] = {}
    for r in ok:
        groups.setdefault((r["split"], r["cameras"], r["noise"], r["fit"]), []).append(r)
    lines = ["| split | cameras | clothing | body | cells | joint error (12 limb joints) | knee flexion | "
             "knee ab/adduction | hip flexion | ankle flexion | |stature error| (max) | |hip width error| (max) "
             "| volume error | IoU |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def mae(rs, joint, plane):
        return np.mean([np.mean([r["angles_mae_deg"][s + joint][plane] for s in ("left_", "right_")]) for r in rs])

    for key in sorted(groups):
        rs = groups[key]
        st = np.abs([r["stature_error_mm"] for r in rs])
        hw = np.abs([r["hip_width_error_mm"] for r in rs])
        lines.append(
            f"| {key[0]} | {key[1]} | {'25 mm' if key[2] == 'clothed' else 'none'} | {key[3]} | {len(rs)} | "
            f"{np.mean([r['joint_error_mm'] for r in rs]):.1f} mm | {mae(rs, 'knee', 'flexion'):.1f}° | "
            f"{mae(rs, 'knee', 'adduction'):.1f}° | {mae(rs, 'hip', 'flexion'):.1f}° | {mae(rs, 'ankle', 'flexion'):.1f}° | "
            f"{st.mean():.0f} ({st.max():.0f}) mm | {hw.mean():.0f} ({hw.max():.0f}) mm | "
            f"{np.mean([r['volume_error_pct'] for r in rs]):+.1f} % | {np.mean([r['iou_mean'] for r in rs]):.3f} |")
    lines += ["", "| cell | body | joint error | knee flex / add | hip flex | ankle flex | stature | hip width | "
                  "volume | selected | IoU | flagged | s |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(ok, key=lambda r: (r["name"], r["fit"])):
        a = r["angles_mae_deg"]
        lines.append(
            f"| {r['name']} | {r['fit']} | {r['joint_error_mm']:.1f} mm | "
            f"{(a['left_knee']['flexion'] + a['right_knee']['flexion']) / 2:.1f}° / "
            f"{(a['left_knee']['adduction'] + a['right_knee']['adduction']) / 2:.1f}° | "
            f"{(a['left_hip']['flexion'] + a['right_hip']['flexion']) / 2:.1f}° | "
            f"{(a['left_ankle']['flexion'] + a['right_ankle']['flexion']) / 2:.1f}° | "
            f"{r['stature_error_mm']:+.0f} mm | {r['hip_width_error_mm']:+.0f} mm | {r['volume_error_pct']:+.1f} % | "
            f"{r['selected']} ({r['selected_sex']}) | {r['iou_mean']:.3f} | {r['flagged_frames']} | {r['seconds']:.0f} |")
    failed = [r for r in records if r["status"] != "ok"]
    for r in failed:
        lines.append(f"\nFAILED {r['name']} {r['fit']}: {r.get('error')}")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="tuning", choices=("tuning", "heldout", "all"))
    ap.add_argument("--configs", nargs="+", default=["none", "shape"], choices=("none", "shape"),
                    help="body.fit values to run (default both)")
    ap.add_argument("--cells", nargs="+", default=None, help="only these cell names")
    ap.add_argument("--out", default="runs/shapes")
    ap.add_argument("--report", default=None, metavar="FOLDER", help="print the tables of FOLDER's results and exit")
    ap.add_argument("--make-subjects", action="store_true", help="draw the subjects again into offgrid_subjects.json")
    args = ap.parse_args(argv)
    if args.report:
        recs = [r for p in sorted(Path(args.report).glob("shapes_*.json")) for r in json.loads(p.read_text())]
        text = table(recs)
        (Path(args.report) / "shapes.md").write_text(text)
        print(text)
        return 0
    if args.make_subjects:
        make_subjects()
        return 0
    try:
        from torchmocap.body import build

        anny_model = build.load_anny_body()
    except ImportError as err:
        print(f"benchmark_shapes needs the anny extra (pip install -e \".[anny]\"): {err}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [c for c in cells(args.split) if args.cells is None or c["name"] in args.cells]
    results = out / f"shapes_{args.split}.json"
    records = json.loads(results.read_text()) if results.is_file() else []
    done = {(r["name"], r["fit"]) for r in records if r["status"] == "ok"}
    for c in todo:
        cap, truth = make_capture(c, out, anny_model)
        for fit in args.configs:
            if (c["name"], fit) in done:
                continue
            rec = run(c, cap, truth, fit, out)
            records = [r for r in records if (r["name"], r["fit"]) != (c["name"], fit)] + [rec]
            results.write_text(json.dumps(records, indent=1, default=float))
            print(f"{c['name']:32s} {fit:5s} " + (f"{rec['joint_error_mm']:6.1f} mm, stature {rec['stature_error_mm']:+.0f} mm, "
                                                  f"hip {rec['hip_width_error_mm']:+.0f} mm, {rec['seconds']:.0f} s"
                                                  if rec["status"] == "ok" else rec.get("error", "failed")), flush=True)
    print(table(records))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
