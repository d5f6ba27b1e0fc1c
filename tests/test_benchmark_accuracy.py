"""scripts/benchmark_accuracy.py: the fixed split, the repository subset, the pooling, one tiny cell."""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "benchmark_accuracy.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("benchmark_accuracy", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def repo():
    from torchmocap.body import load_repository

    return load_repository()


class TestSplit:
    def test_heldout_is_disjoint_from_tuning(self, bench):
        assert not set(bench.TUNING_SUBJECTS) & set(bench.HELDOUT_SUBJECTS)
        assert not set(bench.TUNING_MOTIONS) & set(bench.HELDOUT_MOTIONS)
        tuning = bench.grid_cells("tuning")
        held = bench.grid_cells("heldout")
        assert {c.subject for c in tuning} == set(bench.TUNING_SUBJECTS)
        assert {c.subject for c in held} == set(bench.HELDOUT_SUBJECTS)
        assert {c.motion for c in held} == set(bench.HELDOUT_MOTIONS)
        assert [c.name for c in bench.grid_cells("all")] == [c.name for c in tuning + held]
        assert len({c.name for c in tuning + held}) == len(tuning) + len(held)

    def test_each_split_has_both_sexes_and_different_statures(self, bench, repo):
        for subjects in (bench.TUNING_SUBJECTS, bench.HELDOUT_SUBJECTS):
            idx = list(subjects)
            assert set(repo.sex[idx]) == {"female", "male"}
            assert np.ptp(repo.stature[idx]) > 0.1

    def test_grid_shape(self, bench):
        cells = bench.grid_cells("tuning", cameras=(4, 8), noises=("clean", "noisy"))
        soft = [c for c in cells if c.joints == "soft"]
        hard = [c for c in cells if c.joints == "hard"]
        n = len(bench.TUNING_SUBJECTS) * len(bench.TUNING_MOTIONS)
        assert len(soft) == n * 2 * 2
        assert len(hard) == n and all((c.cameras, c.noise) == (8, "clean") for c in hard)
        # a hard row shares its soft twin's capture
        assert {c.capture_name for c in hard} <= {c.capture_name for c in soft}

    def test_clothed_cells_are_the_turns_in_place(self, bench):
        held = bench.grid_cells("heldout")
        clothed = [c for c in held if c.noise == "clothed"]
        assert {c.motion for c in clothed} == set(bench.CLOTHED_MOTIONS) <= set(bench.HELDOUT_MOTIONS)
        assert len(clothed) == len(bench.HELDOUT_SUBJECTS) * len(bench.CLOTHED_MOTIONS) * len(bench.CAMERAS)
        assert not [c for c in bench.grid_cells("tuning") if c.noise == "clothed"]
        # the clothed preset differs from mild by its clothing alone
        from torchmocap.synthetic.synth import NoiseOptions

        mild, clothed_noise = NoiseOptions.parse("mild"), NoiseOptions.parse(bench.NOISE_PRESETS["clothed"])
        assert clothed_noise.clothing_m == 0.025 and mild.clothing_m == 0.005
        assert dataclasses.replace(clothed_noise, clothing_m=mild.clothing_m) == mild

    def test_bad_split_raises(self, bench):
        with pytest.raises(ValueError, match="split"):
            bench.grid_cells("test")


class TestRepositoryWithout:
    def test_slices_every_model_array(self, bench, repo):
        sub, kept = bench.repository_without(repo, [5, 57])
        assert len(sub) == len(repo) - 2 and len(kept) == len(sub)
        assert 5 not in kept and 57 not in kept
        for k in (0, 5, 56, len(sub) - 1):
            i = kept[k]
            np.testing.assert_array_equal(sub.vertices(k), repo.vertices(i))
            np.testing.assert_array_equal(sub.joints[k], repo.joints[i])
            np.testing.assert_array_equal(sub.rest_frames[k], repo.rest_frames[i])
            assert sub.stature[k] == repo.stature[i] and sub.volume[k] == repo.volume[i]
            assert sub.sex[k] == repo.sex[i]
        np.testing.assert_array_equal(sub.faces, repo.faces)

    def test_excluded_model_is_never_selected(self, bench, repo):
        i = 57
        sub, kept = bench.repository_without(repo, [i])
        # the full repository picks model i for its own stature and volume; the subset cannot
        assert repo.select(float(repo.stature[i]), float(repo.volume[i]))[0][0] == i
        ids, _ = sub.select(float(repo.stature[i]), float(repo.volume[i]), k=5)
        assert i not in kept[ids]


