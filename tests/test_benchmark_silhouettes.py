"""scripts/benchmark_silhouettes.py: the fixed split, the measuring helpers, the walk and its
cameras, and a --quick smoke run (exact masks: IoU 1; background subtraction: in range)."""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchmocap.utils import torch_threads

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "benchmark_silhouettes.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("benchmark_silhouettes", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def repo():
    from torchmocap.body import load_repository

    return load_repository()


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    with torch_threads(1):
        yield


class TestSplit:
    def test_parts_share_no_subject_in_place_motion_or_look_and_rig(self, bench, repo):
        tun, held = bench.split_specs("tuning"), bench.split_specs("heldout")
        assert not {s.subject for s in tun} & {s.subject for s in held}
        assert not {s.motion for s in tun if s.motion != "gait"} & {s.motion for s in held if s.motion != "gait"}
        assert not {(s.look, s.cameras, s.height) for s in tun} & {(s.look, s.cameras, s.height) for s in held}
        both = tun + held
        assert [s.name for s in bench.split_specs("all")] == [s.name for s in both]
        assert len({s.name for s in both}) == len(both)
        assert {s.cameras for s in both} == {4, 6, 8} and {s.height for s in both} == {0.8, 1.5, 2.5}
        for part in (tun, held):
            idx = sorted({s.subject for s in part})
            assert set(repo.sex[idx]) == {"female", "male"}
            st, vol = np.asarray(repo.stature)[idx], np.asarray(repo.volume)[idx]
            assert st.min() < 1.6 and st.max() > 1.8 and vol.max() > 1.5 * vol.min()
            assert any(s.motion == "gait" for s in part) and any(s.motion != "gait" for s in part)
            looks = {s.look for s in part}
            assert {"wall_top", "shadow", "sensor", "clean"} <= looks
            assert any(l.startswith("dark") for l in looks) and any(l.startswith("light") for l in looks)

    def test_looks_build_valid_options(self, bench):
        for s in bench.split_specs("all"):
            a = s.appearance()
            a.validate()
            s.noise().validate()
            if s.look.startswith("light"):
                assert a.light_change_frame == s.frames // 2
            if s.look == "wall_top":
                assert a.top == "wall"


class TestHelpers:
    def test_points_in_hull(self, bench):
        from torchmocap.hull import VoxelGrid

        g = VoxelGrid.from_bounds((0, 0, 0), (1, 1, 1), 0.1)
        occ = torch.zeros(2, *g.shape, dtype=torch.bool)
        occ[0, 2:5, 2:5, 2:5] = True  # [0.2, 0.5)^3 in frame 0 only
        carved = g.with_occupancy(occ)
        p = torch.tensor([[0.3, 0.3, 0.3], [0.6, 0.3, 0.3], [-0.5, 0.3, 0.3], [0.3, 0.3, 1.5]], dtype=torch.float64)
        got = bench.points_in_hull(p.expand(2, -1, -1), carved)
        assert got.tolist() == [[True, False, False, False], [False] * 4]

    def test_winding_number_and_mask_scores(self, bench):
        import trimesh

        m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
        w = bench.winding_number(torch.tensor([[0.0, 0, 0], [0.3, 0.1, 0], [0.9, 0, 0]]),
                                 torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces))
        assert torch.allclose(w, torch.tensor([1.0, 1.0, 0.0]), atol=1e-4)
        exact = np.zeros((1, 2, 10, 10), bool)
        exact[0, :, 2:6, 2:6] = True  # 16 px
        cut = exact.copy()
        cut[0, 1, 2, 2:6] = False  # 4 missed
        cut[0, 1, 8, 8] = True  # 1 extra
        s = bench.mask_scores(cut, exact)
        assert np.allclose(s["iou"], [[1.0, 12 / 17]])
        assert np.allclose(s["missed"], [[0, 4 / 16]]) and np.allclose(s["extra"], [[0, 1 / 16]])

    def test_walk_covers_3_m_inside_every_camera(self, bench, repo):
        tall = bench.spec_subject(bench.Spec("tuning", "clean", 48, "gait", 8, 2.5, frames=12), repo)
        mo = bench.walk_motion(tall, 12)
        from torchmocap.synthetic import motions, synth

        grounded = motions.ground(mo, tall)
        poses, _ = synth.pose_sequence(tall, grounded)
        root = grounded.root_translation
        assert abs(float(root[-1, 0] - root[0, 0]) - bench.WALK_DISTANCE_M) < 0.05
        v = tall.pose_lbs(poses)[:, ::25]
        for h in (0.8, 2.5):
            rig = bench.spec_rig(bench.Spec("tuning", "clean", 48, "gait", 8, h, frames=12))
            uv, z = rig.project(v)
            assert bool(rig.in_view(uv, z).all()), h


