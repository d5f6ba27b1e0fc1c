"""OpenSim MOT (storage) files for joint angles.

Convention:
    Header ``<name>``, ``version=1``, ``nRows``, ``nColumns``, ``inDegrees=yes``,
    ``endheader``, then a tab-separated table with the columns ``time`` and, for each joint,
    ``<joint>_flexion``, ``<joint>_adduction``, ``<joint>_rotation`` (degrees). Missing values
    are written as ``NaN`` (OpenSim's storage reader parses it; an empty field would shift the
    whitespace-separated columns) and read back as NaN.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import TorchmocapError
from .csv import to_numpy

__all__ = ["write_mot", "read_mot", "write_opensim_mot", "read_mot_columns", "opensim_coordinates", "ANGLE_SUFFIXES"]

ANGLE_SUFFIXES = ("flexion", "adduction", "rotation")


def _fmt(v: float) -> str:
    return "NaN" if not math.isfinite(v) else f"{v:.8f}"


def write_mot(path, angles, times, joint_names: Sequence[str], name: str | None = None) -> None:
    """Write joint angles as an OpenSim MOT file.

    Args:
        path: output file.
        angles: (T, K, 3) degrees (flexion, adduction, rotation), NaN = missing.
        times: (T,) seconds.
        joint_names: K names (e.g. ``left_knee``).
        name: the first header line, default the file name's stem.
    """
    a = to_numpy(angles, "angles")
    t = to_numpy(times, "times")
    names = [str(n) for n in joint_names]
    if a.ndim != 3 or a.shape[2] != 3:
        raise TorchmocapError(f"{path}: angles: expected shape (T, K, 3), got {a.shape}")
    if t.shape != (a.shape[0],):
        raise TorchmocapError(f"{path}: times: expected shape ({a.shape[0]},), got {t.shape}")
    if len(names) != a.shape[1]:
        raise TorchmocapError(f"{path}: expected {a.shape[1]} joint names, got {len(names)}")
    if not np.isfinite(t).all():
        raise TorchmocapError(f"{path}: times must be finite")
    columns = ["time"] + [f"{j}_{s}" for j in names for s in ANGLE_SUFFIXES]
    lines = [
        name or Path(path).stem,
        "version=1",
        f"nRows={a.shape[0]}",
        f"nColumns={len(columns)}",
        "inDegrees=yes",
        "endheader",
        "\t".join(columns),
    ]
    flat = a.reshape(a.shape[0], -1)
    for k in range(a.shape[0]):
        lines.append("\t".join([f"{t[k]:.8f}"] + [_fmt(v) for v in flat[k]]))
    Path(path).write_text("\n".join(lines) + "\n")


def read_mot(path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read an OpenSim MOT file written by :func:`write_mot` (or any with the same columns).

    Returns:
        (angles (T, K, 3) degrees with NaN gaps, times (T,), joint names (K)); joints whose
        three columns are not all present are ignored.

    Raises:
        TorchmocapError: without ``endheader``, without a ``time`` column, with ragged rows,
            or with ``inDegrees=no``.
    """
    path = Path(path)
    if not path.is_file():
        raise TorchmocapError(f"{path}: file not found")
    lines = path.read_text().splitlines()
    try:
        end = next(i for i, ln in enumerate(lines) if ln.strip().lower() == "endheader")
    except StopIteration:
        raise TorchmocapError(f"{path}: no 'endheader' line; not an OpenSim MOT file") from None
    header = {k.strip().lower(): v.strip() for k, _, v in (ln.partition("=") for ln in lines[:end]) if _}
    if header.get("indegrees", "yes").lower() != "yes":
        raise TorchmocapError(f"{path}: inDegrees={header['indegrees']}; only degrees are supported")
    columns = lines[end + 1].split()
    if not columns or columns[0] != "time":
        raise TorchmocapError(f"{path}: expected a 'time' first column, got {columns[:1]}")
    rows = []
    for k, ln in enumerate(lines[end + 2:], start=end + 3):
        if not ln.strip():
            continue
        f = ln.split()
        if len(f) != len(columns):
            raise TorchmocapError(f"{path}: line {k}: expected {len(columns)} values, got {len(f)}")
        try:
            rows.append([float(v) for v in f])  # float() reads "NaN"
        except ValueError as err:
            raise TorchmocapError(f"{path}: line {k}: {err}") from err
    table = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(columns))
    index = {c: i for i, c in enumerate(columns)}
    names = []
    for c in columns[1:]:
        j = c.rsplit("_", 1)[0]
        if j not in names and all(f"{j}_{s}" in index for s in ANGLE_SUFFIXES):
            names.append(j)
    cols = [index[f"{j}_{s}"] for j in names for s in ANGLE_SUFFIXES]
    angles = table[:, cols].reshape(len(rows), len(names), 3)
    return angles, table[:, 0].copy(), names


