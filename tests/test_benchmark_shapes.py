"""scripts/benchmark_shapes.py: the off-grid subjects are fixed, split before tuning with both sexes
in each half, span the statures and BMIs the shape issue asks for, and are not repository bodies;
the cells cover both camera counts, several camera heights, clothing, turns in place and a deep
squat or lunge, with at least 48 frames. The tables aggregate records as stated. Rendering a cell
needs the anny extra (skipped without it)."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))

import benchmark_shapes as BS  # noqa: E402


def test_subjects_fixed_and_split():
    subs = json.loads(BS.SUBJECTS_FILE.read_text())
    assert len(subs) == 8
    for split, ids in BS.SPLITS.items():
        assert {subs[k]["split"] for k in ids} == {split}
        assert {subs[k]["sex"] for k in ids} == {"male", "female"}
    assert set(BS.SPLITS["tuning"]).isdisjoint(BS.SPLITS["heldout"])
    st = [s["stature"] for s in subs]
    bmi = [s["bmi"] for s in subs]
    assert 1.50 <= min(st) < 1.56 and 1.90 < max(st) <= 1.95
    assert 18 <= min(bmi) < 20 and 30 < max(bmi) <= 35
    # continuous phenotypes and local changes: off the repository's grid
    from torchmocap.body import load_repository

    repo = load_repository()
    names = list(repo.phenotype_names)
    for s in subs:
        p = np.array([s["params"][n] for n in names])
        assert np.abs(repo.phenotype - p).sum(1).min() > 0.05
        assert sum(abs(v) > 0.05 for k, v in s["params"].items() if k not in names) >= 20


def test_cells_cover_the_issue():
    cells = BS.cells("all")
    assert len(cells) == 16 and len({c["name"] for c in cells}) == 16
    assert {c["cameras"] for c in cells} == {4, 8}
    assert {c["height"] for c in cells} == {1.0, 1.6, 2.2}
    assert {"turn", "squat", "lunge"} <= {c["motion"] for c in cells}
    assert {c["noise"] for c in cells} == {"clean", "clothed"}
    assert BS.FRAMES >= 48
    for split in ("tuning", "heldout"):
        sub = BS.cells(split)
        assert {c["split"] for c in sub} == {split} and len(sub) == 8


def test_table_aggregates():
    def rec(name, fit, err, st):
        ang = {f"{s}_{j}": {"flexion": 2.0, "adduction": 1.0, "rotation": 3.0}
               for s in ("left", "right") for j in ("hip", "knee", "ankle")}
        return dict(name=name, split="tuning", cameras=8, noise="clean", fit=fit, status="ok", joint_error_mm=err,
                    angles_mae_deg=ang, stature_error_mm=st, hip_width_error_mm=-st, volume_error_pct=1.0,
                    selected="anny_001", selected_sex="male", iou_mean=0.9, flagged_frames=0, seconds=10.0)

    text = BS.table([rec("a", "shape", 10.0, 4.0), rec("b", "shape", 20.0, -8.0), rec("a", "none", 30.0, 1.0)])
    row = next(line for line in text.splitlines() if line.startswith("| tuning | 8 | none | shape |"))
    assert "| 2 | 15.0 mm |" in row and "| 6 (8) mm |" in row and "| 2.0° | 1.0° | 2.0° | 2.0° |" in row


@pytest.mark.skipif(importlib.util.find_spec("anny") is None, reason="anny is not installed")
def test_a_cell_renders(tmp_path):  # pragma: no cover - needs the anny extra
    from torchmocap.body import build

    cell = BS.cells("tuning")[0]
    cap, truth = BS.make_capture(cell, tmp_path, build.load_anny_body())
    subs = json.loads(BS.SUBJECTS_FILE.read_text())
    assert truth["stature"] == pytest.approx(subs[cell["subject"]]["stature"], abs=1e-6)
    assert (cap / "ground_truth.csv").is_file() and len(list((cap / "images").iterdir())) == cell["cameras"]
