"""Accuracy metrics against ground truth: CMC, joint-centre errors, knee-angle errors and the
``torchmocap evaluate`` command on a hand-made run folder."""
from __future__ import annotations

import json

import numpy as np
import pytest

from torchmocap import names
from torchmocap.errors import TorchmocapError
from torchmocap.analysis.evaluate import cli_evaluate, cmc, evaluate_arrays, read_truth
from torchmocap.io.csv import write_angles_csv, write_joint_centers_csv

ANGLE_JOINTS = ("left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle")


def _offset_cmc(a: np.ndarray, d: float) -> float:
    """CMC of curve ``a`` (F,) against ``a + d``, derived by hand from Kadaba's formula (G = 2).

    Per frame the two curves average to a + d/2, so the within-frame sum of squares is
    2F(d/2)²; over F(G-1) = F degrees of freedom that is d²/2. About the grand mean
    ā + d/2 the two curves are (a-ā) ∓ d/2: the cross terms cancel and the total sum of squares
    is 2F·var(a) + F·d²/2 (var the population variance), over GF-1 = 2F-1 degrees of freedom.
    """
    F = len(a)
    var = np.mean((a - a.mean()) ** 2)
    within = d ** 2 / 2
    total = (2 * F * var + F * d ** 2 / 2) / (2 * F - 1)
    return float(np.sqrt(1 - within / total))


def test_cmc_identical_curves_is_one():
    t = np.linspace(0, 1, 50)
    a = 30 * np.sin(2 * np.pi * t) + 10
    assert cmc(a, a.copy()) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("d", [1.0, 5.0, 15.0])
def test_cmc_offset_curve_matches_the_analytic_value(d):
    t = np.linspace(0, 1, 101)
    a = 20 * np.sin(2 * np.pi * t) + 5 * np.cos(6 * np.pi * t)
    want = _offset_cmc(a, d)
    assert cmc(a, a + d) == pytest.approx(want, rel=1e-12)
    assert cmc(a + d, a) == pytest.approx(want, rel=1e-12)  # symmetric
    assert 0 < want < 1


def test_cmc_decreases_with_the_offset():
    t = np.linspace(0, 1, 60)
    a = 20 * np.sin(2 * np.pi * t)
    values = [cmc(a, a + d) for d in (0.5, 2, 8, 16)]
    assert all(x > y for x, y in zip(values, values[1:]))


def test_cmc_nan_handling():
    t = np.linspace(0, 1, 40)
    a = 20 * np.sin(2 * np.pi * t)
    b = a + 3.0
    a_nan, b_nan = a.copy(), b.copy()
    a_nan[[3, 10]] = np.nan
    b_nan[[20]] = np.nan
    keep = np.ones(40, bool)
    keep[[3, 10, 20]] = False
    # frames where either curve is NaN are dropped from both
    assert cmc(a_nan, b_nan) == pytest.approx(_offset_cmc(a[keep], 3.0), rel=1e-12)
    # fewer than 3 common frames, constant curves, or an offset larger than the motion: NaN
    few = np.full(40, np.nan)
    few[:2] = 1.0
    assert np.isnan(cmc(few, few))
    assert np.isnan(cmc(np.ones(10), np.ones(10)))
    assert np.isnan(cmc(a, a + 1000.0))


def _truth(T: int, seed: int = 0, with_angles: bool = True):
    rng = np.random.default_rng(seed)
    joints = rng.normal(0, 0.3, (T, names.NUM_JOINTS, 3)) + np.array([0, 0, 1.0])
    tr = {"joints": joints, "joint_names": list(names.JOINTS), "times": np.arange(T) / 30.0,
          "frames": np.arange(T)}
    if with_angles:
        t = np.linspace(0, 1, T)
        tr["angles"] = {j: np.stack([40 * np.sin(2 * np.pi * t + k), 5 * np.cos(2 * np.pi * t + k),
                                     3 * np.sin(4 * np.pi * t + k)], -1) for k, j in enumerate(ANGLE_JOINTS)}
    return tr