def opensim_coordinates() -> dict:
    """The shipped mapping from our joint angles to an OpenSim model's coordinates
    (``torchmocap/data/opensim_coordinates.json``): ``model``, ``note`` and ``coordinates``, a list
    of ``{"coordinate", "joint", "angle" (flexion | adduction | rotation), "sign"}``."""
    import json
    from importlib import resources

    return json.loads(resources.files("torchmocap").joinpath("data/opensim_coordinates.json").read_text())


def write_opensim_mot(path, angles: dict, times, name: str | None = None) -> list[str]:
    """Write joint angles as an OpenSim coordinates file, each column named after the model's
    coordinate (:func:`opensim_coordinates`: ``hip_flexion_r``, ``knee_angle_r``, ...), so that
    it loads as a motion of that model.

    Args:
        path: output file.
        angles: joint name -> (T, 3) degrees (flexion, adduction, rotation); joints the mapping
            names but ``angles`` lacks are left out.
        times: (T,) seconds.
        name: the first header line, default the file name's stem.

    Returns:
        The coordinate columns written, in order.
    """
    t = to_numpy(times, "times")
    cols, data = [], []
    for c in opensim_coordinates()["coordinates"]:
        if c["joint"] in angles:
            a = to_numpy(angles[c["joint"]], f"angles[{c['joint']}]")
            if a.shape != (t.shape[0], 3):
                raise TorchmocapError(f"{path}: angles[{c['joint']}]: expected shape ({t.shape[0]}, 3), got {a.shape}")
            cols.append(c["coordinate"])
            data.append(float(c["sign"]) * a[:, ANGLE_SUFFIXES.index(c["angle"])])
    if not cols:
        raise TorchmocapError(f"{path}: none of the joints {sorted(angles)} has an OpenSim coordinate")
    if not np.isfinite(t).all():
        raise TorchmocapError(f"{path}: times must be finite")
    columns = ["time", *cols]
    lines = [name or Path(path).stem, "version=1", f"nRows={t.shape[0]}", f"nColumns={len(columns)}",
             "inDegrees=yes", "endheader", "\t".join(columns)]
    table = np.stack(data, axis=1)
    for k in range(t.shape[0]):
        lines.append("\t".join([f"{t[k]:.8f}"] + [_fmt(v) for v in table[k]]))
    Path(path).write_text("\n".join(lines) + "\n")
    return cols


def read_mot_columns(path) -> tuple[np.ndarray, list[str]]:
    """Any MOT/STO table: (T, K) values and the K column names (``time`` first)."""
    path = Path(path)
    lines = path.read_text().splitlines()
    try:
        end = next(i for i, ln in enumerate(lines) if ln.strip().lower() == "endheader")
    except StopIteration:
        raise TorchmocapError(f"{path}: no 'endheader' line; not an OpenSim MOT file") from None
    columns = lines[end + 1].split()
    rows = [[float(v) for v in ln.split()] for ln in lines[end + 2:] if ln.strip()]
    if any(len(r) != len(columns) for r in rows):
        raise TorchmocapError(f"{path}: ragged rows")
    return np.asarray(rows, dtype=np.float64).reshape(len(rows), len(columns)), columns
