"""TOML calibrations: Pose2Sim / Anipose (read and write) and caliscope (read).

Pose2Sim / Anipose layout (one table per camera, plus an optional ``[metadata]`` table)::

    [cam_01]
    name = "cam01"
    size = [1088.0, 1920.0]            # width, height in pixels
    matrix = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    distortions = [k1, k2, p1, p2]     # OpenCV order; 4, 5, 8, 12 or 14 values
    rotation = [rx, ry, rz]            # Rodrigues vector, world-to-camera
    translation = [tx, ty, tz]         # world-to-camera, metres
    fisheye = false

caliscope layout (``[cameras.<port>]`` tables): ``rotation`` is a 3x3 world-to-camera matrix
(checked by projection, see ``docs/calibration.md``), ``translation`` in metres,
``matrix``, ``distortions``, ``size``; cameras are named ``port_<port>`` like caliscope's
recordings (``port_0.mp4``...). Cameras with ``ignore = true`` are skipped with a warning.

TOML is read with the standard library's ``tomllib`` (Python >= 3.11, ``tomli`` before) and
written by hand (the layout is small and fixed; no extra dependency).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..cameras import CameraRig
from ..errors import CalibrationError
from ._common import CameraRecord, as_array, as_dist, as_size, build_rig, matrix_to_rodrigues, rig_to_records, rodrigues_to_matrix

try:  # Python >= 3.11
    import tomllib as _toml
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as _toml  # type: ignore[no-redef]


def load_toml(path: str | Path) -> dict:
    """Parse a TOML file, raising CalibrationError naming it when it is not valid TOML."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return _toml.load(f)
    except _toml.TOMLDecodeError as e:
        raise CalibrationError(f"{path}: not valid TOML ({e})") from None
    except UnicodeDecodeError as e:
        raise CalibrationError(f"{path}: not a text TOML file ({e})") from None


def is_caliscope(data: dict) -> bool:
    """Whether parsed TOML is a caliscope camera array (a ``[cameras.<port>]`` table of cameras)."""
    cams = data.get("cameras")
    return isinstance(cams, dict) and bool(cams) and all(
        isinstance(v, dict) and "matrix" in v for v in cams.values()
    )


def _get(table: dict, key: str, where: str) -> Any:
    if key not in table:
        raise CalibrationError(f"{where}: missing key {key!r}")
    return table[key]


def _intrinsics(table: dict, where: str) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    K = as_array(_get(table, "matrix", where), (3, 3), "matrix", where)
    dist = as_dist(table.get("distortions", []), where)
    size = as_size(_get(table, "size", where), where)
    return K, dist, size


# ---------------------------------------------------------------------------- Pose2Sim / Anipose
def parse_pose2sim(data: dict, source: str) -> CameraRig:
    """Cameras of a parsed Pose2Sim/Anipose TOML (every table but ``metadata``), in file order."""
    records: list[CameraRecord] = []
    warnings: list[str] = []
    for key, table in data.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        name = str(table.get("name", key))
        where = f"{source}: camera {name!r}"
        if "matrix" not in table:
            raise CalibrationError(f"{where}: table [{key}] has no 'matrix'; not a Pose2Sim/Anipose camera")
        if bool(table.get("fisheye", False)):
            raise CalibrationError(f"{where}: fisheye = true is not supported (pinhole + Brown-Conrady only)")
        K, dist, size = _intrinsics(table, where)
        rvec = as_array(_get(table, "rotation", where), (3,), "rotation (Rodrigues vector)", where)
        if not np.all(np.isfinite(rvec)):
            raise CalibrationError(f"{where}: rotation has non-finite values {rvec.tolist()}")
        t = as_array(_get(table, "translation", where), (3,), "translation", where)
        records.append(CameraRecord(name, K, rodrigues_to_matrix(rvec), t, dist, size, {"key": key}))
    if not records:
        raise CalibrationError(f"{source}: no camera tables (with 'matrix') found")
    meta = {"metadata": data["metadata"]} if isinstance(data.get("metadata"), dict) else {}
    return build_rig(records, source, "pose2sim", warnings, meta)


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        raise CalibrationError(f"cannot write non-finite value {x} to TOML")
    return repr(float(x))


def _vec(v: np.ndarray) -> str:
    return "[" + ", ".join(_fmt(x) for x in np.asarray(v).reshape(-1)) + "]"


def _str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def write_pose2sim(rig: CameraRig, path: str | Path) -> None:
    """Write a rig as a Pose2Sim/Anipose TOML (tables ``[cam_01]``, ``[cam_02]``...).

    Floats are written with ``repr`` (shortest round-trip form), so a read back is exact up to
    the Rodrigues conversion (~1e-15).
    """
    lines: list[str] = []
    for i, r in enumerate(rig_to_records(rig)):
        lines += [
            f"[cam_{i + 1:02d}]",
            f"name = {_str(r.name)}",
            f"size = [{float(r.size[0])!r}, {float(r.size[1])!r}]",
            "matrix = [" + ", ".join(_vec(row) for row in r.K) + "]",
            f"distortions = {_vec(r.dist)}",
            f"rotation = {_vec(matrix_to_rodrigues(r.R))}",
            f"translation = {_vec(r.t)}",
            "fisheye = false",
            "",
        ]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    Path(path).write_text("\n".join(lines), encoding="utf-8")


# ---------------------------------------------------------------------------- caliscope
def parse_caliscope(data: dict, source: str) -> CameraRig:
    """Cameras of a parsed caliscope ``camera_array.toml`` (sorted by port)."""
    records: list[CameraRecord] = []
    warnings: list[str] = []

    def port_key(k: str) -> tuple[int, Any]:
        return (0, int(k)) if str(k).lstrip("-").isdigit() else (1, str(k))

    cams = data["cameras"]
    for key in sorted(cams, key=port_key):
        table = cams[key]
        port = table.get("cam_id", table.get("port", key))
        name = f"port_{port}"
        where = f"{source}: camera {name!r}"
        if bool(table.get("ignore", False)):
            warnings.append(f"{where}: ignore = true, camera skipped")
            continue
        K, dist, size = _intrinsics(table, where)
        if "rotation" not in table or "translation" not in table:
            raise CalibrationError(f"{where}: no extrinsics (rotation/translation); run caliscope's extrinsic calibration")
        R = as_array(table["rotation"], (3, 3), "rotation (3x3 matrix)", where)
        t = as_array(table["translation"], (3,), "translation", where)
        extra = {k: table[k] for k in ("rotation_count", "error", "grid_count") if k in table}
        records.append(CameraRecord(name, K, R, t, dist, size, extra))
    return build_rig(records, source, "caliscope", warnings)
