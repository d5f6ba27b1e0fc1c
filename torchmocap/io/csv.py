"""Long-format CSV files: joint centres and joint angles.

Convention:
    One row per (frame, joint), frame-major. Joint centres are
    ``frame,time,joint,x,y,z`` in metres (world frame, Z up); joint angles are
    ``frame,time,joint,flexion,adduction,rotation`` in degrees. ``frame`` counts from 0 and
    ``time`` is in seconds. A missing value (NaN) is written as an empty field and read back as
    NaN. A run's joint-centre file ends with a ``flags`` column: the frame's quality flags
    (``check`` or ``check:camera``, ``;``-separated; empty for a frame without flags). Writers accept numpy arrays or torch tensors; readers return float64 numpy arrays.
"""
from __future__ import annotations

import csv as _csv
import math
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import TorchmocapError

__all__ = [
    "JOINT_CENTER_COLUMNS",
    "ANGLE_COLUMNS",
    "write_joint_centers_csv",
    "read_joint_centers_csv",
    "read_frame_flags_csv",
    "FLAGS_COLUMN",
    "write_angles_csv",
    "read_angles_csv",
    "write_angle_rows",
]

JOINT_CENTER_COLUMNS = ("frame", "time", "joint", "x", "y", "z")
FLAGS_COLUMN = "flags"
"""The optional last column of a run's ``joint_centers.csv``: why the frame is flagged."""
ANGLE_COLUMNS = ("frame", "time", "joint", "flexion", "adduction", "rotation")


def to_numpy(x, name: str) -> np.ndarray:
    """(…) tensor or array -> float64 numpy array (detached, on the CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TorchmocapError(f"{name}: expected a numeric array, got {type(x).__name__}") from err


def _fmt(v: float) -> str:
    return "" if not math.isfinite(v) else repr(float(v))


def _check_tkn(values, times, names, path, what: str):
    values = to_numpy(values, what)
    times = to_numpy(times, "times")
    names = [str(n) for n in names]
    if values.ndim != 3 or values.shape[2] != 3:
        raise TorchmocapError(f"{path}: {what}: expected shape (T, J, 3), got {values.shape}")
    if times.shape != (values.shape[0],):
        raise TorchmocapError(f"{path}: times: expected shape ({values.shape[0]},), got {times.shape}")
    if len(names) != values.shape[1]:
        raise TorchmocapError(f"{path}: expected {values.shape[1]} joint names, got {len(names)}")
    return values, times, names


def _write_long(path, columns, values, times, names, flags: Sequence[str] | None = None):
    with open(path, "w", newline="") as fh:
        w = _csv.writer(fh)
        w.writerow(columns if flags is None else (*columns, FLAGS_COLUMN))
        for t in range(values.shape[0]):
            extra = [] if flags is None else [flags[t]]
            for j, name in enumerate(names):
                w.writerow([t, _fmt(times[t]), name, *(_fmt(v) for v in values[t, j]), *extra])


def _read_rows(path, columns):
    """The header's columns (``columns``, optionally followed by :data:`FLAGS_COLUMN`) and the rows."""
    path = Path(path)
    if not path.is_file():
        raise TorchmocapError(f"{path}: file not found")
    with open(path, newline="") as fh:
        r = _csv.reader(fh)
        header = next(r, None)
        got = None if header is None else tuple(h.strip() for h in header)
        if got not in (columns, (*columns, FLAGS_COLUMN)):
            raise TorchmocapError(f"{path}: expected header {','.join(columns)}[,{FLAGS_COLUMN}], got {header}")
        rows = [row for row in r if row]
    for k, row in enumerate(rows):
        if len(row) != len(got):
            raise TorchmocapError(f"{path}: line {k + 2}: expected {len(got)} fields, got {len(row)}")
    return got, rows