class TestAggregate:
    def test_pooled_mean_sd_match_the_concatenated_samples(self, bench):
        rng = np.random.default_rng(0)
        recs, flex, rest = [], [], []
        for T, loc, off in ((10, 2.0, 1.5), (25, 5.0, 4.0)):
            e = np.abs(rng.normal(loc, 1.0, 2 * T))  # both knees x T frames
            r = np.abs(rng.normal(0.5 * loc, 1.0, 2 * T))
            flex.append(e)
            rest.append(r)
            recs.append({"split": "tuning", "cameras": 8, "noise": "clean", "joints": "soft", "status": "ok",
                         "frames": T, "frames_evaluated": T, "frames_tracked": T,
                         "mean_joint_error_mm": float(loc * 10),
                         "knee_flexion_error_deg": {"mean": float(e.mean()), "sd": float(e.std())},
                         "knee_flexion_offset_deg": off,
                         "knee_flexion_error_offset_removed_deg": {"mean": float(r.mean()), "sd": float(r.std())}})
        recs.append({"split": "tuning", "cameras": 8, "noise": "clean", "joints": "soft", "status": "failed",
                     "frames": 5})
        (row,) = bench.aggregate(recs)
        allf = np.concatenate(flex)
        assert row["cells"] == 3 and row["failed"] == 1
        assert row["knee_flexion_error_deg"]["mean"] == pytest.approx(allf.mean(), rel=1e-12)
        assert row["knee_flexion_error_deg"]["sd"] == pytest.approx(allf.std(), rel=1e-12)
        assert row["mean_joint_error_mm"] == pytest.approx((10 * 20 + 25 * 50) / 35)
        allr = np.concatenate(rest)
        assert row["knee_flexion_error_offset_removed_deg"]["mean"] == pytest.approx(allr.mean(), rel=1e-12)
        assert row["knee_flexion_error_offset_removed_deg"]["sd"] == pytest.approx(allr.std(), rel=1e-12)
        assert row["knee_flexion_offset_deg"] == pytest.approx(0.5 * (1.5 + 4.0))  # one per cell's knees
        assert "knee_adduction_error_deg" not in row and "knee_adduction_offset_deg" not in row


