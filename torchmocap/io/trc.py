"""OpenSim TRC marker files (joint centres written as markers).

Convention:
    OpenSim is Y up. By default (``up="y"``) the writer turns our Z-up world into OpenSim's
    frame with the proper rotation (x, y, z) -> (x, z, -y), and the reader turns it back; with
    ``up="z"`` coordinates are written as they are. Units are metres (``"m"``) or millimetres
    (``"mm"``) in the file; arrays in and out of this module are always metres. ``Frame#``
    counts from 1. Missing values (NaN) are written as empty fields, which OpenSim reads as
    missing markers, and read back as NaN.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import TorchmocapError
from .csv import to_numpy

__all__ = ["write_trc", "read_trc", "Z_UP_TO_Y_UP"]

Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation taking our Z-up world to a Y-up frame: (x, y, z) -> (x, z, -y)."""

_SCALE = {"m": 1.0, "mm": 1000.0}


def _fmt(v: float) -> str:
    return "" if not math.isfinite(v) else f"{v:.6f}"


def write_trc(
    path,
    centers,
    rate: float,
    marker_names: Sequence[str],
    units: str = "m",
    up: str = "y",
    times=None,
) -> None:
    """Write joint centres as a TRC marker file.

    Args:
        path: output file.
        centers: (T, J, 3) positions in metres (world, Z up), NaN = missing.
        rate: frame rate in Hz (``DataRate``).
        marker_names: J names.
        units: "m" or "mm", the units written in the file.
        up: "y" to convert to OpenSim's Y-up frame, "z" to keep our Z-up world.
        times: (T,) seconds, default ``frame / rate``.
    """
    x = to_numpy(centers, "centers")
    names = [str(n) for n in marker_names]
    if x.ndim != 3 or x.shape[2] != 3:
        raise TorchmocapError(f"{path}: centers: expected shape (T, J, 3), got {x.shape}")
    if len(names) != x.shape[1]:
        raise TorchmocapError(f"{path}: expected {x.shape[1]} marker names, got {len(names)}")
    if units not in _SCALE:
        raise TorchmocapError(f"{path}: units must be 'm' or 'mm', got {units!r}")
    if up not in ("y", "z"):
        raise TorchmocapError(f"{path}: up must be 'y' or 'z', got {up!r}")
    if not rate > 0:
        raise TorchmocapError(f"{path}: rate must be positive, got {rate}")
    n_t, n_j = x.shape[:2]
    t = np.arange(n_t) / rate if times is None else to_numpy(times, "times")
    if t.shape != (n_t,):
        raise TorchmocapError(f"{path}: times: expected shape ({n_t},), got {t.shape}")
    if up == "y":
        x = x @ Z_UP_TO_Y_UP.T
    x = x * _SCALE[units]
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{Path(path).name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate:g}\t{rate:g}\t{n_t}\t{n_j}\t{units}\t{rate:g}\t1\t{n_t}",
        "Frame#\tTime\t" + "\t".join(n + "\t\t" for n in names).rstrip("\t"),
        "\t\t" + "\t".join(f"X{k}\tY{k}\tZ{k}" for k in range(1, n_j + 1)),
        "",
    ]
    for f in range(n_t):
        vals = "\t".join(_fmt(v) for v in x[f].reshape(-1))
        lines.append(f"{f + 1}\t{t[f]:.6f}\t{vals}")
    Path(path).write_text("\n".join(lines) + "\n")


def read_trc(path, up: str = "y") -> dict:
    """Read a TRC marker file.

    Args:
        path: the TRC file.
        up: "y" if the file is Y up (converted back to our Z-up world), "z" if it is Z up.

    Returns:
        dict with ``points`` (T, J, 3) metres (NaN gaps), ``names`` (J), ``rate`` (Hz),
        ``times`` (T,), ``frames`` (T,) the ``Frame#`` column, ``units`` of the file.
    """
    path = Path(path)
    if not path.is_file():
        raise TorchmocapError(f"{path}: file not found")
    lines = path.read_text().splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise TorchmocapError(f"{path}: not a TRC file (first line {lines[:1]})")
    keys = lines[1].split("\t")
    vals = lines[2].split("\t")
    head = dict(zip((k.strip() for k in keys), (v.strip() for v in vals)))
    try:
        rate = float(head["DataRate"])
        n_j = int(head["NumMarkers"])
        units = head.get("Units", "m")
    except (KeyError, ValueError) as err:
        raise TorchmocapError(f"{path}: bad TRC header {head}") from err
    if units not in _SCALE:
        raise TorchmocapError(f"{path}: Units must be 'm' or 'mm', got {units!r}")
    names = [n.strip() for n in lines[3].split("\t")[2:] if n.strip()]
    if len(names) != n_j:
        raise TorchmocapError(f"{path}: NumMarkers is {n_j} but the header names {len(names)} markers")
    frames, times, data = [], [], []
    for k, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        fields = line.split("\t")
        fields += [""] * (2 + 3 * n_j - len(fields))
        if len(fields) != 2 + 3 * n_j:
            raise TorchmocapError(f"{path}: line {k}: expected {2 + 3 * n_j} fields, got {len(fields)}")
        try:
            frames.append(int(fields[0]))
            times.append(float(fields[1]))
            data.append([float(v) if v.strip() else math.nan for v in fields[2:]])
        except ValueError as err:
            raise TorchmocapError(f"{path}: line {k}: {err}") from err
    x = np.asarray(data, dtype=np.float64).reshape(len(data), n_j, 3) / _SCALE[units]
    if up == "y":
        x = x @ Z_UP_TO_Y_UP  # inverse rotation: row-vectors times R
    elif up != "z":
        raise TorchmocapError(f"{path}: up must be 'y' or 'z', got {up!r}")
    return {
        "points": x,
        "names": names,
        "rate": rate,
        "times": np.asarray(times),
        "frames": np.asarray(frames),
        "units": units,
    }
