"""``torchmocap compare``: time sync by cross-correlation, resampling, agreement statistics and the
comparison of a fake run folder, built from the real Plug-in Gait C3D with a known time offset,
angle bias and joint-centre offset, against that C3D."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from torchmocap.analysis.compare import (agreement, cli_compare, compare_run, estimate_offset, lag_correlation, load_joint_map,
                                resample)
from torchmocap.errors import TorchmocapError
from torchmocap.io.c3d import read_c3d, write_c3d
from torchmocap.io.csv import write_angles_csv, write_joint_centers_csv

C3D = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mocap" / "pycgm_Movement_trial.c3d"

OFFSET_S = 0.2537  # run time t shows what the reference shows at t + 0.2537 s (off both grids)
RUN_FPS = 60.0
FLEX_BIAS = 2.0  # degrees added to the run's flexion
GAP = slice(40, 45)  # five untracked run frames
JC_SHIFT = np.array([6.0, -8.0, 0.0]) / 1000.0  # a 10 mm joint-centre offset (metres)
ANGLES = {"left_hip": "LHipAngles", "left_knee": "LKneeAngles", "left_ankle": "LAnkleAngles",
          "right_hip": "RHipAngles", "right_knee": "RKneeAngles", "right_ankle": "RAnkleAngles"}
# Plug-in Gait segment points used as joint centres: femur proximal point = hip, femur origin =
# knee, tibia origin = ankle.
CENTRES = {"left_hip": "LFEP", "left_knee": "LFEO", "left_ankle": "LTIO",
           "right_hip": "RFEP", "right_knee": "RFEO", "right_ankle": "RTIO"}


def _signal(t: np.ndarray) -> np.ndarray:
    """A smooth, non-periodic test curve (a chirp under a slow bump)."""
    return np.sin(2 * np.pi * (0.8 * t + 0.35 * t ** 2)) + 0.6 * np.exp(-((t - 1.3) / 0.5) ** 2)


# ---------------------------------------------------------------------------------------------- units


def test_resample_matches_numpy_interp_and_keeps_gaps():
    t = np.arange(10) / 4.0
    y = np.stack([np.sin(t), t ** 2], 1)
    q = np.array([-0.1, 0.0, 0.3, 1.1, 2.25, 2.3])
    got = resample(t, y, q)
    inside = (q >= 0) & (q <= t[-1])
    for c in range(2):
        np.testing.assert_allclose(got[inside, c], np.interp(q[inside], t, y[:, c]), rtol=0, atol=1e-12)
    assert np.isnan(got[~inside]).all()
    y[3] = np.nan  # t = 0.75: the two intervals touching it become gaps, exact hits elsewhere stay
    got = resample(t, y, np.array([0.6, 0.9, 0.5, 1.0]))
    assert np.isnan(got[:2]).all() and np.isfinite(got[2:]).all()


def _lag_scores_loop(a: np.ndarray, b: np.ndarray, need: int) -> dict[int, float]:
    """Reference: at each lag, np.corrcoef per channel over the finite overlap, then the mean."""
    K, Na = a.shape
    Nb = b.shape[1]
    out = {}
    for k in range(-(Na - 1), Nb):
        i0, i1 = max(0, -k), min(Na, Nb - k)
        rs = []
        for c in range(K):
            x, y = a[c, i0:i1], b[c, i0 + k:i1 + k]
            ok = np.isfinite(x) & np.isfinite(y)
            if ok.sum() >= need and x[ok].std() > 0 and y[ok].std() > 0:
                rs.append(np.corrcoef(x[ok], y[ok])[0, 1])
        if rs:
            out[k] = float(np.mean(rs))
    return out


def test_lag_correlation_matches_a_loop_with_gaps():
    rng = np.random.default_rng(1)
    a = np.cumsum(rng.normal(size=(2, 40)), 1)
    b = np.cumsum(rng.normal(size=(2, 55)), 1)
    a[0, 5:9] = np.nan
    b[1, 30:33] = np.nan
    lags, scores = lag_correlation(a, b, need=10)
    ref = _lag_scores_loop(a, b, need=10)
    assert set(lags[np.isfinite(scores)].tolist()) == set(ref)
    for k, v in ref.items():
        assert scores[lags == k][0] == pytest.approx(v, abs=1e-9), k


@pytest.mark.parametrize("true_offset", [0.137, -0.31])
def test_estimate_offset_recovers_a_known_shift_across_frame_rates(true_offset):
    t_ref = np.arange(0, 4.0, 1 / 120.0)
    t_run = np.arange(0.5, 3.0, 1 / 50.0)
    ref = _signal(t_ref)[:, None]
    # different units and a bias must not matter: the score is a correlation
    run = 3.0 * _signal(t_run + true_offset)[:, None] + 7.0
    got = estimate_offset(t_run, run, t_ref, ref)
    assert got["offset_s"] == pytest.approx(true_offset, abs=0.25 / 120.0)
    assert got["correlation"] > 0.99


def test_estimate_offset_raises_on_flat_signals():
    t = np.arange(0, 2, 0.01)
    with pytest.raises(TorchmocapError, match="sync"):
        estimate_offset(t, np.ones((len(t), 1)), t, np.ones((len(t), 1)))


def test_agreement_of_a_shifted_noisy_curve():
    rng = np.random.default_rng(0)
    b = 20 * np.sin(np.linspace(0, 6, 400))
    noise = rng.normal(0, 0.5, 400)
    a = b + 1.5 + noise
    a[10] = np.nan
    ag = agreement(a, b)
    d = (a - b)[np.isfinite(a)]
    assert ag["n"] == 399
    assert ag["bias"] == pytest.approx(d.mean(), abs=1e-12)
    assert ag["sd"] == pytest.approx(np.std(d, ddof=1), abs=1e-12)
    assert ag["rms"] == pytest.approx(np.sqrt(np.mean(d ** 2)), abs=1e-12)
    assert ag["loa_high"] - ag["loa_low"] == pytest.approx(2 * 1.96 * ag["sd"], abs=1e-12)
    ok = np.isfinite(a)
    assert ag["r"] == pytest.approx(np.corrcoef(a[ok], b[ok])[0, 1], abs=1e-12)


def test_joint_map_validation(tmp_path):
    p = tmp_path / "map.yaml"
    p.write_text("angles:\n  left_knee: LKneeAngles\njoint_centers:\n  left_knee: [LKJC, LFEO]\n")
    m = load_joint_map(p)
    assert m["angles"] == {"left_knee": ["LKneeAngles"]}
    assert m["joint_centers"] == {"left_knee": ["LKJC", "LFEO"]}
    p.write_text("angle:\n  left_knee: LKneeAngles\n")
    with pytest.raises(TorchmocapError, match="unknown section.*angle"):
        load_joint_map(p)
    p.write_text("angles:\n  left_kne: LKneeAngles\n")
    with pytest.raises(TorchmocapError, match="left_kne"):
        load_joint_map(p)
    with pytest.raises(TorchmocapError, match="not found"):
        load_joint_map(tmp_path / "absent.yaml")


# ---------------------------------------------------------------------------------------------- real C3D


@pytest.fixture(scope="module")
def fake_run(tmp_path_factory):
    """A 60 fps run folder: the C3D's own angles/segment origins, 0.25 s late, +2° flexion, +10 mm."""
    if not C3D.is_file():
        pytest.skip("../shared/data is absent")
    c = read_c3d(C3D)
    t_ref = np.arange(c["frames"]) / c["rate"]
    t_run = np.arange(0.0, t_ref[-1] - OFFSET_S + 1e-9, 1 / RUN_FPS)
    tq = t_run + OFFSET_S

    def at(y):  # (F, 3) reference samples at the run's times, by numpy
        return np.stack([np.interp(tq, t_ref, y[:, k]) for k in range(3)], 1)

    ang = np.stack([at(c["angles"][lab]) for lab in ANGLES.values()], 1)
    ang[:, :, 0] += FLEX_BIAS
    jc = np.stack([at(c["points"][lab]) for lab in CENTRES.values()], 1) + JC_SHIFT
    ang[GAP], jc[GAP] = np.nan, np.nan  # untracked frames are gaps in a run's CSVs
    run = tmp_path_factory.mktemp("run")
    write_angles_csv(run / "angles.csv", ang, t_run, list(ANGLES))
    write_joint_centers_csv(run / "joint_centers.csv", jc, t_run, list(CENTRES))
    (run / "report.json").write_text(json.dumps({"fps": RUN_FPS}))
    return run


