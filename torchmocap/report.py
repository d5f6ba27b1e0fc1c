"""Run reports: ``report.json``, ``report.md`` and its PNG plots.

The report is built from plain arrays so that it can be written by the pipeline, by the demo and
by the evaluation alike. Plots use matplotlib's Agg backend (no screen needed).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .names import JOINTS


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return _jsonable(x.tolist())
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json(path: str | Path, data: Mapping[str, Any]) -> None:
    """Write ``data`` as JSON; numpy/torch arrays become lists and NaN becomes null."""
    Path(path).write_text(json.dumps(_jsonable(dict(data)), indent=1))


def plot_series(path: Path, times: np.ndarray, series: Mapping[str, np.ndarray], ylabel: str, title: str,
                valid: np.ndarray | None = None) -> Path:
    """One line per named series over time (T,); invalid frames are shaded."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=110)
    for name, y in series.items():
        ax.plot(times, np.asarray(y, dtype=float), label=name, lw=1.3)
    if valid is not None and (~valid).any():
        half = 0.5 * (float(np.median(np.diff(times))) if len(times) > 1 else 1.0)  # half a frame, seconds
        for t in times[~valid]:
            ax.axvspan(t - half, t + half, color="red", alpha=0.15, lw=0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if len(series) <= 16:
        ax.legend(fontsize=6 if len(series) > 8 else 7, ncol=min(len(series), 5 if len(series) > 8 else 4))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


#: Lower-limb angle panels: joint -> the names of its three angles (kinematics' order and signs).
ANGLE_AXES: dict[str, tuple[str, str, str]] = {
    "hip": ("flexion (+) / extension", "adduction (+) / abduction", "internal (+) / external rotation"),
    "knee": ("flexion (+) / extension", "varus (+) / valgus", "internal (+) / external rotation"),
    "ankle": ("dorsiflexion (+) / plantarflexion", "eversion (+) / inversion, about the foot's axis",
              "rotation (Plug-in Gait's third)"),
}


def _save_or_return(fig, path: Path | None):
    """Lay ``fig`` out; return it when ``path`` is None (a notebook), else write the PNG, close the
    figure and return ``path``."""
    fig.tight_layout()
    if path is None:
        return fig
    fig.savefig(path)
    _plt().close(fig)
    return path


def _shade(ax, times: np.ndarray, valid: np.ndarray | None) -> None:
    if valid is not None and (~valid).any():
        half = 0.5 * (float(np.median(np.diff(times))) if len(times) > 1 else 1.0)
        for t in times[~valid]:
            ax.axvspan(t - half, t + half, color="0.5", alpha=0.2, lw=0)


def plot_lower_limb_angles(path: Path | None, times: np.ndarray, angles: Mapping[str, np.ndarray],
                           truth: Mapping[str, np.ndarray] | None = None, valid: np.ndarray | None = None,
                           flagged: np.ndarray | None = None):
    """Hip, knee and ankle angles in their three planes, left (red) against right (green), over
    time: a 3 x 3 grid, degrees; the truth dashed when given; untracked frames shaded grey and
    flagged ones marked along the bottom.

    Args:
        path: the PNG to write; None returns the matplotlib figure instead (for a notebook).
        times: (T,) seconds.
        angles: joint (``left_hip`` ...) -> (T, 3) degrees (flexion, adduction, rotation).
        truth: the same for a reference, optional.
        valid: (T,) tracked frames, optional.
        flagged: (T,) frames with a quality flag, optional.
    """
    plt = _plt()
    fig, axes = plt.subplots(3, 3, figsize=(12, 8), dpi=110, sharex=True)
    for r, joint in enumerate(("hip", "knee", "ankle")):
        for k in range(3):
            ax = axes[r, k]
            for side, color in (("left", "tab:red"), ("right", "tab:green")):
                key = f"{side}_{joint}"
                if key in angles:
                    ax.plot(times, np.asarray(angles[key])[:, k], color=color, lw=1.3, label=side)
                if truth is not None and key in truth:
                    ax.plot(times, np.asarray(truth[key])[:, k], color=color, ls="--", lw=0.9, label=f"{side} truth")
            _shade(ax, times, valid)
            if flagged is not None and np.asarray(flagged).any():
                f = np.asarray(flagged, dtype=bool)
                ax.plot(times[f], np.full(int(f.sum()), ax.get_ylim()[0]), "|", color="k", ms=6,
                        label="flagged" if (r, k) == (0, 0) else None)
            ax.set_title(f"{joint}: {ANGLE_AXES[joint][k]}", fontsize=9)
            ax.set_ylabel("deg")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="best")
    for k in range(3):
        axes[-1, k].set_xlabel("time (s)")
    fig.suptitle("lower-limb joint angles (Grood–Suntay, Plug-in Gait signs)" +
                 (" — dashed: truth" if truth is not None else ""))
    return _save_or_return(fig, path)


