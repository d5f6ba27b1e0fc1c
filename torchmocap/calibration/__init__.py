"""Calibration readers, writers and checks.

Formats (see ``docs/calibration.md``):

==========================  ==================================  ===========
format                      files                               read/write
==========================  ==================================  ===========
Pose2Sim / Anipose TOML     ``*.toml`` (Rodrigues rotation)     read, write
caliscope TOML              ``*.toml`` with ``[cameras.<port>]`` read
Qualisys QCA XML            ``*.qca.txt``, ``*.qca``, ``*.xml``   read
OpenCV FileStorage          ``*.yaml``, ``*.yml``, ``*.json``     read, write
EasyMocap                   ``intri.yml`` + ``extri.yml``        read
==========================  ==================================  ===========

Every reader returns a float64 :class:`~torchmocap.cameras.CameraRig` in the OpenCV convention
(world-to-camera, metres); conventions are converted here, at the edge.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Callable

from ..cameras import CameraRig
from ..errors import CalibrationError
from .easymocap import EXTRI, INTRI, read_easymocap
from .media import match_media
from .opencv import read_opencv, write_opencv
from .qualisys import read_qualisys
from .toml_formats import is_caliscope, load_toml, parse_caliscope, parse_pose2sim, write_pose2sim

__all__ = [
    "read_calibration", "write_calibration", "find_calibration", "match_media",
    "cli_calib_convert", "cli_calib_show", "WRITE_FORMATS",
]

#: Formats :func:`write_calibration` knows, and the suffixes that select them.
WRITE_FORMATS = {"pose2sim": (".toml",), "opencv": (".yaml", ".yml", ".json")}
_FMT_ALIASES = {"toml": "pose2sim", "anipose": "pose2sim", "pose2sim": "pose2sim",
                "opencv": "opencv", "yaml": "opencv", "yml": "opencv", "json": "opencv"}


def _read_toml(path: Path) -> CameraRig:
    data = load_toml(path)
    if is_caliscope(data):
        return parse_caliscope(data, str(path))
    return parse_pose2sim(data, str(path))


def _looks_like_xml(path: Path) -> bool:
    try:
        head = path.read_bytes()[:256].lstrip()
    except OSError:
        return False
    return head.startswith(b"<")


def _reader_for(path: Path) -> Callable[[Path], CameraRig]:
    name = path.name.lower()
    if path.is_dir() or name in (INTRI, EXTRI):
        return read_easymocap
    if name.endswith(".toml"):
        return _read_toml
    if name.endswith((".qca.txt", ".qca", ".xml")):
        return read_qualisys
    if name.endswith((".yaml", ".yml", ".json")):
        return read_opencv
    if name.endswith(".txt") and _looks_like_xml(path):
        return read_qualisys
    raise CalibrationError(
        f"{path}: unknown calibration format (expected .toml, .qca.txt/.qca/.xml, .yaml/.yml/.json, "
        f"or an EasyMocap {INTRI} + {EXTRI} folder)"
    )


def read_calibration(path: str | Path, validate: bool = True) -> CameraRig:
    """Read a calibration file of any supported format.

    Args:
        path: the file; for EasyMocap, ``intri.yml``, ``extri.yml`` or the folder holding them.
            A capture folder holding one calibration file (:func:`find_calibration`) works too.
        validate: check every camera (:meth:`CameraRig.validate`); invalid cameras raise.

    Returns:
        a float64 :class:`CameraRig`; ``rig.meta`` holds ``format``, ``source`` and ``warnings``
        (non-fatal problems, e.g. an image size guessed from the principal point).

    Raises:
        CalibrationError: naming the file (and the camera when known) for a missing, unreadable
            or garbled file, a missing key, or an invalid camera.
    """
    path = Path(path)
    if not path.exists():
        raise CalibrationError(f"{path}: calibration file not found")
    if path.is_dir() and not ((path / INTRI).is_file() or (path / EXTRI).is_file()):
        path = find_calibration(path)
    reader = _reader_for(path)
    try:
        rig = reader(path)
    except CalibrationError:
        raise
    except Exception as e:  # a parser bug or a garbled file: name the file, keep the cause
        raise CalibrationError(f"{path}: cannot read calibration ({type(e).__name__}: {e})") from e
    if validate:
        source = rig.meta.get("source", str(path))
        rig.meta["warnings"] = list(rig.meta.get("warnings", [])) + rig.validate(source=source)
    return rig


def write_calibration(rig: CameraRig, path: str | Path, fmt: str | None = None) -> Path:
    """Write a rig as Pose2Sim TOML or OpenCV FileStorage YAML/JSON.

    Args:
        rig: the cameras (validated before writing).
        path: the output file.
        fmt: ``"pose2sim"`` (alias ``"toml"``) or ``"opencv"`` (``"yaml"``, ``"json"``); default
            from the suffix (``.toml`` / ``.yaml``, ``.yml``, ``.json``). OpenCV files are YAML or
            JSON according to the suffix.

    Returns:
        the path written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if fmt is None:
        fmt = next((f for f, sfx in WRITE_FORMATS.items() if suffix in sfx), None)
        if fmt is None:
            raise CalibrationError(
                f"{path}: cannot tell the format from the suffix {suffix!r}; use .toml, .yaml, .yml or .json"
            )
    key = _FMT_ALIASES.get(fmt.lower())
    if key is None:
        raise CalibrationError(f"{path}: unknown calibration format {fmt!r}; known: {sorted(_FMT_ALIASES)}")
    if key == "opencv" and suffix not in WRITE_FORMATS["opencv"]:
        raise CalibrationError(f"{path}: OpenCV FileStorage files must end in .yaml, .yml or .json")
    rig.validate(source=str(path))
    if key == "pose2sim":
        write_pose2sim(rig, path)
    else:
        write_opencv(rig, path)
    return path


