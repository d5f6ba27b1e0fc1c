"""Accuracy benchmark: the whole pipeline on a grid of synthetic captures, against their truth.

The grid is subjects x motions x {4, 8} cameras x {clean, noisy}, plus hard-joint rows
(``track.terms.hard_joints=true``) on the 8-camera clean cells, each compared with the same cell tracked
with soft joints. It is split once, here, before any tuning, into a TUNING part (subjects and
motions one may look at while choosing parameters) and a HELD-OUT part (other subjects, other
motions, reported as their own rows). Everything is seeded; a cell is fully defined by its name.

Protocol of one cell (reusing :mod:`torchmocap.synthetic.synth`, :class:`torchmocap.pipeline.Pipeline` and
:mod:`torchmocap.analysis.evaluate`, nothing re-implemented):

1. The subject is repository model ``i`` given its own kinematic chain
   (:func:`torchmocap.synthetic.synth.subject_with_own_chain`, joint centres displaced by
   N(0, :data:`JOINT_OFFSET_STD`²) per axis) and, in noisy cells, loose clothing.
2. It performs the motion in front of a ring of cameras; :func:`torchmocap.synthetic.synth.synthesize`
   writes colour frames and empty plates (no masks) into ``out/captures/<capture>``.
3. The pipeline runs on a copy of the repository WITHOUT model ``i`` (:func:`repository_without`),
   so the tracked model is always a different body, with background subtraction
   (``silhouettes.method=plate``), into ``out/runs/<cell>``, with the truth.
4. The record keeps ``report["evaluation"]`` of the run: mean and per-joint joint-centre error,
   knee flexion and ab/adduction error (mean ± SD of the absolute per-frame error, both knees
   pooled), plus frames tracked, the model selected and the timings.

Usage::

    python scripts/benchmark_accuracy.py --quick                 # smoke test (1 cell, seconds)
    python scripts/benchmark_accuracy.py --split tuning          # default: the tuning part only
    python scripts/benchmark_accuracy.py --split heldout         # only once the tracker is frozen
    python scripts/benchmark_accuracy.py --split all --frames 30 --size 640x480 --out runs/benchmark

Writes ``OUT/accuracy.json`` (a list of records, rewritten after every cell) and
``OUT/accuracy.md`` (the protocol, the split, one row per cell, aggregate rows per split x
cameras x noise x joints, and the seed paper's numbers).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import traceback
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from torchmocap import names  # noqa: E402
from torchmocap.body.repository import Repository  # noqa: E402

# --------------------------------------------------------------------------- the fixed split
#: Repository models used as TUNING subjects (index -> why). Model 57 is the demo's subject.
TUNING_SUBJECTS = {57: "male, 1.92 m, 0.152 m^3 (the demo subject)",
                   87: "female, 1.63 m, 0.049 m^3"}
#: TUNING motions. "jacks" was added in the fifth landing: the held-out motions stand in place, so
#: their first frame takes its heading from yaw hypotheses, which gait and throw (the subject
#: travels) never exercised; jacks stands in place too. The held-out part is unchanged.
TUNING_MOTIONS = ("gait", "throw", "jacks")
#: HELD-OUT subjects: never run while choosing parameters.
HELDOUT_SUBJECTS = {77: "female, 1.55 m, 0.044 m^3",
                    28: "male, 1.75 m, 0.067 m^3"}
#: HELD-OUT motions. "pivot" (a turn in place on one foot, a knee lifted, an arm raised) was added
#: in the tenth landing, with the ``clothed`` cells: a capture like it was once tracked facing
#: backwards in every frame. It was never run while choosing the start's parameters.
HELDOUT_MOTIONS = ("squat", "turn", "pivot")
SPLITS = {"tuning": (TUNING_SUBJECTS, TUNING_MOTIONS), "heldout": (HELDOUT_SUBJECTS, HELDOUT_MOTIONS)}

CAMERAS = (4, 8)
NOISES = ("clean", "noisy", "clothed")
#: Noise levels: clean = no imperfection at all; noisy = the ``mild`` preset of
#: :meth:`torchmocap.synthetic.synth.NoiseOptions.parse` (sensor noise, calibration errors, 5 mm clothing,
#: floor shadow; segmentation blobs only affect written masks, which are not written here).
NOISE_PRESETS = {"clean": "none", "noisy": "mild",
                 "clothed": "sensor_sigma=2,calib_rotation_deg=0.1,calib_translation_m=0.002,calib_focal_frac=0.002,"
                            "seg_blobs=2,clothing_m=0.025,shadow=0.3"}
#: The ``clothed`` level (``mild`` with 25 mm of loose clothing instead of 5 mm) is run for these
#: motions only: the turns in place, where a body's outline from behind is closest to its outline
#: from the front.
CLOTHED_MOTIONS = ("turn", "pivot")
#: Hard-joint rows are added for these (cameras, noise) cells.
HARD_JOINT_CELLS = ((8, "clean"),)

#: Std of the subject's own joint-centre displacements (metres), as in the demo.
JOINT_OFFSET_STD = 0.015
#: Seconds of each motion covered by the frames (fps = frames / span unless --fps is given):
#: one gait stride, one squat repetition, the whole throw, the whole turn, two jacks.
MOTION_SPAN_S = {"gait": 1.1, "squat": 3.0, "throw": 1.6, "turn": 3.0, "pivot": 2.0, "jacks": 2.4, "lunge": 4.0, "rom": 6.0, "stand": 1.0}

DEFAULT_FRAMES = 30
DEFAULT_SIZE = (480, 360)  # the demo's size; --size 640x480 for finer silhouettes
QUICK_FRAMES = 12
QUICK_SIZE = (320, 240)

#: Ring of cameras, as in the demo.
RIG = {"radius": 4.0, "height": 1.6, "target_height": 0.9}

#: Pipeline overrides every cell uses (on top of the config file): background subtraction, no
#: overlays or plots (speed).
BASE_OVERRIDES = ("silhouettes.method=plate", "output.overlays=false", "output.plots=false")

#: The seed paper (Mündermann, Corazza, Andriacchi): real subjects against a marker system.
PAPER = {"joint_error_mm": 10.0, "knee_flexion_deg": (2.3, 1.0), "knee_adduction_deg": (1.6, 0.9)}


@dataclass(frozen=True)
class Cell:
    """One grid cell; ``name`` and ``capture_name`` identify it on disk."""

    split: str
    subject: int
    motion: str
    cameras: int
    noise: str
    joints: str = "soft"
    frames: int = DEFAULT_FRAMES
    size: tuple[int, int] = DEFAULT_SIZE
    fps: Optional[float] = None

    @property
    def capture_name(self) -> str:
        w, h = self.size
        fps = "" if self.fps is None else f"_f{self.fps:g}"
        return f"s{self.subject:03d}_{self.motion}_c{self.cameras}_{self.noise}_t{self.frames}{fps}_{w}x{h}"

    @property
    def name(self) -> str:
        return f"{self.split}_{self.capture_name}_{self.joints}"

    @property
    def seed(self) -> int:
        """Scene/noise seed: fixed by subject and motion (the same for 4 and 8 cameras)."""
        return zlib.crc32(f"{self.subject}/{self.motion}".encode()) % (2 ** 31)

    @property
    def effective_fps(self) -> float:
        return float(self.fps) if self.fps else self.frames / MOTION_SPAN_S.get(self.motion, 1.0)


def grid_cells(split: str = "tuning", frames: int = DEFAULT_FRAMES, size: tuple[int, int] = DEFAULT_SIZE,
               fps: Optional[float] = None, cameras: Sequence[int] = CAMERAS,
               noises: Sequence[str] = NOISES, hard_joints: bool = True) -> list[Cell]:
    """The grid cells of ``split`` (``tuning``, ``heldout`` or ``all``), in a fixed order."""
    parts = ("tuning", "heldout") if split == "all" else (split,)
    for p in parts:
        if p not in SPLITS:
            raise ValueError(f"--split: expected tuning, heldout or all, got {split!r}")
    cells = []
    for p in parts:
        subjects, motions = SPLITS[p]
        for s in subjects:
            for m in motions:
                for c in cameras:
                    for n in noises:
                        if n == "clothed" and m not in CLOTHED_MOTIONS:
                            continue
                        kw = dict(split=p, subject=s, motion=m, cameras=c, noise=n, frames=frames,
                                  size=tuple(size), fps=fps)
                        cells.append(Cell(**kw))
                        if hard_joints and (c, n) in HARD_JOINT_CELLS:
                            cells.append(Cell(joints="hard", **kw))
    return cells


def quick_cells() -> list[Cell]:
    """The smoke-test grid: one tuning subject, gait, 8 cameras, clean, few small frames."""
    return [Cell("tuning", next(iter(TUNING_SUBJECTS)), "gait", 8, "clean", frames=QUICK_FRAMES, size=QUICK_SIZE)]


# --------------------------------------------------------------------------- repository subset
def repository_without(repo: Repository, exclude: Iterable[int]) -> tuple[Repository, np.ndarray]:
    """A copy of ``repo`` without the models ``exclude``, and the original index of each kept one.

    The per-model arrays (vertices, joints, rest frames, stature, volume, phenotype) are sliced;
    the shared topology is kept. Note :meth:`Repository.select` normalises by the spread of the
    remaining models, and :meth:`Repository.model` names models by their index in the copy:
    map it back with the returned array.

    Returns:
        (the subset, kept (M',) original indices).
    """
    drop = {int(i) for i in exclude}
    kept = np.array([i for i in range(len(repo)) if i not in drop], dtype=np.int64)
    per_model = ("vertices_q", "joints", "rest_frames", "stature", "volume", "phenotype")
    sub = dataclasses.replace(repo, **{k: getattr(repo, k)[kept] for k in per_model},
                              source=f"{repo.source} (without models {sorted(drop)})")
    return sub, kept


# --------------------------------------------------------------------------- one cell
def _noise(cell: Cell):
    from torchmocap.synthetic.synth import NoiseOptions

    return NoiseOptions.parse(NOISE_PRESETS[cell.noise])


def _capture_ok(folder: Path, cell: Cell, subject_name: str) -> bool:
    """Whether ``folder`` is a complete capture of this cell (``subject.json`` is written last)."""
    info_p = folder / "subject.json"
    if not info_p.is_file():
        return False
    try:
        info = json.loads(info_p.read_text())
    except ValueError:
        return False
    return (info.get("model") == subject_name and info.get("motion") == cell.motion
            and info.get("frames") == cell.frames and len(info.get("cameras", [])) == cell.cameras
            and info.get("image_size") == list(cell.size) and info.get("seed") == cell.seed
            and info.get("noise") == dataclasses.asdict(_noise(cell))
            and math.isclose(float(info.get("fps", -1)), cell.effective_fps))


def make_capture(cell: Cell, out: Path, repo: Repository, reuse: bool = True) -> tuple[Path, dict, float]:
    """Synthesise the cell's capture into ``out/captures/<capture>`` (or reuse a complete one).

    Returns:
        (capture folder, subject info, synthesis seconds; 0 when reused).
    """
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import subject_with_own_chain, synthesize

    folder = out / "captures" / cell.capture_name
    subject = subject_with_own_chain(repo.model(cell.subject).double(), JOINT_OFFSET_STD, seed=cell.subject)
    t0 = time.perf_counter()
    if not (reuse and _capture_ok(folder, cell, subject.name)):
        rig = ring_rig(cell.cameras, size=tuple(cell.size), **RIG)
        motion = get_motion(cell.motion, cell.frames, cell.effective_fps)
        synthesize(folder, subject, motion, rig, seed=cell.seed, noise=_noise(cell), write_masks=False)
        t = time.perf_counter() - t0
    else:
        t = 0.0
    info = json.loads((folder / "subject.json").read_text())
    return folder, info, t


def run_cell(cell: Cell, out: Path, repo: Repository, config: Optional[str | Path] = None,
             overrides: Sequence[str] = (), reuse_captures: bool = True) -> dict[str, Any]:
    """Synthesise, track and evaluate one cell; a JSON-able record (``status`` ok or failed)."""
    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline

    rec: dict[str, Any] = {
        "cell": cell.name, "split": cell.split, "subject": cell.subject, "motion": cell.motion,
        "cameras": cell.cameras, "noise": cell.noise, "noise_preset": NOISE_PRESETS[cell.noise],
        "joints": cell.joints, "frames": cell.frames, "fps": cell.effective_fps, "size": list(cell.size),
        "seed": cell.seed, "joint_offset_std_m": JOINT_OFFSET_STD, "excluded_models": [cell.subject],
        "status": "failed",
    }
    t_all = time.perf_counter()
    try:
        cap, info, t_synth = make_capture(cell, out, repo, reuse=reuse_captures)
        rec.update(capture=str(cap), subject_name=info["model"], subject_sex=info["sex"],
                   subject_stature_m=info["stature_m"], subject_volume_m3=info["volume_m3"],
                   clothing_m=info["clothing_m"])
        ov = [*BASE_OVERRIDES, *overrides]
        if cell.joints == "hard":
            ov.append("track.terms.hard_joints=true")
        cfg = load_config(config, ov)
        rec["config"] = str(config) if config else None
        rec["overrides"] = ov
        sub, kept = repository_without(repo, [cell.subject])
        t0 = time.perf_counter()
        res = Pipeline(cfg, repository=sub, progress=False).run(
            cap, out / "runs" / cell.name, overwrite=True, truth=cap / "ground_truth.csv")
        t_pipe = time.perf_counter() - t0
        ev = res.report["evaluation"]
        sel = res.report["model"]
        orig = int(kept[int(sel["selected"])])
        rec.update(
            status="ok",
            selected_model=orig, selected_stature_m=sel.get("stature"), selected_volume_m3=sel.get("volume"),
            selected_sex=sel.get("sex"), hull_stature_m=sel.get("hull_stature"),
            hull_volume_corrected_m3=sel.get("hull_volume_corrected"),
            selection_candidates=[int(kept[i]) for i in sel.get("candidates", [])],
            mean_joint_error_mm=ev["mean_joint_error_mm"],
            per_joint_mm={j: v["mean_mm"] for j, v in ev["per_joint"].items()},
            knee_flexion_error_deg=ev.get("knee_flexion_error_deg"),
            knee_adduction_error_deg=ev.get("knee_adduction_error_deg"),
            **{k: ev.get(k) for k in OFFSET_KEYS},
            frames_evaluated=ev["frames_evaluated"],
            heading_error_deg=(ev.get("heading") or {}).get("heading_error_deg"),
            flipped_frames=(ev.get("heading") or {}).get("flipped_frames"),
            swapped_frames=(ev.get("heading") or {}).get("swapped_frames"),
            start=res.report.get("start"),
            flagged_frames=len({f["frame"] for f in res.report.get("frame_flags", [])}),
            flag_checks=sorted({f["check"] for f in res.report.get("frame_flags", [])}),
            frames_tracked=int(np.asarray(res.valid).sum()),
            warnings=len(res.report.get("warnings", [])),
            runtime_s={"synthesis": t_synth, "pipeline": t_pipe,
                       **{k: float(v) for k, v in res.report["timings_s"].items()}},
            run=str(out / "runs" / cell.name),
        )
        if orig == cell.subject:  # repository_without guarantees this cannot happen
            raise RuntimeError(f"cell {cell.name}: the subject's own model {orig} was selected")
    except Exception as e:  # one failed cell must not end the grid; the record says why
        rec["error"] = f"{type(e).__name__}: {e}"
        rec["traceback"] = traceback.format_exc(limit=6)
    rec["runtime_s"] = {**rec.get("runtime_s", {}), "cell": time.perf_counter() - t_all}
    return rec


def run_grid(cells: Sequence[Cell], out: str | Path, config: Optional[str | Path] = None,
             overrides: Sequence[str] = (), reuse_captures: bool = True, progress: bool = True,
             repository: Optional[Repository] = None) -> list[dict[str, Any]]:
    """Run every cell; write ``out/accuracy.json`` after each and ``out/accuracy.md`` at the end.

    Args:
        cells: from :func:`grid_cells` or :func:`quick_cells`.
        out: output folder (``captures/``, ``runs/``, ``accuracy.json``, ``accuracy.md``).
        config: pipeline YAML (default: the package's ``configs/demo.yaml``).
        overrides: extra ``key=value`` pipeline overrides (after :data:`BASE_OVERRIDES`).
        reuse_captures: keep a capture already synthesised with the same parameters.
        progress: a tqdm bar over cells.
        repository: the full repository (default: the shipped one).

    Returns:
        the records (one per cell, in order).
    """
    from torchmocap.utils import torch_threads

    with torch_threads(1):  # thread oversubscription makes rendering ~20x slower on small hosts
        return _run_grid(cells, Path(out), config, overrides, reuse_captures, progress, repository)


def _run_grid(cells, out: Path, config, overrides, reuse_captures, progress, repository) -> list[dict[str, Any]]:
    from tqdm.auto import tqdm

    from torchmocap.body import load_repository

    out.mkdir(parents=True, exist_ok=True)
    if config is None:
        p = ROOT / "torchmocap" / "configs" / "demo.yaml"
        config = p if p.is_file() else None
    repo = repository if repository is not None else load_repository()
    records: list[dict[str, Any]] = []
    bar = tqdm(cells, desc="accuracy grid", unit="cell", disable=not progress, file=sys.stderr,
               dynamic_ncols=True)
    for cell in bar:
        bar.set_postfix_str(cell.name)
        rec = run_cell(cell, out, repo, config, overrides, reuse_captures)
        records.append(rec)
        _write_json(out / "accuracy.json", records)
        msg = (f"{cell.name}: {rec['mean_joint_error_mm']:.1f} mm, knee flex "
               f"{_pm(rec.get('knee_flexion_error_deg'))}, add {_pm(rec.get('knee_adduction_error_deg'))}, "
               f"{rec['runtime_s']['cell']:.0f} s" if rec["status"] == "ok"
               else f"{cell.name}: FAILED {rec['error']}")
        tqdm.write(msg, file=sys.stderr)
    bar.close()
    (out / "accuracy.md").write_text(markdown(records, config=config, overrides=overrides))
    return records


# --------------------------------------------------------------------------- reporting
def _finite(x) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _write_json(path: Path, records: list[dict]) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_finite(records), indent=1))
    tmp.replace(path)


OFFSET_KEYS = ("knee_flexion_offset_deg", "knee_flexion_error_offset_removed_deg",
               "knee_adduction_offset_deg", "knee_adduction_error_offset_removed_deg")
"""Each knee's constant angle offset and the error without it (:func:`torchmocap.analysis.evaluate.evaluate_arrays`)."""


def _pm(d: Optional[dict], fmt: str = "{:.1f}") -> str:
    if not d or d.get("mean") is None:
        return "–"
    return f"{fmt.format(d['mean'])} ± {fmt.format(d['sd'])}"


def aggregate(records: Sequence[dict]) -> list[dict[str, Any]]:
    """Pooled rows per split x cameras x noise x joints over the successful cells.

    The joint-centre error is the frame-weighted mean of the cells' means (each cell's mean is
    over its evaluated frames and all joints). Knee errors pool the cells' mean ± SD exactly,
    with n = 2 knees x evaluated frames per cell (angles are NaN exactly on untracked frames);
    so do the errors with each knee's offset removed. The offsets (one per knee) are the mean
    over the cells' knees.
    """
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["split"], r["cameras"], r["noise"], r["joints"]), []).append(r)
    rows = []
    for (split, cams, noise, joints), rs in sorted(groups.items()):
        ok = [r for r in rs if r["status"] == "ok" and r.get("frames_evaluated")]
        row: dict[str, Any] = {"split": split, "cameras": cams, "noise": noise, "joints": joints,
                               "cells": len(rs), "failed": len(rs) - len(ok)}
        if ok:
            n = np.array([r["frames_evaluated"] for r in ok], dtype=float)
            je = np.array([r["mean_joint_error_mm"] for r in ok], dtype=float)
            row["mean_joint_error_mm"] = float((n * je).sum() / n.sum())
            row["frames_tracked"] = int(sum(r["frames_tracked"] for r in ok))
            row["frames"] = int(sum(r["frames"] for r in rs))
            row["flipped_frames"] = int(sum(r.get("flipped_frames") or 0 for r in ok))
            row["swapped_frames"] = int(sum(r.get("swapped_frames") or 0 for r in ok))
            row["flagged_frames"] = int(sum(r.get("flagged_frames") or 0 for r in ok))
            for key in ("knee_flexion_offset_deg", "knee_adduction_offset_deg"):
                v = [r[key] for r in ok if r.get(key) is not None]
                if v:
                    row[key] = float(np.mean(v))
            for key in ("knee_flexion_error_deg", "knee_adduction_error_deg",
                        "knee_flexion_error_offset_removed_deg", "knee_adduction_error_offset_removed_deg"):
                st = [(2 * r["frames_evaluated"], r[key]["mean"], r[key]["sd"]) for r in ok if r.get(key)]
                if st:
                    k = np.array([s[0] for s in st], float)
                    m = np.array([s[1] for s in st], float)
                    sd = np.array([s[2] for s in st], float)
                    M = (k * m).sum() / k.sum()
                    var = (k * (sd ** 2 + (m - M) ** 2)).sum() / k.sum()
                    row[key] = {"mean": float(M), "sd": float(math.sqrt(var))}
        rows.append(row)
    return rows


def markdown(records: Sequence[dict], config=None, overrides: Sequence[str] = ()) -> str:
    """The Markdown report: protocol, split, per-cell rows, aggregate rows, the paper's row."""
    def num(v, fmt="{:.1f}"):
        return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)

    first = records[0] if records else {}
    grid_motions = {r.get("motion") for r in records}
    L = ["# Accuracy benchmark (synthetic)", "",
         "Every row is the whole pipeline (background subtraction of rendered colour frames -> visual hull -> "
         "model selection -> soft-joint articulated ICP -> joint centres and angles) compared with the "
         "known truth of a synthetic capture.", "",
         "**What the subject is, honestly.** Each subject is a repository body model given its own kinematic "
         f"chain: its 14 joint centres are displaced by N(0, ({JOINT_OFFSET_STD * 1000:.0f} mm)²) per axis "
         "(`torchmocap.synthetic.synth.subject_with_own_chain`) and its anatomical frames rebuilt from them; in noisy "
         "cells it also wears 5 mm of loose clothing. The pipeline selects from the repository *without* the "
         "subject's source model, so the tracked model is always a different body with a different chain. "
         "Still, that body comes from the same shape space (anny), mesh topology and skinning as the "
         "subject, the motions are procedural, the images are rendered with the project's own renderer and "
         "the truth angles use the same anatomical-frame rules as the tracker. These numbers are therefore "
         "an optimistic bound for real people, not a validation: the paper's numbers are real subjects "
         "against a marker-based system.", "",
         "## Split (fixed before any tuning)", "",
         "| part | subjects (repository index: description) | motions |", "|---|---|---|",
         f"| tuning | {'; '.join(f'{k}: {v}' for k, v in TUNING_SUBJECTS.items())} | {', '.join(TUNING_MOTIONS)} |",
         f"| held-out | {'; '.join(f'{k}: {v}' for k, v in HELDOUT_SUBJECTS.items())} | {', '.join(HELDOUT_MOTIONS)} |",
         "", "Held-out subjects and motions are never run while choosing parameters; their rows say how the "
         "tracker does on the next subject.", "",
         "## Settings", "",
         f"- frames per cell: {first.get('frames', '–')}, image size: "
         f"{'x'.join(map(str, first.get('size', []))) or '–'}, fps: frames / motion span "
         f"({', '.join(f'{k} {v} s' for k, v in MOTION_SPAN_S.items() if k in grid_motions)}) unless set",
         f"- cameras: ring of radius {RIG['radius']} m at {RIG['height']} m, looking at {RIG['target_height']} m",
         "- noise: clean = none; noisy = preset `mild` (sensor σ 2 grey levels, calibration 0.1° / 2 mm / 0.2 % "
         "focal, 5 mm clothing, floor shadow 0.3); clothed = `mild` with 25 mm of loose clothing, for the turns "
         f"in place only ({', '.join(CLOTHED_MOTIONS)})",
         f"- pipeline config: `{Path(config).name if config else 'defaults'}` + "
         f"`{' '.join([*BASE_OVERRIDES, *overrides])}`; hard-joint rows add `track.terms.hard_joints=true`",
         "- seeds: the scene and noise seed is crc32(subject/motion); the chain seed is the subject index", "",
         "## Aggregates (pooled over cells)", "",
         "| split | cameras | noise | joints | cells | joint error (mm) | knee flexion (°) | "
         "knee ab/adduction (°) | frames tracked | flipped / swapped | flagged |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for a in aggregate(records):
        fail = f" ({a['failed']} failed)" if a["failed"] else ""
        L.append(f"| {a['split']} | {a['cameras']} | {a['noise']} | {a['joints']} | {a['cells']}{fail} | "
                 f"{num(a.get('mean_joint_error_mm'))} | {_pm(a.get('knee_flexion_error_deg'))} | "
                 f"{_pm(a.get('knee_adduction_error_deg'))} | "
                 f"{a.get('frames_tracked', 0)}/{a.get('frames', 0)} | "
                 f"{a.get('flipped_frames', 0)} / {a.get('swapped_frames', 0)} | {a.get('flagged_frames', 0)} |")
    L.append(f"| seed paper (real subjects vs markers) | 8 (4 suffice) | real | soft | – | "
             f"≈{PAPER['joint_error_mm']:.0f} | "
             f"{PAPER['knee_flexion_deg'][0]} ± {PAPER['knee_flexion_deg'][1]} | "
             f"{PAPER['knee_adduction_deg'][0]} ± {PAPER['knee_adduction_deg'][1]} | – | – | – |")
    L += ["", "*flipped*: frames whose tracked pelvis heading is more than 90° from the truth's (tracked facing "
          "away); *swapped*: frames where most left/right joint pairs lie nearer the truth's other side; "
          "*flagged*: frames with a `frame_flags` record in the run's report.json."]
    L += ["", "### Knee angles: each knee's constant offset, and the error without it", "",
          "A constant offset per knee is what a different anatomical axis gives: the subject's thigh and "
          "shank axes run through its own (displaced) hip, knee and ankle centres, the tracked model's "
          "through the model's. The error left without it is the shape of the curve (degrees).", "",
          "| split | cameras | noise | joints | flexion offset | flexion without it | "
          "ab/adduction offset | ab/adduction without it |", "|---|---|---|---|---|---|---|---|"]
    for a in aggregate(records):
        L.append(f"| {a['split']} | {a['cameras']} | {a['noise']} | {a['joints']} | "
                 f"{num(a.get('knee_flexion_offset_deg'))} | {_pm(a.get('knee_flexion_error_offset_removed_deg'))} | "
                 f"{num(a.get('knee_adduction_offset_deg'))} | {_pm(a.get('knee_adduction_error_offset_removed_deg'))} |")
    L += ["", "## Cells", "",
          "| split | subject | motion | cameras | noise | joints | joint error (mm) | knee flexion (°) | "
          "knee ab/adduction (°) | tracked | heading error max (°) | start margin | model used | time (s) |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        subj = f"{r['subject']} ({r.get('subject_sex', '?')[:1]}, {num(r.get('subject_stature_m'), '{:.2f}')} m)"
        if r["status"] != "ok":
            L.append(f"| {r['split']} | {subj} | {r['motion']} | {r['cameras']} | {r['noise']} | {r['joints']} | "
                     f"failed: {r.get('error', '?')[:80].replace('|', '/')} | | | | | | | "
                     f"{num(r['runtime_s'].get('cell'), '{:.0f}')} |")
            continue
        L.append(f"| {r['split']} | {subj} | {r['motion']} | {r['cameras']} | {r['noise']} | {r['joints']} | "
                 f"{num(r['mean_joint_error_mm'])} | {_pm(r.get('knee_flexion_error_deg'))} | "
                 f"{_pm(r.get('knee_adduction_error_deg'))} | {r['frames_tracked']}/{r['frames']} | "
                 f"{num((r.get('heading_error_deg') or {}).get('max'), '{:.0f}')} | "
                 f"{num((r.get('start') or {}).get('margin'), '{:.2f}')} | "
                 f"{r['selected_model']} ({num(r.get('selected_stature_m'), '{:.2f}')} m) | "
                 f"{num(r['runtime_s'].get('cell'), '{:.0f}')} |")
    ok = [r for r in records if r["status"] == "ok"]
    if ok:
        L += ["", "## Per-joint error (mm), mean over the cells of each split", "",
              "| joint | " + " | ".join(sorted({r['split'] for r in ok})) + " |",
              "|---|" + "---|" * len({r['split'] for r in ok})]
        for j in names.JOINTS:
            vals = []
            for s in sorted({r["split"] for r in ok}):
                v = [r["per_joint_mm"].get(j) for r in ok if r["split"] == s]
                v = [x for x in v if x is not None and math.isfinite(x)]
                vals.append(num(float(np.mean(v))) if v else "–")
            L.append(f"| {j} | " + " | ".join(vals) + " |")
        t = sum(r["runtime_s"].get("cell", 0.0) for r in records)
        L += ["", f"Total time: {t:.0f} s over {len(records)} cells "
                  f"(synthesis {sum(r['runtime_s'].get('synthesis', 0.0) for r in ok):.0f} s, "
                  f"pipeline {sum(r['runtime_s'].get('pipeline', 0.0) for r in ok):.0f} s)."]
    return "\n".join(L) + "\n"


# --------------------------------------------------------------------------- command line
def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT like 640x480, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"width and height must be positive, got {text!r}")
    return w, h


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help=f"smoke test: 1 tuning subject x gait x 8 cameras, clean, {QUICK_FRAMES} frames, "
                         f"{QUICK_SIZE[0]}x{QUICK_SIZE[1]}")
    ap.add_argument("--split", default="tuning", choices=("tuning", "heldout", "all"),
                    help="part of the grid (default tuning; run heldout only on a frozen tracker)")
    ap.add_argument("--frames", type=int, default=None, help=f"frames per cell (default {DEFAULT_FRAMES})")
    ap.add_argument("--size", type=_size, default=None,
                    help=f"image size WxH (default {DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]})")
    ap.add_argument("--fps", type=float, default=None,
                    help="frames per second (default: frames / the motion's span, so a cell covers the motion)")
    ap.add_argument("--cameras", type=int, nargs="+", default=list(CAMERAS), help="camera counts (default 4 8)")
    ap.add_argument("--noise", nargs="+", default=list(NOISES), choices=NOISES, help="noise levels")
    ap.add_argument("--no-hard", action="store_true", help="skip the hard-joint rows")
    ap.add_argument("--config", default=None, help="pipeline YAML (default: the package's configs/demo.yaml)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="pipeline override (repeatable), e.g. --set track.terms.w_joint=5")
    ap.add_argument("--subjects", type=int, nargs="+", default=None,
                    help="only these subjects of the split (repository indices)")
    ap.add_argument("--motions", nargs="+", default=None, help="only these motions of the split")
    ap.add_argument("--dry-run", action="store_true", help="list the cells and exit")
    ap.add_argument("--resynth", action="store_true", help="re-render captures even when a matching one exists")
    ap.add_argument("--out", default="runs/benchmark", help="output folder (default runs/benchmark)")
    args = ap.parse_args(argv)
    if args.quick:
        cells = quick_cells()
        if args.frames or args.size or args.fps:
            cells = [dataclasses.replace(c, frames=args.frames or c.frames, size=args.size or c.size,
                                         fps=args.fps) for c in cells]
    else:
        if args.frames is not None and args.frames < 2:
            ap.error(f"--frames: expected at least 2, got {args.frames}")
        cells = grid_cells(args.split, args.frames or DEFAULT_FRAMES, args.size or DEFAULT_SIZE, args.fps,
                           args.cameras, args.noise, hard_joints=not args.no_hard)
        if args.subjects is not None:
            cells = [c for c in cells if c.subject in args.subjects]
        if args.motions is not None:
            cells = [c for c in cells if c.motion in args.motions]
        if not cells:
            ap.error(f"--subjects/--motions select no cell of split {args.split!r}")
    if args.dry_run:
        for c in cells:
            print(c.name)
        return 0
    print(f"accuracy benchmark: {len(cells)} cells -> {args.out}", file=sys.stderr)
    t0 = time.perf_counter()
    records = run_grid(cells, args.out, config=args.config, overrides=args.overrides,
                       reuse_captures=not args.resynth)
    for a in aggregate(records):
        print(f"{a['split']:8s} {a['cameras']} cams {a['noise']:6s} {a['joints']:5s}: "
              f"{a.get('mean_joint_error_mm', float('nan')):6.1f} mm, "
              f"knee flex {_pm(a.get('knee_flexion_error_deg'))}°, "
              f"add {_pm(a.get('knee_adduction_error_deg'))}°  ({a['cells'] - a['failed']}/{a['cells']} cells ok)")
    print(f"wrote {Path(args.out) / 'accuracy.md'} and accuracy.json in {time.perf_counter() - t0:.0f} s")
    return 0 if all(r["status"] == "ok" for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