@pytest.mark.slow
def test_one_tiny_cell_end_to_end(bench, repo, tmp_path):
    import dataclasses

    (cell,) = bench.quick_cells()
    cell = dataclasses.replace(cell, frames=6, fps=30.0)
    records = bench.run_grid([cell], tmp_path, progress=False, repository=repo)
    (rec,) = records
    assert rec["status"] == "ok", rec.get("traceback")
    on_disk = json.loads((tmp_path / "accuracy.json").read_text())
    assert on_disk[0]["cell"] == cell.name and on_disk[0]["mean_joint_error_mm"] == pytest.approx(
        rec["mean_joint_error_mm"])
    # the tracked body is never the subject's own repository model
    assert rec["selected_model"] != cell.subject and rec["excluded_models"] == [cell.subject]
    assert rec["frames_tracked"] == rec["frames_evaluated"] == 6
    assert set(rec["per_joint_mm"]) == set(__import__("torchmocap.names", fromlist=["JOINTS"]).JOINTS)
    vals = [rec["mean_joint_error_mm"], *rec["per_joint_mm"].values(),
            rec["knee_flexion_error_deg"]["mean"], rec["knee_flexion_error_deg"]["sd"],
            rec["knee_adduction_error_deg"]["mean"], rec["knee_adduction_error_deg"]["sd"]]
    assert all(math.isfinite(v) for v in vals)
    # measured 2026-12-19 (tuning_s057_gait_c8_clean_t6_f30_320x240): 23.3 mm, knee flexion
    # 3.8 +- 3.4 deg; bounded about 12 mm / 4 deg above that (a lost or mirrored track gives 150+ mm)
    assert 5 < rec["mean_joint_error_mm"] < 35
    assert rec["knee_flexion_error_deg"]["mean"] < 8
    # tracked facing the right way, left on the left, in every frame (against the truth's hips)
    assert rec["flipped_frames"] == 0 and rec["swapped_frames"] == 0
    assert rec["heading_error_deg"]["max"] < 20
    assert rec["start"]["decided"] == "fit" and rec["start"]["chosen"]
    # the run used background subtraction of colour frames: the capture has plates, no masks
    cap = Path(rec["capture"])
    assert (cap / "background").is_dir() and not (cap / "silhouettes").exists()
    run_report = json.loads((Path(rec["run"]) / "report.json").read_text())
    assert run_report["silhouette_method"] == "plate"
    md = (tmp_path / "accuracy.md").read_text()
    assert "seed paper" in md and "2.3 ± 1.0" in md and "held-out" in md
    assert f"{rec['mean_joint_error_mm']:.1f}" in md
    # a second run reuses the capture (no synthesis) and gives the same numbers
    again = bench.run_grid([cell], tmp_path, progress=False, repository=repo)[0]
    assert again["runtime_s"]["synthesis"] == 0.0
    assert again["mean_joint_error_mm"] == pytest.approx(rec["mean_joint_error_mm"], abs=1e-6)


@pytest.fixture(scope="module")
def ov(bench):
    """scripts/benchmark_overlays.py (it reuses the ``bench`` module registered by that fixture)."""
    spec = importlib.util.spec_from_file_location("benchmark_overlays", SCRIPT.with_name("benchmark_overlays.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.ba is bench
    return mod


class TestOverlays:
    """scripts/benchmark_overlays.py: one cell per benchmark motion, the crop, the size limit."""

    def test_one_benchmark_cell_per_motion(self, ov, bench):
        cells = ov.overlay_cells(frames=12)
        motions = [c.motion for c in cells]
        assert sorted(motions) == sorted((*bench.TUNING_MOTIONS, *bench.HELDOUT_MOTIONS))
        for c in cells:
            assert (c.cameras, c.noise, c.joints, c.frames) == (8, "clean", "soft", 12)
            # each is a cell of the benchmark grid itself (same name: same capture, seed, protocol)
            grid = bench.grid_cells(c.split, 12, c.size, cameras=(8,), noises=("clean",), hard_joints=False)
            assert c.name in {g.name for g in grid}

    def test_crop_box_holds_the_joints(self, ov):
        jpx = np.array([[100.0, 50.0], [120.0, 200.0], [90.0, 180.0], [np.nan, np.nan]])
        x0, y0, x1, y1 = ov._crop_box(jpx, 300, 240)
        assert 0 <= x0 < 90 and 120 < x1 <= 300 and 0 <= y0 < 50 and 200 < y1 <= 240
        assert ov._crop_box(np.full((3, 2), np.nan), 300, 240) == (0, 0, 300, 240)

    def test_save_png_respects_the_size_limit(self, ov, tmp_path):
        import cv2

        img = np.random.default_rng(0).integers(0, 256, (400, 600, 3), dtype=np.uint8)  # incompressible
        n = ov.save_png(tmp_path / "x.png", img, max_bytes=100_000)
        back = cv2.imread(str(tmp_path / "x.png"))
        assert n == (tmp_path / "x.png").stat().st_size <= 100_000
        assert back.shape[0] < 400 and back.shape[1] / back.shape[0] == pytest.approx(1.5, rel=0.02)
