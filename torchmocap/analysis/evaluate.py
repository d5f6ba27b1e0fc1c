"""Accuracy of a run against ground truth (synthetic captures, or any reference in the same CSV form).

Truth files:
    ``ground_truth.csv`` (``frame,time,joint,x,y,z`` metres) and, when present beside it,
    ``ground_truth_angles.csv`` or ``truth/angles.csv`` (``frame,time,joint,flexion,adduction,
    rotation`` degrees; :func:`torchmocap.synthetic.synth.synthesize` writes the latter).

Metrics (frames where both run and truth are finite):
    - per-joint mean and RMS 3D joint-centre error (mm), and their mean over joints;
    - knee flexion and ab/adduction error as mean ± SD of the absolute per-frame error (degrees),
      pooled over both knees, the way the seed paper reports them;
    - the same split in two: each knee's constant offset (its mean signed error; reported as the
      mean of the two knees' absolute offsets) and mean ± SD of the absolute error left once that
      offset is removed. An offset is what a different anatomical axis definition gives (e.g. a
      thigh axis through a hip joint centre placed elsewhere); the rest is the curve's shape;
    - per joint and angle: bias, range-of-motion error and the coefficient of multiple correlation
      (CMC, Kadaba et al. 1989, between the two curves).

Frame matching:
    Run frame ``i`` is compared with truth row ``frames[i]`` (the capture frame index the run
    recorded in ``segment_poses.npz``; without one, the truth row nearest in time). Given the run's
    times, :func:`check_frame_times` first refuses a truth whose frame rate differs from the run's
    by more than :data:`RATE_TOLERANCE` or whose rows ``frames[i]`` lie more than
    :data:`TIME_TOLERANCE_FRAMES` of a frame away from the run's times: another capture's truth
    would otherwise be compared frame by frame and give a large, meaningless error.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .. import names
from ..errors import TorchmocapError

ANGLE_NAMES = ("flexion", "adduction", "rotation")

RATE_TOLERANCE = 0.01
"""Largest relative difference between the run's and the truth's frame rates."""
TIME_TOLERANCE_FRAMES = 0.25
"""Largest distance, in truth frames, between a run frame's time and its truth row's time."""


def read_truth(path: str | Path) -> dict[str, Any]:
    """Read ``ground_truth.csv`` (+ ``ground_truth_angles.csv`` if beside it)."""
    from ..io.csv import read_angles_csv, read_joint_centers_csv

    path = Path(path)
    if not path.is_file():
        raise TorchmocapError(f"truth file not found: {path}")
    jc, times, jn = read_joint_centers_csv(path)
    order = [jn.index(j) for j in names.JOINTS if j in jn]
    out: dict[str, Any] = {"joints": jc[:, order], "joint_names": [jn[i] for i in order], "times": times,
                           "frames": np.arange(len(times)), "path": str(path)}
    candidates = [path.with_name(path.stem + "_angles.csv"), path.parent / "truth" / "angles.csv"]
    ap = next((p for p in candidates if p.is_file()), None)
    if ap is not None:
        a, _, an = read_angles_csv(ap)
        out["angles"] = {n: a[:, k] for k, n in enumerate(an)}
    return out


def cmc(a: np.ndarray, b: np.ndarray) -> float:
    """Coefficient of multiple correlation of two curves (T,) (Kadaba 1989, between-protocol form)."""
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return float("nan")
    Y = np.stack([a[ok], b[ok]])  # (G=2, F)
    G, F = Y.shape
    ybar_f = Y.mean(0)
    ybar = Y.mean()
    num = ((Y - ybar_f) ** 2).sum() / (F * (G - 1))
    den = ((Y - ybar) ** 2).sum() / (G * F - 1)
    if den <= 0:
        return float("nan")
    r = 1 - num / den
    return float(np.sqrt(r)) if r >= 0 else float("nan")


def _median_step(t: np.ndarray) -> float:
    """Median spacing of the finite, increasing (N,) times; NaN with fewer than two."""
    d = np.diff(np.asarray(t, dtype=np.float64)[np.isfinite(t)])
    d = d[d > 0]
    return float(np.median(d)) if len(d) else float("nan")


def check_frame_times(times: np.ndarray, frames: np.ndarray | None, truth: Mapping[str, Any],
                      run: str = "the run") -> np.ndarray:
    """Check that the truth's rows ``frames`` are the run's frames, by their times.

    Args:
        times: (T,) the run's frame times, seconds (the ``time`` column of ``joint_centers.csv``).
        frames: (T,) the truth row of each run frame (the capture frame index); None to take the
            truth row nearest in time to each run frame.
        truth: from :func:`read_truth` (``times``, and ``path`` for the messages).
        run: the run's name in the messages (its folder).

    Returns:
        (T,) int, the truth row of each run frame.

    Raises:
        TorchmocapError: naming the run and the truth file, when the truth has no row for a run
            frame, when the two frame rates differ by more than :data:`RATE_TOLERANCE`, or when a
            run frame's truth row lies more than :data:`TIME_TOLERANCE_FRAMES` frames from it in time.
    """
    src = truth.get("path", "the truth")
    tt = np.asarray(truth["times"], dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    n_truth = len(tt)
    if n_truth == 0:
        raise TorchmocapError(f"{src}: the truth has no frames")
    dt_truth = _median_step(tt)
    desc = (f"the run ({len(t)} frames from {t[0]:.3f} s to {t[-1]:.3f} s) and the truth ({n_truth} frames "
            f"from {tt[0]:.3f} s to {tt[-1]:.3f} s)") if len(t) and n_truth else ""
    if frames is None:
        if not np.isfinite(tt).all() or (np.diff(tt) <= 0).any():
            raise TorchmocapError(f"{src}: the truth's times must be finite and increasing to be matched "
                                  f"with {run} (no segment_poses.npz frames)")
        i = np.clip(np.searchsorted(tt, t), 1, max(n_truth - 1, 1))
        frames = np.where(np.abs(t - tt[i - 1]) <= np.abs(tt[np.minimum(i, n_truth - 1)] - t), i - 1, i)
        frames = np.clip(frames, 0, n_truth - 1)
    frames = np.asarray(frames, dtype=np.int64)
    if len(frames) != len(t):
        raise TorchmocapError(f"{run}: {len(t)} frame times but {len(frames)} frame indices")
    if len(frames) and (frames.min() < 0 or frames.max() >= n_truth):
        raise TorchmocapError(f"{src}: truth has {n_truth} frames but {run} uses frame {int(frames.max())}; "
                              f"is it the truth of another capture? ({desc})")
    # frame rates: the run's time per capture frame against the truth's
    ok = (np.diff(frames) > 0) & np.isfinite(np.diff(t))
    dt_run = float(np.median(np.diff(t)[ok] / np.diff(frames)[ok])) if ok.any() else float("nan")
    if np.isfinite(dt_run) and np.isfinite(dt_truth) and abs(dt_run / dt_truth - 1) > RATE_TOLERANCE:
        raise TorchmocapError(f"{src}: frame rate {1 / dt_truth:.4g} fps does not match {run}'s "
                              f"{1 / dt_run:.4g} fps (more than {RATE_TOLERANCE:.0%} apart); is it the truth of "
                              f"another capture? ({desc})")
    tol = TIME_TOLERANCE_FRAMES * (dt_truth if np.isfinite(dt_truth) else (dt_run if np.isfinite(dt_run) else 0.004))
    gap = np.abs(t - tt[frames])
    gap = np.where(np.isfinite(gap), gap, 0.0)
    if len(gap) and gap.max() > tol:
        k = int(np.argmax(gap))
        raise TorchmocapError(f"{src}: truth frame {int(frames[k])} is at {tt[frames[k]]:.4f} s but {run}'s frame "
                              f"matched to it is at {t[k]:.4f} s (more than {TIME_TOLERANCE_FRAMES:g} frame apart); "
                              f"the truth does not cover the run's times; is it the truth of another capture? "
                              f"({desc})")
    return frames


_SIDES = ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")


def _hip_heading(jc: np.ndarray) -> np.ndarray:
    """(T,) heading (degrees about +Z, from +X) of the pelvis: the horizontal direction at right
    angles to right hip -> left hip (the subject's left is +Y when facing +X)."""
    d = jc[:, names.JOINT_INDEX["left_hip"]] - jc[:, names.JOINT_INDEX["right_hip"]]
    return np.degrees(np.arctan2(-d[:, 0], d[:, 1]))  # forward = (d_y, -d_x): d turned by -90 deg


def heading_check(joint_centers: np.ndarray, truth_joints: np.ndarray) -> dict[str, Any]:
    """Whole-body flips and left/right swaps of a run against truth joints (both (T, J, 3),
    ``names.JOINTS`` order).

    Returns:
        ``heading_error_deg`` (mean, max of the absolute per-frame error of the pelvis heading,
        :func:`_hip_heading`), ``flipped_frames`` (that error above 90 degrees: tracked facing
        away) and ``swapped_frames`` (frames where, for most of the six left/right joint pairs,
        the run's left joint lies nearer the truth's right one than its left one), over the frames
        where both are finite.
    """
    used = [names.JOINT_INDEX[f"{s}_{j}"] for s in ("left", "right") for j in _SIDES]
    ok = np.isfinite(joint_centers[:, used]).all((1, 2)) & np.isfinite(truth_joints[:, used]).all((1, 2))
    if not ok.any():
        return {"heading_error_deg": None, "flipped_frames": 0, "swapped_frames": 0, "frames": 0}
    a, b = joint_centers[ok], truth_joints[ok]
    e = np.abs((_hip_heading(a) - _hip_heading(b) + 180.0) % 360.0 - 180.0)
    votes = np.zeros(len(a))
    for side in _SIDES:
        lj, rj = names.JOINT_INDEX[f"left_{side}"], names.JOINT_INDEX[f"right_{side}"]
        same = np.linalg.norm(a[:, lj] - b[:, lj], axis=-1) + np.linalg.norm(a[:, rj] - b[:, rj], axis=-1)
        cross = np.linalg.norm(a[:, lj] - b[:, rj], axis=-1) + np.linalg.norm(a[:, rj] - b[:, lj], axis=-1)
        votes += cross < same
    return {"heading_error_deg": {"mean": float(e.mean()), "max": float(e.max())},
            "flipped_frames": int((e > 90.0).sum()), "swapped_frames": int((votes > len(_SIDES) / 2).sum()),
            "frames": int(ok.sum())}


def evaluate_arrays(joint_centers: np.ndarray, angles: Mapping[str, np.ndarray], truth: Mapping[str, Any],
                    frames: np.ndarray | None = None, times: np.ndarray | None = None,
                    run: str = "the run") -> dict[str, Any]:
    """Compare a run's arrays with truth.

    Args:
        joint_centers: (T, J, 3) metres, NaN on untracked frames, in ``names.JOINTS`` order.
        angles: joint -> (T, 3) degrees.
        truth: from :func:`read_truth`.
        frames: (T,) capture frame index of each run frame (indexes the truth rows); None for
            0 .. T-1, or, with ``times``, the truth rows nearest in time.
        times: (T,) the run's frame times in seconds; when given, :func:`check_frame_times`
            checks them against the truth's (recommended: without them a truth of another
            capture is compared row by row).
        run: the run's name in error messages (its folder).

    Raises:
        TorchmocapError: the truth has no row for a run frame, or (with ``times``) its frame rate
            or frame times do not match the run's (:func:`check_frame_times`).

    Returns:
        a JSON-able dict: ``per_joint`` (mean/RMS mm), ``mean_joint_error_mm``, ``heading``
        (:func:`heading_check`; when the truth has the twelve limb joints),
        ``knee_flexion_error_deg``/``knee_adduction_error_deg`` (mean, sd),
        ``knee_flexion_offset_deg``/``knee_adduction_offset_deg`` (mean of the knees' absolute
        offsets), ``knee_flexion_error_offset_removed_deg``/``knee_adduction_error_offset_removed_deg``
        (mean, sd), ``angles`` per joint and component (bias, mae, rom error, cmc) and a
        Markdown-ready ``table``.
    """
    T = joint_centers.shape[0]
    tj = truth["joints"]
    if times is not None:
        frames = check_frame_times(times, frames, truth, run)
    frames = np.arange(T) if frames is None else np.asarray(frames)
    if frames.max() >= tj.shape[0]:
        raise TorchmocapError(f"{truth.get('path', 'truth')}: truth has {tj.shape[0]} frames but {run} uses "
                              f"frame {int(frames.max())}")
    tj = tj[frames]
    idx = [names.JOINTS.index(j) for j in truth["joint_names"]]
    err = np.linalg.norm(joint_centers[:, idx] - tj, axis=-1) * 1000  # (T, J) mm
    per_joint = {}
    for k, j in enumerate(truth["joint_names"]):
        e = err[:, k][np.isfinite(err[:, k])]
        per_joint[j] = {"mean_mm": float(e.mean()) if len(e) else float("nan"),
                        "rms_mm": float(np.sqrt((e ** 2).mean())) if len(e) else float("nan"),
                        "max_mm": float(e.max()) if len(e) else float("nan")}
    fin = err[np.isfinite(err)]
    out: dict[str, Any] = {"per_joint": per_joint, "mean_joint_error_mm": float(fin.mean()) if len(fin) else float("nan"),
                           "frames_evaluated": int(np.isfinite(err).all(1).sum())}
    if set(truth["joint_names"]) >= {f"{s}_{j}" for s in ("left", "right") for j in _SIDES}:
        full = np.full(joint_centers.shape, np.nan)
        full[:, idx] = tj
        out["heading"] = heading_check(joint_centers, full)
    table = [{"joint": j, "mean (mm)": v["mean_mm"], "RMS (mm)": v["rms_mm"], "max (mm)": v["max_mm"]}
             for j, v in per_joint.items()]
    ta = truth.get("angles")
    if ta:
        per_angle: dict[str, Any] = {}
        knee = {0: [], 1: []}
        for j, a in angles.items():
            if j not in ta:
                continue
            b = ta[j][frames]
            per_angle[j] = {}
            for k, comp in enumerate(ANGLE_NAMES):
                d = a[:, k] - b[:, k]
                ok = np.isfinite(d)
                if not ok.any():
                    continue
                rom_a = np.nanmax(a[ok, k]) - np.nanmin(a[ok, k])
                rom_b = np.nanmax(b[ok, k]) - np.nanmin(b[ok, k])
                per_angle[j][comp] = {"bias_deg": float(d[ok].mean()), "mae_deg": float(np.abs(d[ok]).mean()),
                                      "sd_abs_deg": float(np.abs(d[ok]).std()),
                                      "rom_error_deg": float(rom_a - rom_b), "cmc": cmc(a[:, k], b[:, k])}
                if j.endswith("knee") and k in knee:
                    knee[k].append(d[ok])
        out["angles"] = per_angle
        for k, comp in ((0, "flexion"), (1, "adduction")):
            if knee[k]:
                e = np.abs(np.concatenate(knee[k]))
                out[f"knee_{comp}_error_deg"] = {"mean": float(e.mean()), "sd": float(e.std())}
                out[f"knee_{comp}_offset_deg"] = float(np.mean([abs(d.mean()) for d in knee[k]]))
                r = np.abs(np.concatenate([d - d.mean() for d in knee[k]]))
                out[f"knee_{comp}_error_offset_removed_deg"] = {"mean": float(r.mean()), "sd": float(r.std())}
        for j, comps in per_angle.items():
            for comp, v in comps.items():
                table.append({"joint": f"{j} {comp}", "mean (mm)": float("nan"), "RMS (mm)": float("nan"),
                              "max (mm)": float("nan"), "MAE (deg)": v["mae_deg"], "CMC": v["cmc"]})
    out["table"] = table
    return out


def cli_evaluate(run: str, truth: str, out: str | None = None) -> int:
    """``torchmocap evaluate --run RUN --truth ground_truth.csv``."""
    from ..io.csv import read_angles_csv, read_joint_centers_csv
    from ..report import markdown_table, plot_knee_angles, write_json

    run_p = Path(run)
    if not (run_p / "joint_centers.csv").is_file():
        raise TorchmocapError(f"{run_p}: not a run folder (no joint_centers.csv)")
    jc, times, jn = read_joint_centers_csv(run_p / "joint_centers.csv")
    order = [jn.index(j) for j in names.JOINTS]
    jc = jc[:, order]
    angles = {}
    if (run_p / "angles.csv").is_file():
        a, _, an = read_angles_csv(run_p / "angles.csv")
        angles = {n: a[:, k] for k, n in enumerate(an)}
    frames = None
    poses = run_p / "segment_poses.npz"
    if poses.is_file():
        with np.load(poses) as z:
            frames = z["frames"] if "frames" in z else None
    tr = read_truth(truth)
    ev = evaluate_arrays(jc, angles, tr, frames, times=times, run=str(run_p))
    od = Path(out) if out else run_p / "evaluation"
    od.mkdir(parents=True, exist_ok=True)
    write_json(od / "evaluation.json", ev)
    plot_errors(od / "joint_errors.png", ev)
    if angles and tr.get("angles"):
        f = np.arange(len(times)) if frames is None else frames
        plot_knee_angles(od / "knee_flexion_vs_truth.png", times, angles, {k: v[f] for k, v in tr["angles"].items()})
    md = ["# Evaluation", "", f"run: `{run_p}`, truth: `{truth}`", "",
          f"mean joint-centre error: **{ev['mean_joint_error_mm']:.1f} mm** over {ev['frames_evaluated']} frames", ""]
    for comp in ("flexion", "adduction"):
        k = f"knee_{comp}_error_deg"
        if k in ev:
            r = ev[f"knee_{comp}_error_offset_removed_deg"]
            md.append(f"- knee {comp} error: {ev[k]['mean']:.2f} ± {ev[k]['sd']:.2f}° (each knee's constant "
                      f"offset: {ev[f'knee_{comp}_offset_deg']:.2f}° on average; without it "
                      f"{r['mean']:.2f} ± {r['sd']:.2f}°)")
    from ..outputs import heading_line

    hl = heading_line(ev)
    if hl:
        md.append(f"- heading: {hl}")
    md += ["", markdown_table(ev["table"], floatfmt="{:.2f}"), "", "![errors](joint_errors.png)", ""]
    if (od / "knee_flexion_vs_truth.png").exists():
        md.append("![knee](knee_flexion_vs_truth.png)")
    (od / "evaluation.md").write_text("\n".join(md))
    print("\n".join(md[:8]))
    return 0


def plot_errors(path: Path, ev: Mapping[str, Any]) -> Path:
    """Per-joint mean (bar) and RMS (tick) joint-centre error."""
    from ..report import _plt

    plt = _plt()
    pj = ev["per_joint"]
    js = list(pj)
    fig, ax = plt.subplots(figsize=(9, 3.2), dpi=110)
    x = np.arange(len(js))
    ax.bar(x, [pj[j]["mean_mm"] for j in js], color="tab:blue", label="mean")
    ax.plot(x, [pj[j]["rms_mm"] for j in js], "k_", ms=14, label="RMS")
    ax.set_xticks(x, js, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("error (mm)")
    ax.set_title("joint-centre error against truth")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