class TestQuick:
    def test_quick_smoke(self, bench, tmp_path):
        out = tmp_path / "sil"
        # exact masks as silhouettes: the cut equals the truth
        assert bench.main(["--quick", "--out", str(out), "--method", "masks", "--no-run"]) == 0
        (r,) = json.loads((out / "silhouettes.json").read_text())
        assert r["status"] == "ok" and r["silhouette_method"] == "masks" and "e2e_status" not in r
        assert r["mask_iou_mean"] == 1.0 and r["mask_iou_min"] == 1.0
        assert r["mask_missed_pct"] == 0.0 and r["mask_extra_pct"] == 0.0
        _check_record(r)
        assert r["volume_cut_frames"] == 0 and r["out_of_view_max"] == 0.0
        assert r["hull_volume_error_pct_min"] > 0  # a visual hull of exact masks holds the body, and more
        assert abs(r["hull_stature_error_cm_mean"]) < 3.0
        assert r["appearance"]["light_change_frame"] == bench.QUICK_FRAMES // 2
        # background subtraction of the same capture (reused, not re-rendered), with the reference
        assert bench.main(["--quick", "--out", str(out), "--no-run", "--reference"]) == 0
        (p,) = json.loads((out / "silhouettes.json").read_text())
        assert p["status"] == "ok" and p["silhouette_method"] == "plate"
        assert p["runtime_s"]["synthesis"] == 0.0
        _check_record(p)
        assert 0.5 < p["mask_iou_mean"] <= 1.0
        assert p["exact"] == {k: r[k] for k in bench.REFERENCE_KEYS}  # the reference is the masks run
        md = (out / "silhouettes.md").read_text()
        assert "## quick" in md and "not run" in md and p["capture"] in md


def _check_record(r: dict) -> None:
    T = r["frames"]
    assert r["frames_measured"] == T == len(r["joints_inside_per_frame"]) == len(r["mask_iou_per_frame"])
    for key in ("mask_iou", "joints_inside", "segments_inside", "joints_inside_of_in_mesh",
                "segments_inside_of_in_mesh"):
        lo, mean = r[f"{key}_min"], r[f"{key}_mean"]
        assert 0.0 <= lo <= mean + 1e-12 <= 1.0 + 1e-12, key
    assert math.isclose(np.mean(r["joints_inside_per_frame"]), r["joints_inside_mean"], abs_tol=1e-12)
    assert math.isclose(np.mean(r["mask_iou_per_frame"]), r["mask_iou_mean"], abs_tol=1e-12)
    assert r["mask_iou_min"] == pytest.approx(min(r["mask_iou_per_camera"].values()), abs=1.0) and \
        r["mask_iou_min"] <= min(r["mask_iou_per_camera"].values()) + 1e-12
    assert set(r["mask_iou_per_camera"]) == {f"cam{c + 1:02d}" for c in range(r["cameras"])}
    assert 0.0 <= r["joints_in_mesh_mean"] <= 1.0
    assert r["hull_volume_error_pct_min"] <= r["hull_volume_error_pct_mean"] <= r["hull_volume_error_pct_max"]
    assert r["posed_volume_l_mean"] == pytest.approx(r["rest_volume_l"], rel=0.1)
    assert r["mesh_top_m_mean"] == pytest.approx(r["subject_stature_m"], rel=0.1)
    assert 0 <= r["volume_cut_frames"] <= T and 0.0 <= r["volume_cut_vertex_frac_max"] <= 1.0
    assert r["torso_lost_frames"] <= T and r["empty_hull_frames"] <= T


@pytest.mark.slow
def test_quick_end_to_end_run(bench, tmp_path):
    """The end-to-end Pipeline.run of the quick capture (3 frames; about 40 s here)."""
    out = tmp_path / "e2e"
    assert bench.main(["--quick", "--frames", "3", "--out", str(out)]) == 0
    (r,) = json.loads((out / "silhouettes.json").read_text())
    assert r["status"] == "ok" and r["e2e_status"] == "ok", r.get("e2e_error")
    assert r["frames_evaluated"] == 3 and 0 <= r["frames_tracked"] <= 3
    assert math.isfinite(r["mean_joint_error_mm"]) and r["mean_joint_error_mm"] > 0
    assert r["selected_model"] != r["subject"]  # tracked with the repository without the subject
    report = json.loads((out / "runs" / r["capture"] / "report.json").read_text())
    assert report["silhouette_method"] == "plate"
    assert f"{r['mean_joint_error_mm']:.1f}" in (out / "silhouettes.md").read_text()