def test_constant_10mm_offset_gives_10mm_per_joint():
    T = 12
    tr = _truth(T)
    offset = np.array([0.006, -0.008, 0.0])  # |offset| = 10 mm
    jc = tr["joints"] + offset
    ev = evaluate_arrays(jc, {}, {k: v for k, v in tr.items() if k != "angles"})
    assert set(ev["per_joint"]) == set(names.JOINTS)
    for j, v in ev["per_joint"].items():
        assert v["mean_mm"] == pytest.approx(10.0, abs=1e-9), j
        assert v["rms_mm"] == pytest.approx(10.0, abs=1e-9), j
        assert v["max_mm"] == pytest.approx(10.0, abs=1e-9), j
    assert ev["mean_joint_error_mm"] == pytest.approx(10.0, abs=1e-9)
    assert ev["frames_evaluated"] == T
    assert len(ev["table"]) == names.NUM_JOINTS


def test_frames_index_the_truth_and_nan_frames_are_skipped():
    tr = _truth(20, with_angles=False)
    frames = np.array([5, 6, 7, 8])
    jc = tr["joints"][frames].copy()
    jc[:, :, 2] += 0.020          # 20 mm up on every joint
    jc[1] = np.nan                # an untracked frame
    jc[3, names.JOINT_INDEX["left_knee"]] = tr["joints"][8, names.JOINT_INDEX["left_knee"]] + [0, 0.05, 0]
    ev = evaluate_arrays(jc, {}, tr, frames=frames)
    assert ev["frames_evaluated"] == 3
    assert ev["per_joint"]["neck"]["mean_mm"] == pytest.approx(20.0, abs=1e-9)
    lk = ev["per_joint"]["left_knee"]
    # left knee: 20, 20 and 50 mm (the NaN frame dropped)
    assert lk["mean_mm"] == pytest.approx(30.0, abs=1e-9)
    assert lk["rms_mm"] == pytest.approx(np.sqrt((20 ** 2 + 20 ** 2 + 50 ** 2) / 3), abs=1e-9)
    assert lk["max_mm"] == pytest.approx(50.0, abs=1e-9)
    with pytest.raises(TorchmocapError, match="frame 25"):
        evaluate_arrays(jc, {}, tr, frames=np.array([5, 6, 7, 25]))


def test_knee_angle_error_mean_and_sd():
    T = 30
    tr = _truth(T)
    rng = np.random.default_rng(1)
    angles = {j: a.copy() for j, a in tr["angles"].items()}
    # left knee flexion 2° too high on every frame; right knee flexion ±4° alternating:
    # pooled absolute errors are T twos and T fours -> mean 3, SD 1.
    angles["left_knee"][:, 0] += 2.0
    angles["right_knee"][:, 0] += 4.0 * np.where(np.arange(T) % 2 == 0, 1.0, -1.0)
    # adduction: random errors on both knees; the expected value is computed from them directly
    e_l = rng.normal(0, 1.5, T)
    e_r = rng.normal(0.5, 1.0, T)
    angles["left_knee"][:, 1] += e_l
    angles["right_knee"][:, 1] += e_r
    # hips: a constant 3° flexion bias, an untracked frame
    angles["left_hip"][:, 0] += 3.0
    angles["left_hip"][4] = np.nan
    ev = evaluate_arrays(tr["joints"].copy(), angles, tr)
    assert ev["knee_flexion_error_deg"]["mean"] == pytest.approx(3.0, abs=1e-9)
    assert ev["knee_flexion_error_deg"]["sd"] == pytest.approx(1.0, abs=1e-9)
    pooled = np.abs(np.concatenate([e_l, e_r]))
    assert ev["knee_adduction_error_deg"]["mean"] == pytest.approx(pooled.mean(), abs=1e-9)
    assert ev["knee_adduction_error_deg"]["sd"] == pytest.approx(pooled.std(), abs=1e-9)
    # split into each knee's constant offset and the rest: flexion offsets 2 and 0 (the alternating
    # ±4 averages to 0 over an even T), and without them T zeros and T fours -> mean 2, SD 2
    assert ev["knee_flexion_offset_deg"] == pytest.approx(1.0, abs=1e-9)
    assert ev["knee_flexion_error_offset_removed_deg"]["mean"] == pytest.approx(2.0, abs=1e-9)
    assert ev["knee_flexion_error_offset_removed_deg"]["sd"] == pytest.approx(2.0, abs=1e-9)
    assert ev["knee_adduction_offset_deg"] == pytest.approx(0.5 * (abs(e_l.mean()) + abs(e_r.mean())), abs=1e-9)
    rest = np.abs(np.concatenate([e_l - e_l.mean(), e_r - e_r.mean()]))
    assert ev["knee_adduction_error_offset_removed_deg"]["mean"] == pytest.approx(rest.mean(), abs=1e-9)
    assert ev["knee_adduction_error_offset_removed_deg"]["sd"] == pytest.approx(rest.std(), abs=1e-9)
    hip = ev["angles"]["left_hip"]["flexion"]
    assert hip["bias_deg"] == pytest.approx(3.0, abs=1e-9)
    assert hip["mae_deg"] == pytest.approx(3.0, abs=1e-9)
    assert hip["rom_error_deg"] == pytest.approx(0.0, abs=1e-9)
    ok = np.isfinite(angles["left_hip"][:, 0])
    assert hip["cmc"] == pytest.approx(_offset_cmc(tr["angles"]["left_hip"][ok, 0], 3.0), rel=1e-9)
    # an untouched angle is perfect
    rr = ev["angles"]["right_ankle"]["rotation"]
    assert rr["mae_deg"] == pytest.approx(0.0, abs=1e-12) and rr["cmc"] == pytest.approx(1.0, abs=1e-12)