def test_compare_recovers_offset_bias_and_joint_centre_error(fake_run, tmp_path):
    res = compare_run(fake_run, C3D, out=tmp_path / "cmp")
    assert abs(res["sync"]["offset_s"] - OFFSET_S) < 1 / RUN_FPS
    assert set(res["angles"]) == set(ANGLES) and set(res["joint_centers"]) == set(CENTRES)
    for j in ANGLES:
        fl = res["angles"][j]["flexion"]
        assert fl["bias"] == pytest.approx(FLEX_BIAS, abs=0.2), j
        assert fl["rms"] == pytest.approx(FLEX_BIAS, abs=0.2), j
        assert fl["r"] > 0.99, j
        for comp in ("adduction", "rotation"):
            assert abs(res["angles"][j][comp]["bias"]) < 0.2, (j, comp)
    for j in CENTRES:
        e = res["joint_centers"][j]
        assert e["rms_mm"] == pytest.approx(10.0, abs=0.5), j
        np.testing.assert_allclose(e["bias_mm"], JC_SHIFT * 1000, atol=0.5)
    assert res["frames_matched"] >= res["run_frames"] - 1  # the last frame may fall past the end
    assert res["angles"]["left_knee"]["flexion"]["n"] == res["frames_matched"] - 5  # gaps are skipped
    od = tmp_path / "cmp"
    saved = json.loads((od / "compare.json").read_text())
    assert saved["sync"]["offset_s"] == pytest.approx(res["sync"]["offset_s"])
    md = (od / "compare.md").read_text()
    assert "left_knee flexion" in md and "LFEO" in md and "matches reference time" in md
    import matplotlib.image as mpimg

    for j in ANGLES:
        png = od / f"bland_altman_{j}.png"
        assert png.is_file()
        assert mpimg.imread(png).shape[0] > 100