PELVIS_TRUNK_AXES = {
    "pelvis": ("tilt (+ anterior)", "obliquity (+ left side up)", "rotation (+ facing left)"),
    "trunk": ("flexion (+ forwards)", "lateral bending (+ to the right)", "rotation (+ to the left)"),
}


def plot_pelvis_trunk_angles(path: Path | None, times: np.ndarray, angles: Mapping[str, np.ndarray],
                             valid: np.ndarray | None = None):
    """The pelvis against the progression frame and the trunk against the pelvis
    (:func:`torchmocap.kinematics.pelvis_trunk_angles`), degrees, over time: a 2 x 3 grid.

    Args:
        path: the PNG; None returns the figure.
        angles: ``pelvis`` and ``trunk`` -> (T, 3) degrees.
    """
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(12, 5.4), dpi=110, sharex=True)
    for r, (seg, color) in enumerate((("pelvis", "tab:blue"), ("trunk", "tab:orange"))):
        for k in range(3):
            ax = axes[r, k]
            ax.plot(times, np.asarray(angles[seg])[:, k], color=color, lw=1.3, label=seg)
            _shade(ax, times, valid)
            ax.set_title(f"{seg}: {PELVIS_TRUNK_AXES[seg][k]}", fontsize=9)
            ax.set_ylabel("deg")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="best")
    for k in range(3):
        axes[-1, k].set_xlabel("time (s)")
    fig.suptitle("pelvis (against the floor, along the trial's mean heading) and trunk (against the pelvis)")
    return _save_or_return(fig, path)


def plot_gait_cycles(path: Path | None, normalised: Mapping[str, Mapping[str, np.ndarray]]):
    """Hip, knee and ankle angles over the gait cycle (0-100 %, foot strike to foot strike): each
    side's mean over its strides with a ±1 SD band, left red, right green.

    Args:
        path: the PNG; None returns the figure.
        normalised: side -> joint (``left_knee`` ...) -> (cycles, 101, 3) degrees.
    """
    plt = _plt()
    fig, axes = plt.subplots(3, 3, figsize=(12, 8), dpi=110, sharex=True)
    pct = np.linspace(0, 100, 101)
    for r, joint in enumerate(("hip", "knee", "ankle")):
        for k in range(3):
            ax = axes[r, k]
            for side, color in (("left", "tab:red"), ("right", "tab:green")):
                a = normalised.get(side, {}).get(f"{side}_{joint}")
                if a is None:
                    continue
                a = a[np.isfinite(a[:, :, k]).all(1)]
                if not len(a):
                    continue
                m, sd = a[:, :, k].mean(0), a[:, :, k].std(0)
                ax.plot(pct, m, color=color, lw=1.4, label=f"{side} (n = {len(a)})")
                ax.fill_between(pct, m - sd, m + sd, color=color, alpha=0.2, lw=0)
            ax.set_title(f"{joint}: {ANGLE_AXES[joint][k]}", fontsize=9)
            ax.set_ylabel("deg")
            ax.grid(alpha=0.3)
            if ax.get_lines():
                ax.legend(fontsize=7, loc="best")
    for k in range(3):
        axes[-1, k].set_xlabel("% gait cycle (foot strike to foot strike)")
    fig.suptitle("joint angles over the gait cycle: mean ± 1 SD of each side's strides")
    return _save_or_return(fig, path)