def _fake_run(tmp_path, T=10, offset=(0.0, 0.0, 0.010), knee_bias=2.0):
    """A run folder and a truth folder written with the project's own writers."""
    tr = _truth(T)
    times = np.arange(T) / 30.0
    truth_dir = tmp_path / "capture"
    (truth_dir / "truth").mkdir(parents=True)
    write_joint_centers_csv(truth_dir / "ground_truth.csv", tr["joints"], times, names.JOINTS)
    A = np.stack([tr["angles"][j] for j in ANGLE_JOINTS], 1)
    write_angles_csv(truth_dir / "truth" / "angles.csv", A, times, ANGLE_JOINTS)
    run = tmp_path / "run"
    run.mkdir()
    write_joint_centers_csv(run / "joint_centers.csv", tr["joints"] + np.asarray(offset), times, names.JOINTS)
    A_run = A.copy()
    A_run[:, [1, 4], 0] += knee_bias
    write_angles_csv(run / "angles.csv", A_run, times, ANGLE_JOINTS)
    np.savez_compressed(run / "segment_poses.npz", poses=np.tile(np.eye(4), (T, names.NUM_SEGMENTS, 1, 1)),
                        valid=np.ones(T, bool), times=times, frames=np.arange(T))
    return run, truth_dir / "ground_truth.csv", tr


def test_read_truth_finds_the_angles(tmp_path):
    _, truth_csv, tr = _fake_run(tmp_path)
    got = read_truth(truth_csv)
    assert got["joint_names"] == list(names.JOINTS)
    np.testing.assert_allclose(got["joints"], tr["joints"], rtol=0, atol=1e-12)
    assert set(got["angles"]) == set(ANGLE_JOINTS)
    np.testing.assert_allclose(got["angles"]["left_knee"], tr["angles"]["left_knee"], rtol=0, atol=1e-12)
    with pytest.raises(TorchmocapError, match="not found"):
        read_truth(tmp_path / "nope.csv")