def _read_long(path, columns):
    path = Path(path)
    _, rows = _read_rows(path, columns)
    names: list[str] = []
    frames: dict[int, float] = {}
    for k, row in enumerate(rows):
        if row[2] not in names:
            names.append(row[2])
    index = {n: i for i, n in enumerate(names)}
    parsed = []
    for k, row in enumerate(rows):
        try:
            f = int(row[0])
            vals = [float(v) if v.strip() else math.nan for v in (row[1], row[3], row[4], row[5])]
        except ValueError as err:
            raise TorchmocapError(f"{path}: line {k + 2}: {err}") from err
        frames.setdefault(f, vals[0])
        parsed.append((f, index[row[2]], vals[1:]))
    order = sorted(frames)
    pos = {f: i for i, f in enumerate(order)}
    values = np.full((len(order), len(names), 3), np.nan)
    for f, j, v in parsed:
        values[pos[f], j] = v
    times = np.array([frames[f] for f in order], dtype=np.float64)
    return values, times, names


def write_joint_centers_csv(path, centers, times, joint_names: Sequence[str],
                            flags: Sequence[str] | None = None) -> None:
    """Write joint centres as ``frame,time,joint,x,y,z`` (and ``flags`` when given).

    Args:
        path: output file.
        centers: (T, J, 3) joint centres in metres, NaN = missing.
        times: (T,) seconds.
        joint_names: J names.
        flags: (T,) per frame, why it is flagged (e.g. ``iou:cam03;jump``; empty when it is
            not), repeated on each of its rows; None: no such column.
    """
    values, times, names = _check_tkn(centers, times, joint_names, path, "centers")
    if flags is not None and len(flags) != values.shape[0]:
        raise TorchmocapError(f"{path}: flags: expected {values.shape[0]} entries, got {len(flags)}")
    _write_long(path, JOINT_CENTER_COLUMNS, values, times, names, None if flags is None else [str(f) for f in flags])


def read_joint_centers_csv(path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read a ``frame,time,joint,x,y,z`` file (a trailing ``flags`` column is allowed).

    Returns:
        (centers (T, J, 3) metres with NaN gaps, times (T,), joint names (J) in first-seen order).
    """
    return _read_long(path, JOINT_CENTER_COLUMNS)


def read_frame_flags_csv(path) -> list[str]:
    """The per-frame ``flags`` column of a joint-centre file, in frame order (all empty when the
    file has no such column)."""
    got, rows = _read_rows(path, JOINT_CENTER_COLUMNS)
    out: dict[int, str] = {}
    for k, row in enumerate(rows):
        try:
            f = int(row[0])
        except ValueError as err:
            raise TorchmocapError(f"{path}: line {k + 2}: {err}") from err
        out.setdefault(f, row[len(JOINT_CENTER_COLUMNS)] if len(got) > len(JOINT_CENTER_COLUMNS) else "")
    return [out[f] for f in sorted(out)]


def write_angles_csv(path, angles, times, joint_names: Sequence[str]) -> None:
    """Write joint angles as ``frame,time,joint,flexion,adduction,rotation``.

    Args:
        path: output file.
        angles: (T, K, 3) degrees (flexion, adduction, rotation), NaN = missing.
        times: (T,) seconds.
        joint_names: K names.
    """
    values, times, names = _check_tkn(angles, times, joint_names, path, "angles")
    _write_long(path, ANGLE_COLUMNS, values, times, names)


def read_angles_csv(path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read a ``frame,time,joint,flexion,adduction,rotation`` file.

    Returns:
        (angles (T, K, 3) degrees with NaN gaps, times (T,), joint names (K)).
    """
    return _read_long(path, ANGLE_COLUMNS)


def write_angle_rows(path, rows: Iterable[tuple]) -> None:
    """Write ``(frame, time, joint, flexion, adduction, rotation)`` rows as the angles CSV."""
    with open(path, "w", newline="") as fh:
        w = _csv.writer(fh)
        w.writerow(ANGLE_COLUMNS)
        for frame, time, joint, *vals in rows:
            w.writerow([int(frame), _fmt(time), joint, *(_fmt(v) for v in vals)])
