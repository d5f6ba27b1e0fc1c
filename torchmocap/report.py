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
    if len(series) <= 12:
        ax.legend(fontsize=7, ncol=min(len(series), 4))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_joint_trajectories(path: Path, times: np.ndarray, joints: np.ndarray,
                            names: Sequence[str] = JOINTS, truth: np.ndarray | None = None) -> Path:
    """x, y, z of every joint over time, (T, J, 3) in metres; truth dashed when given."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), dpi=110, sharex=True)
    cmap = plt.get_cmap("tab20")
    for a, axis in enumerate("xyz"):
        ax = axes[a]
        for j, n in enumerate(names):
            ax.plot(times, joints[:, j, a], color=cmap(j % 20), lw=1.1, label=n if a == 0 else None)
            if truth is not None:
                ax.plot(times, truth[:, j, a], color=cmap(j % 20), lw=0.8, ls="--")
        ax.set_ylabel(f"{axis} (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6, ncol=5, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("joint centres" + (" (dashed: truth)" if truth is not None else ""))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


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