def test_cli_evaluate_writes_the_report(tmp_path, capsys):
    import cv2

    run, truth_csv, _ = _fake_run(tmp_path)
    assert cli_evaluate(str(run), str(truth_csv)) == 0
    od = run / "evaluation"
    ev = json.loads((od / "evaluation.json").read_text())
    assert ev["mean_joint_error_mm"] == pytest.approx(10.0, abs=1e-6)
    assert ev["frames_evaluated"] == 10
    assert ev["knee_flexion_error_deg"]["mean"] == pytest.approx(2.0, abs=1e-6)
    assert ev["knee_flexion_error_deg"]["sd"] == pytest.approx(0.0, abs=1e-6)
    assert ev["knee_adduction_error_deg"]["mean"] == pytest.approx(0.0, abs=1e-6)
    md = (od / "evaluation.md").read_text()
    assert "10.0 mm" in md and "joint_errors.png" in md
    for png in ("joint_errors.png", "knee_flexion_vs_truth.png"):
        img = cv2.imread(str(od / png))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100, png
    assert "10.0 mm" in capsys.readouterr().out


def test_cli_evaluate_through_main(tmp_path, capsys):
    from torchmocap.cli import main

    run, truth_csv, _ = _fake_run(tmp_path, offset=(0.0, 0.03, 0.04))
    out = tmp_path / "ev"
    assert main(["evaluate", "--run", str(run), "--truth", str(truth_csv), "--out", str(out)]) == 0
    ev = json.loads((out / "evaluation.json").read_text())
    assert ev["mean_joint_error_mm"] == pytest.approx(50.0, abs=1e-6)
    capsys.readouterr()
    # not a run folder: one line, no traceback
    assert main(["evaluate", "--run", str(tmp_path / "missing"), "--truth", str(truth_csv)]) != 0
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "not a run folder" in err and "missing" in err


def test_run_folder_report_draws_the_truth_angles_of_the_run_frames(tmp_path, monkeypatch):
    """With a truth file, write_run_folder hands report.md's knee plot the truth angles of the
    run's own frames (here every other frame of the truth), not the first T rows."""
    import torchmocap.outputs as outputs
    from torchmocap.config import RunConfig
    from torchmocap.pipeline import RunResult

    _, truth_csv, tr = _fake_run(tmp_path, T=10)
    frames = np.array([1, 3, 5, 7])
    angles = {j: tr["angles"][j][frames] + 1.0 for j in ANGLE_JOINTS}
    result = RunResult(out=None, times=frames / 30.0, joint_centers=tr["joints"][frames],
                       poses=np.tile(np.eye(4), (4, names.NUM_SEGMENTS, 1, 1)), angles=angles,
                       valid=np.ones(4, bool), report={"frames": frames.tolist(), "fps": 30.0}, model_name="m")
    cfg = RunConfig()
    cfg.output.overlays = False
    seen = {}
    monkeypatch.setattr(outputs, "write_report_md", lambda out, res, truth_angles=None, **kw: seen.update(t=truth_angles))
    out = tmp_path / "out"
    out.mkdir()
    outputs.write_run_folder(out, result, cfg, truth=truth_csv)
    for j in ANGLE_JOINTS:
        np.testing.assert_allclose(seen["t"][j], tr["angles"][j][frames], rtol=0, atol=1e-9)
    ev = json.loads((out / "report.json").read_text())["evaluation"]
    assert ev["knee_flexion_error_deg"]["mean"] == pytest.approx(1.0, abs=1e-6)


# ---------------------------------------------------------------------------------- the tables


def _md_rows(md: str) -> tuple[list[str], dict[str, list[str]]]:
    """The header and the rows (first cell -> cells) of the first Markdown table in ``md``."""
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    return cells[0], {r[0]: r for r in cells[2:]}


def test_markdown_table_columns_are_the_union_of_the_rows():
    from torchmocap.report import markdown_table

    md = markdown_table([{"a": 1, "b": 2.0}, {"a": 3, "c": float("nan"), "b": None}, {"d": "x"}], floatfmt="{:.1f}")
    header, rows = _md_rows(md)
    assert header == ["a", "b", "c", "d"]  # in order of first appearance
    assert rows["1"] == ["1", "2.0", "", ""]  # a missing key: an empty cell
    assert rows["3"] == ["3", "—", "—", ""]  # NaN and None: a dash
    assert rows[""] == ["", "", "", "x"]
    assert _md_rows(markdown_table([{"a": 1, "b": 2}], ["b"]))[0] == ["b"]  # explicit columns win