def _candidates(folder: Path, pose2sim: bool = False) -> list[Path]:
    found: list[Path] = []
    for name in ("calibration.toml", "calibration.yaml", "calibration.yml", "calibration.json"):
        if (folder / name).is_file():
            found.append(folder / name)
    if pose2sim:  # Pose2Sim names its calibrations calibration/Calib_<method>.toml
        found += sorted(p for p in folder.iterdir() if p.is_file() and p.name.lower().startswith("calib")
                        and p.name.lower().endswith(".toml") and p.name.lower() != "calibration.toml")
    found += sorted(p for p in folder.iterdir() if p.is_file() and p.name.lower().endswith((".qca.txt", ".qca")))
    if (folder / INTRI).is_file() and (folder / EXTRI).is_file():
        found.append(folder / INTRI)
    return found


def find_calibration(folder: str | Path) -> Path:
    """The single calibration file of a capture folder.

    Looks for ``calibration.toml``, ``*.qca.txt`` / ``*.qca``, ``calibration.yaml|yml|json``
    and an EasyMocap ``intri.yml`` + ``extri.yml`` pair (returned as ``intri.yml``) in
    ``folder``, then, if there is none, in ``folder/calibration/`` (the Pose2Sim layout, where
    ``Calib*.toml`` is accepted too).

    Raises:
        CalibrationError: when there is none, or more than one in the same folder.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: not a folder")
    for where in (folder, folder / "calibration"):
        if not where.is_dir():
            continue
        found = _candidates(where, pose2sim=where != folder)
        if len(found) > 1:
            raise CalibrationError(
                f"{where}: several calibration files {[p.name for p in found]}; keep exactly one"
            )
        if found:
            return found[0]
    raise CalibrationError(
        f"{folder}: no calibration file (looked for calibration.toml, *.qca.txt, calibration.yaml/.yml/.json "
        f"or {INTRI} + {EXTRI}, here and in calibration/)"
    )


# ---------------------------------------------------------------------------- command line
def cli_calib_convert(inp: str | Path, out: str | Path) -> int:
    """``torchmocap calib convert IN OUT``: read any format, write the format of OUT's suffix."""
    rig = read_calibration(inp)
    path = write_calibration(rig, out)
    print(f"wrote {len(rig)} cameras from {inp} ({rig.meta.get('format')}) to {path}")
    for w in rig.meta.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    return 0


def cli_calib_show(inp: str | Path) -> int:
    """``torchmocap calib show IN``: one row per camera, then the validity warnings."""
    rig = read_calibration(inp)
    print(f"{rig.meta.get('source', inp)}: {len(rig)} cameras ({rig.meta.get('format')})")
    header = f"{'camera':<12} {'size':>11} {'fx':>9} {'fy':>9} {'cx':>8} {'cy':>8} " \
             f"{'x (m)':>8} {'y (m)':>8} {'z (m)':>8} {'dist (m)':>8}  warnings"
    print(header)
    warnings = list(rig.meta.get("warnings", []))
    for row in rig.summary_rows():
        name = row["camera"]
        x, y, z = row["center"]
        mine = [w for w in warnings if f"camera {name!r}" in w]
        size = f"{row['width']}x{row['height']}"
        print(f"{name:<12} {size:>11} {row['fx']:9.2f} {row['fy']:9.2f} {row['cx']:8.2f} {row['cy']:8.2f} "
              f"{x:8.3f} {y:8.3f} {z:8.3f} {math.sqrt(x * x + y * y + z * z):8.3f}  "
              f"{'; '.join(w.split(': ', 2)[-1] for w in mine) or '-'}")
    for w in warnings:
        if not any(f"camera {n!r}" in w for n in rig.names):
            print(f"warning: {w}")
    return 0