def test_compare_syncs_on_joint_centre_height_and_rigid_alignment_removes_a_shift(fake_run, tmp_path):
    jmap = {"joint_centers": {j: lab for j, lab in CENTRES.items()}}
    res = compare_run(fake_run, C3D, joint_map=jmap, out=tmp_path / "a")
    assert "vertical" in res["sync"]["signal"]
    assert abs(res["sync"]["offset_s"] - OFFSET_S) < 1 / RUN_FPS
    assert res["angles"] == {}
    res = compare_run(fake_run, C3D, joint_map=jmap, out=tmp_path / "b", align_space="rigid")
    for j in CENTRES:
        assert res["joint_centers"][j]["rms_mm"] < 1.0, j


def test_cli_compare_writes_default_folder(fake_run, capsys):
    assert cli_compare(str(fake_run), str(C3D), None, None) == 0
    assert (fake_run / "compare" / "compare.json").is_file()
    assert "time offset" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------- bad input


def test_missing_run_folder(tmp_path, capsys):
    with pytest.raises(TorchmocapError, match="run folder not found"):
        compare_run(tmp_path / "nope", tmp_path / "x.c3d")
    from torchmocap.cli import main

    # the command line's convention for every command: exit 2, one line naming the folder
    assert main(["compare", "--run", str(tmp_path / "nope"), "--reference", str(tmp_path / "x.c3d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("torchmocap compare: error: ") and "nope" in err[0]


def test_mapped_label_missing_from_c3d_is_named(fake_run, tmp_path):
    p = tmp_path / "map.yaml"
    p.write_text("joint_centers:\n  left_knee: LKJC\n")
    with pytest.raises(TorchmocapError, match="LKJC"):
        compare_run(fake_run, C3D, joint_map=p, out=tmp_path / "o")


def test_c3d_without_any_default_label(tmp_path):
    t = np.arange(50) / 50.0
    run = tmp_path / "run"
    run.mkdir()
    write_angles_csv(run / "angles.csv", np.zeros((50, 1, 3)), t, ["left_knee"])
    ref = tmp_path / "other.c3d"
    write_c3d(ref, 100.0, points={"FOO": np.ones((80, 3))}, angles={"BarAngles": np.zeros((80, 3))})
    with pytest.raises(TorchmocapError, match="nothing to compare.*LKneeAngles"):
        compare_run(run, ref)


def test_compare_on_a_written_c3d_without_shared_data(tmp_path):
    """A 100 Hz C3D made here (write_c3d) against a 30 fps run 0.4 s late; a joint missing from
    the C3D is reported as unmatched under the default map, not an error."""
    t_ref = np.arange(300) / 100.0
    flex = 40 * (1 + _signal(t_ref))
    knee = np.stack([0.1 * t_ref, 0.2 + 0 * t_ref, 0.5 + 0.05 * _signal(t_ref)], 1)
    ang = np.stack([flex, 0.3 * flex, -0.1 * flex], 1)
    ref = tmp_path / "ref.c3d"
    write_c3d(ref, 100.0, points={"LFEO": knee}, angles={"LKneeAngles": ang})
    t_run = np.arange(0, 2.5, 1 / 30.0)
    tq = t_run + 0.4
    run_ang = np.stack([np.stack([np.interp(tq, t_ref, ang[:, k]) for k in range(3)], 1)] * 2, 1)
    run_ang[:, 0, 1] -= 1.5  # left knee adduction bias -1.5°
    run_jc = np.stack([np.interp(tq, t_ref, knee[:, k]) for k in range(3)], 1)[:, None]
    run = tmp_path / "run"
    run.mkdir()
    write_angles_csv(run / "angles.csv", run_ang, t_run, ["left_knee", "right_knee"])
    write_joint_centers_csv(run / "joint_centers.csv", run_jc, t_run, ["left_knee"])
    res = compare_run(run, ref)
    assert abs(res["sync"]["offset_s"] - 0.4) < 1 / 30.0
    assert res["unmatched"]["angles"] == ["right_knee"]
    assert res["angles"]["left_knee"]["adduction"]["bias"] == pytest.approx(-1.5, abs=0.1)
    assert res["joint_centers"]["left_knee"]["rms_mm"] < 1.0
    assert (run / "compare" / "bland_altman_left_knee.png").is_file()


def test_sync_joint_must_be_compared_and_align_option_is_checked(fake_run, tmp_path):
    jmap = {"angles": {"left_knee": "LKneeAngles"}, "sync": ["left_elbow"]}
    with pytest.raises(TorchmocapError, match="sync joint 'left_elbow'"):
        compare_run(fake_run, C3D, joint_map=jmap, out=tmp_path / "o")
    with pytest.raises(TorchmocapError, match="align_space"):
        compare_run(fake_run, C3D, out=tmp_path / "o", align_space="affine")
    # a given offset skips the search and is used as is
    res = compare_run(fake_run, C3D, joint_map={"angles": {"left_knee": "LKneeAngles"}}, out=tmp_path / "g",
                      offset_s=OFFSET_S)
    assert res["sync"]["signal"] == "given"
    assert res["angles"]["left_knee"]["flexion"]["bias"] == pytest.approx(FLEX_BIAS, abs=0.05)


# ---------------------------------------------------------------------------------------------- doubtful syncs


def _other_motion(t: np.ndarray) -> np.ndarray:
    """A different movement: a slow bend with a faster wiggle (not the chirp of _signal)."""
    return np.cos(2 * np.pi * 0.45 * t) ** 3 + 0.3 * np.sin(2 * np.pi * 2.3 * t + 1.0)


def _written_pair(tmp_path, ref_curve, ref_seconds: float = 3.0, lag: float = 0.4):
    """A 100 Hz C3D of ``ref_curve``'s knee flexion and a 30 fps, 2.5 s run of _signal's, ``lag`` late."""
    t_ref = np.arange(0, ref_seconds, 0.01)
    flex = 40 * (1 + ref_curve(t_ref))
    ref = tmp_path / "ref.c3d"
    write_c3d(ref, 100.0, angles={"LKneeAngles": np.stack([flex, 0.3 * flex, -0.1 * flex], 1)})
    t_run = np.arange(0, 2.5, 1 / 30.0)
    fl = 40 * (1 + _signal(t_run + lag))
    run = tmp_path / "run"
    run.mkdir()
    write_angles_csv(run / "angles.csv", np.stack([fl, 0.3 * fl, -0.1 * fl], 1)[:, None], t_run, ["left_knee"])
    return run, ref


def test_same_trial_gives_no_sync_warning(tmp_path):
    run, ref = _written_pair(tmp_path, _signal)
    res = compare_run(run, ref)
    assert abs(res["sync"]["offset_s"] - 0.4) < 1 / 30.0
    assert res["warnings"] == []
    assert res["sync"]["residual_ratio"] < 0.05
    assert "Warnings" not in (run / "compare" / "compare.md").read_text()


def test_compare_with_a_different_motion_warns(tmp_path):
    """Another trial still gives a best lag; the result says the curves do not line up."""
    run, ref = _written_pair(tmp_path, _other_motion)
    res = compare_run(run, ref)
    assert res["sync"]["correlation"] < 0.8 and res["sync"]["residual_ratio"] > 0.5
    assert any("correlates at only" in w for w in res["warnings"]), res["warnings"]
    assert any("do not line up" in w for w in res["warnings"]), res["warnings"]
    saved = json.loads((run / "compare" / "compare.json").read_text())
    assert saved["warnings"] == res["warnings"]
    md = (run / "compare" / "compare.md").read_text()
    assert "## Warnings" in md and "correlates at only" in md


def test_sync_on_a_few_overlapping_frames_warns(tmp_path):
    """A 0.25 s reference: the best lag matches 7 run frames (r = 1 over them), which proves
    nothing; the result says so."""
    run, ref = _written_pair(tmp_path, _other_motion, ref_seconds=0.25)
    res = compare_run(run, ref)
    assert res["frames_matched"] < 30
    assert any(f"only {res['frames_matched']} of 75 run frames" in w for w in res["warnings"]), res["warnings"]
    assert "only" in (run / "compare" / "compare.md").read_text()
    # a given offset that leaves little overlap is flagged too
    (tmp_path / "g").mkdir()
    run2, ref2 = _written_pair(tmp_path / "g", _signal)
    res = compare_run(run2, ref2, offset_s=2.0)
    assert any("the given offset" in w for w in res["warnings"]), res["warnings"]


def test_real_trial_gives_no_warning_and_a_different_motion_against_it_does(fake_run, tmp_path):
    res = compare_run(fake_run, C3D, out=tmp_path / "same")
    assert res["warnings"] == [], res["warnings"]
    t_run = np.arange(0, 2.0, 1 / 30.0)
    fl = 30 * (1 + _signal(t_run))
    A = np.stack([fl, 0.3 * fl, -0.1 * fl], 1)
    run = tmp_path / "chirp"
    run.mkdir()
    write_angles_csv(run / "angles.csv", np.stack([A, A], 1), t_run, ["left_knee", "right_knee"])
    res = compare_run(run, C3D, out=tmp_path / "other")
    assert res["warnings"], res["sync"]


def test_cli_compare_prints_the_sync_warnings(tmp_path, capsys):
    run, ref = _written_pair(tmp_path, _other_motion)
    assert cli_compare(str(run), str(ref), None, None) == 0
    captured = capsys.readouterr()
    assert "correlates at only" in captured.out + captured.err