def test_evaluation_md_shows_the_angle_errors(tmp_path):
    """evaluation.md's table carries the MAE and CMC of every angle row (they were dropped with the
    columns of the first, a joint row, and every angle row read — | — | —)."""
    run, truth_csv, _ = _fake_run(tmp_path, knee_bias=2.0)
    assert cli_evaluate(str(run), str(truth_csv)) == 0
    ev = json.loads((run / "evaluation" / "evaluation.json").read_text())
    header, rows = _md_rows((run / "evaluation" / "evaluation.md").read_text())
    assert header == ["joint", "mean (mm)", "RMS (mm)", "max (mm)", "MAE (deg)", "CMC"]
    mae, cmc_ = header.index("MAE (deg)"), header.index("CMC")
    for j in ANGLE_JOINTS:
        for comp in ("flexion", "adduction", "rotation"):
            row = rows[f"{j} {comp}"]
            want = ev["angles"][j][comp]
            assert row[mae] == f"{want['mae_deg']:.2f}" and row[cmc_] == f"{want['cmc']:.2f}", (j, comp, row)
            assert row[1:4] == ["—"] * 3  # no millimetres for an angle
    assert rows["left_knee flexion"][mae] == "2.00"
    assert rows["neck"][1] == "10.00" and rows["neck"][mae] == ""  # joint rows: no angle columns


# ---------------------------------------------------------------------------------- truth of another capture


def test_truth_of_another_capture_is_refused():
    """A run of 10 frames at 30 fps against the truth of a 40-frame capture at 25 fps: refused,
    naming both and the two rates, instead of a large error from mismatched frames."""
    from torchmocap.analysis.evaluate import check_frame_times

    run_t = np.arange(10) / 30.0
    tr = _truth(40)
    tr["times"] = np.arange(40) / 25.0
    tr["path"] = "other/ground_truth.csv"
    with pytest.raises(TorchmocapError, match=r"other/ground_truth\.csv.*25 fps.*runs/r1.*30 fps"):
        evaluate_arrays(tr["joints"][:10], tr["angles"], tr, frames=np.arange(10), times=run_t, run="runs/r1")
    with pytest.raises(TorchmocapError, match="25 fps"):
        check_frame_times(run_t, None, tr, "runs/r1")
    # the same rate but another time span: the truth does not cover the run's times
    tr["times"] = 2.0 + np.arange(40) / 30.0
    with pytest.raises(TorchmocapError, match=r"does not cover.*runs/r1|runs/r1.*does not cover"):
        evaluate_arrays(tr["joints"][:10], {}, tr, frames=np.arange(10), times=run_t, run="runs/r1")
    # fewer truth frames than the run uses: both named
    tr["times"] = np.arange(40) / 30.0
    with pytest.raises(TorchmocapError, match=r"ground_truth\.csv: truth has 40 frames but runs/r1 uses frame 45"):
        evaluate_arrays(tr["joints"][:3], {}, tr, frames=np.array([43, 44, 45]), times=np.arange(43, 46) / 30.0,
                        run="runs/r1")


def test_matching_truth_times_pass_and_rows_are_found_by_time():
    """Frame times within a quarter frame pass; without frame indices the truth rows nearest in
    time are used (a run that started at frame 5)."""
    from torchmocap.analysis.evaluate import check_frame_times

    tr = _truth(20, with_angles=False)
    t = np.arange(5, 12) / 30.0
    np.testing.assert_array_equal(check_frame_times(t + 0.002, None, tr), np.arange(5, 12))
    np.testing.assert_array_equal(check_frame_times(t, np.arange(5, 12), tr), np.arange(5, 12))
    ev = evaluate_arrays(tr["joints"][5:12] + [0, 0, 0.01], {}, tr, times=t)
    assert ev["mean_joint_error_mm"] == pytest.approx(10.0, abs=1e-9)
    with pytest.raises(TorchmocapError, match="does not cover"):
        check_frame_times(t + 0.4 / 30, np.arange(5, 12), tr)  # 0.4 frame off