def plot_joint_panels(path: Path | None, times: np.ndarray, joints: np.ndarray, names: Sequence[str] = JOINTS,
                      truth: np.ndarray | None = None, valid: np.ndarray | None = None):
    """Each joint centre's x, y, z over time, one panel per joint (metres; truth dashed).

    Args:
        path: the PNG; None returns the figure.
        joints: (T, J, 3) metres; truth the same, optional; valid (T,) optional.
    """
    plt = _plt()
    J = len(names)
    ncol = 2
    nrow = (J + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(11, 1.9 * nrow), dpi=100, sharex=True, squeeze=False)
    for j, n in enumerate(names):
        ax = axes[j // ncol, j % ncol]
        for a, (axis, color) in enumerate(zip("xyz", ("tab:blue", "tab:orange", "tab:purple"))):
            ax.plot(times, joints[:, j, a], color=color, lw=1.1, label=axis)
            if truth is not None:
                ax.plot(times, truth[:, j, a], color=color, lw=0.8, ls="--", label=f"{axis} truth")
        _shade(ax, times, valid)
        ax.set_title(n, fontsize=9)
        ax.set_ylabel("m")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=3 if truth is None else 6, loc="best")
    for j in range(J, nrow * ncol):
        axes[j // ncol, j % ncol].axis("off")
    for k in range(ncol):
        axes[-1, k].set_xlabel("time (s)")
    fig.suptitle("joint centres, world frame (x, y horizontal, z up)" + (" — dashed: truth" if truth is not None else ""))
    return _save_or_return(fig, path)


def plot_knee_angles(path: Path, times: np.ndarray, angles: Mapping[str, np.ndarray],
                     truth: Mapping[str, np.ndarray] | None = None) -> Path:
    """Knee flexion / adduction / rotation (degrees) for both sides; truth dashed when given."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2), dpi=110)
    labels = ("flexion", "adduction", "rotation")
    for side, color in (("left", "tab:red"), ("right", "tab:green")):
        key = f"{side}_knee"
        if key not in angles:
            continue
        for k in range(3):
            axes[k].plot(times, angles[key][:, k], color=color, label=side)
            if truth is not None and key in truth:
                axes[k].plot(times, truth[key][:, k], color=color, ls="--", lw=0.9, label=f"{side} truth")
    for k in range(3):
        axes[k].set_title(f"knee {labels[k]} (deg)")
        axes[k].set_xlabel("time (s)")
        axes[k].grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str] | None = None,
                   floatfmt: str = "{:.3g}") -> str:
    """A GitHub Markdown table from a list of dicts.

    Rows need not share their keys: an evaluation's table, for instance, has joint rows with
    millimetre columns and angle rows that add ``MAE (deg)`` and ``CMC``.

    Args:
        rows: one dict per row, column name -> value.
        columns: the columns, in order; default the union of the rows' keys in order of first
            appearance (the first row's keys, then any new key of the second row, ...).
        floatfmt: format of a finite float.

    Returns:
        The table as text ("" without rows). A missing key gives an empty cell; NaN, infinity
        and None give "—".
    """
    if not rows:
        return ""
    cols = list(columns) if columns is not None else list(dict.fromkeys(k for r in rows for k in r))

    def fmt(v: Any) -> str:
        if v is None:
            return "—"
        if isinstance(v, float):
            return "—" if not np.isfinite(v) else floatfmt.format(v)
        return str(v)

    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(fmt(r[c]) if c in r else "" for c in cols) + " |" for r in rows]
    return "\n".join(out)