def test_run_folder_refuses_the_truth_of_another_capture(tmp_path):
    """write_run_folder (what Pipeline.run(..., truth=...) and the demo call) checks the truth's
    times against the run's: a truth written at 25 fps for a 30 fps run is refused."""
    import torchmocap.outputs as outputs
    from torchmocap.config import RunConfig
    from torchmocap.pipeline import RunResult

    tr = _truth(40)
    other = tmp_path / "other" / "ground_truth.csv"
    other.parent.mkdir()
    write_joint_centers_csv(other, tr["joints"], np.arange(40) / 25.0, names.JOINTS)
    frames = np.arange(10)
    result = RunResult(out=tmp_path / "out", times=frames / 30.0, joint_centers=tr["joints"][frames],
                       poses=np.tile(np.eye(4), (10, names.NUM_SEGMENTS, 1, 1)), angles={},
                       valid=np.ones(10, bool), report={"frames": frames.tolist(), "fps": 30.0}, model_name="m")
    cfg = RunConfig()
    cfg.output.overlays = False
    cfg.output.plots = False
    (tmp_path / "out").mkdir()
    with pytest.raises(TorchmocapError, match=r"other/ground_truth\.csv.*25 fps.*out.*30 fps"):
        outputs.write_run_folder(tmp_path / "out", result, cfg, truth=other)


def test_cli_evaluate_refuses_the_truth_of_another_capture(tmp_path):
    run, _, _ = _fake_run(tmp_path, T=10)
    tr = _truth(40)
    other = tmp_path / "other" / "ground_truth.csv"
    other.parent.mkdir()
    write_joint_centers_csv(other, tr["joints"], np.arange(40) / 25.0, names.JOINTS)
    with pytest.raises(TorchmocapError, match=r"other/ground_truth\.csv.*25 fps.*run.*30 fps"):
        cli_evaluate(str(run), str(other))


# ------------------------------------------------------------------------ heading check
def _standing(T=4, yaw_deg=0.0):
    """(T, J, 3) joints of a body facing ``yaw_deg`` (its left is +Y when facing +X), walking."""
    from torchmocap.synthetic.procedural import _REST_JOINTS

    base = np.array([_REST_JOINTS[j] for j in names.JOINTS], dtype=float)
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return np.stack([base @ R.T + [0.1 * t, 0.0, 0.0] for t in range(T)])


def test_heading_check_against_turned_and_mirrored_runs():
    from torchmocap.analysis.evaluate import heading_check

    truth = _standing(yaw_deg=20.0)
    same = heading_check(truth.copy(), truth)
    assert same["flipped_frames"] == same["swapped_frames"] == 0 and same["heading_error_deg"]["max"] < 1e-9
    turned = heading_check(_standing(yaw_deg=50.0), truth)  # 30 degrees off: neither flipped nor swapped
    assert turned["heading_error_deg"]["mean"] == pytest.approx(30.0) and turned["flipped_frames"] == 0
    assert turned["swapped_frames"] == 0
    back = heading_check(_standing(yaw_deg=200.0), truth)  # facing away: left where the right is
    assert back["heading_error_deg"]["max"] == pytest.approx(180.0)
    assert back["flipped_frames"] == back["swapped_frames"] == 4
    mirrored = truth.copy()  # left and right joints exchanged in frames 1 and 2
    for side in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle"):
        lj, rj = names.JOINT_INDEX[f"left_{side}"], names.JOINT_INDEX[f"right_{side}"]
        mirrored[1:3, [lj, rj]] = mirrored[1:3, [rj, lj]]
    m = heading_check(mirrored, truth)
    assert m["swapped_frames"] == 2 and m["flipped_frames"] == 2 and m["frames"] == 4
    # untracked frames are left out
    mirrored[1] = np.nan
    assert heading_check(mirrored, truth)["frames"] == 3
