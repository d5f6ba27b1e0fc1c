"""OpenCV ``cv2.FileStorage`` calibrations (YAML or JSON): read and write.

Layout written (``write_opencv``), readable by any ``cv2.FileStorage`` user::

    %YAML:1.0
    ---
    format: torchmocap-calibration
    cameras:
       - name: cam01
         width: 1088
         height: 1920
         K: !!opencv-matrix {rows: 3, cols: 3, dt: d, data: [...]}      # intrinsics
         dist: !!opencv-matrix {rows: 1, cols: k, dt: d, data: [...]}   # k1, k2, p1, p2[, k3...]
         R: !!opencv-matrix {rows: 3, cols: 3, dt: d, data: [...]}      # world-to-camera
         t: !!opencv-matrix {rows: 3, cols: 1, dt: d, data: [...]}      # world-to-camera, metres

The JSON variant has the same keys (FileStorage's JSON encoding of matrices). Doubles are
written with 16 significant digits.

Layouts read:
    1. the list above, ``cameras: [...]``; each entry may also use ``camera_matrix``,
       ``distortion_coefficients`` / ``D``, ``rvec`` (Rodrigues) or a 3-element ``R``,
       ``T`` / ``tvec``, ``image_width`` / ``image_height`` or ``size: [w, h]``;
    2. flat per-camera keys (EasyMocap style in one file): ``names`` (a sequence of strings,
       or inferred from the ``K_<cam>`` keys) and ``K_<cam>``, ``dist_<cam>``, ``R_<cam>`` (3x3
       or Rodrigues) / ``Rot_<cam>`` / ``rvec_<cam>``, ``T_<cam>`` / ``t_<cam>``,
       ``width_<cam>``/``height_<cam>`` (or ``W_<cam>``/``H_<cam>``, ``size_<cam>``).
    A camera with no image size gets ``round(2 * principal point)`` and a warning; the real size
    then comes from the media (:func:`torchmocap.calibration.media.match_media`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..cameras import CameraRig
from ..errors import CalibrationError
from ._common import CameraRecord, as_array, as_dist, as_size, build_rig, rig_to_records, rodrigues_to_matrix

FORMAT_TAG = "torchmocap-calibration"


# ---------------------------------------------------------------------------- FileStorage helpers
def open_storage(path: str | Path) -> cv2.FileStorage:
    """Open a FileStorage file for reading, raising CalibrationError naming it on failure."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:  # cv2 raises SystemError wrapping cv2.error on parse errors
        cause = e.__cause__ or e.__context__ or e
        text = str(cause).strip()
        msg = text.splitlines()[-1].strip() if text else type(cause).__name__
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage YAML/JSON file ({msg})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage YAML/JSON file")
    return fs


def node_keys(node: cv2.FileNode) -> list[str]:
    """Keys of a FileStorage map node (empty for other nodes)."""
    return list(node.keys()) if node.isMap() else []


def node_value(node: cv2.FileNode, what: str, where: str) -> np.ndarray | str | None:
    """A node as a float64 array (matrix, number or sequence of numbers) or a string; None if absent."""
    if node is None or node.isNone():
        return None
    if node.isString():
        return node.string()
    if node.isInt() or node.isReal():
        return np.array([node.real()], dtype=np.float64)
    if node.isSeq():
        vals = []
        for i in range(node.size()):
            sub = node.at(i)
            if not (sub.isInt() or sub.isReal()):
                raise CalibrationError(f"{where}: {what} is a sequence of non-numbers")
            vals.append(sub.real())
        return np.array(vals, dtype=np.float64)
    m = node.mat()
    if m is None:
        raise CalibrationError(f"{where}: {what} is neither a matrix nor a list of numbers")
    return np.asarray(m, dtype=np.float64)


def node_strings(node: cv2.FileNode) -> list[str]:
    """A sequence of strings (or numbers written as names), e.g. EasyMocap's ``names``."""
    if node.isNone():
        return []
    if node.isString():
        return [node.string()]
    out = []
    for i in range(node.size()):
        sub = node.at(i)
        out.append(sub.string() if sub.isString() else f"{sub.real():g}")
    return out


def rotation_from(value: np.ndarray, what: str, where: str) -> np.ndarray:
    """A (3, 3) rotation from a 3x3 matrix or a 3-element Rodrigues vector."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 9:
        return arr.reshape(3, 3)
    if arr.size == 3:
        if not np.all(np.isfinite(arr)):
            raise CalibrationError(f"{where}: {what} has non-finite values")
        return rodrigues_to_matrix(arr)
    raise CalibrationError(f"{where}: {what} must be a 3x3 matrix or a Rodrigues 3-vector, got {arr.size} values")


def guessed_size(K: np.ndarray, where: str, warnings: list[str]) -> tuple[int, int]:
    """Image size guessed as ``round(2 * (cx, cy) + 1)`` when the file holds none, with a warning."""
    w, h = int(round(2 * K[0, 2] + 1)), int(round(2 * K[1, 2] + 1))
    warnings.append(f"{where}: no image size in the file; assumed {w}x{h} from the principal point")
    return w, h


def _first(getter: Callable[[str], np.ndarray | str | None], keys: tuple[str, ...]) -> tuple[str | None, object]:
    for k in keys:
        v = getter(k)
        if v is not None:
            return k, v
    return None, None


def camera_from_getter(name: str, getter: Callable[[str], object], where: str, warnings: list[str],
                       suffix: str = "") -> CameraRecord:
    """One camera from a key lookup (``getter(key)``), trying the usual key spellings."""
    s = suffix
    _, K = _first(getter, (f"K{s}", f"camera_matrix{s}", f"intrinsics{s}"))
    if K is None:
        raise CalibrationError(f"{where}: missing intrinsics 'K{s}'")
    K = as_array(K, (3, 3), "K", where)
    _, dist = _first(getter, (f"dist{s}", f"D{s}", f"distortion_coefficients{s}", f"distortions{s}"))
    dist = as_dist(dist, where)
    rk, R = _first(getter, (f"Rot{s}", f"R{s}", f"rvec{s}", f"rotation{s}"))
    if R is None:
        raise CalibrationError(f"{where}: missing rotation 'R{s}' (3x3) or 'rvec{s}' (Rodrigues)")
    R = rotation_from(R, rk, where)
    _, t = _first(getter, (f"t{s}", f"T{s}", f"tvec{s}", f"translation{s}"))
    if t is None:
        raise CalibrationError(f"{where}: missing translation 't{s}'")
    t = as_array(t, (3,), "t", where)
    _, size = _first(getter, (f"size{s}", f"image_size{s}"))
    if size is not None:
        size = as_size(size, where)
    else:
        _, w = _first(getter, (f"width{s}", f"image_width{s}", f"W{s}"))
        _, h = _first(getter, (f"height{s}", f"image_height{s}", f"H{s}"))
        if w is not None and h is not None:
            size = as_size([np.asarray(w).reshape(-1)[0], np.asarray(h).reshape(-1)[0]], where)
        else:
            size = guessed_size(K, where, warnings)
            return CameraRecord(name, K, R, t, dist, size, {"size_guessed": True})
    return CameraRecord(name, K, R, t, dist, size)


# ---------------------------------------------------------------------------- reader
def read_opencv(path: str | Path) -> CameraRig:
    """Read an OpenCV FileStorage calibration (YAML or JSON) in one of the layouts above.

    Returns:
        a float64 :class:`CameraRig` (not validated; :func:`read_calibration` validates).
    """
    path = Path(path)
    source = str(path)
    fs = open_storage(path)
    try:
        root = fs.root()
        records: list[CameraRecord] = []
        warnings: list[str] = []
        cams = fs.getNode("cameras")
        if not cams.isNone():
            if not cams.isSeq():
                raise CalibrationError(f"{source}: 'cameras' must be a sequence of camera maps")
            for i in range(cams.size()):
                node = cams.at(i)
                nn = node.getNode("name")
                name = nn.string() if nn.isString() else (f"{nn.real():g}" if not nn.isNone() else f"cam{i + 1:02d}")
                where = f"{source}: camera {name!r}"
                if not node.isMap():
                    raise CalibrationError(f"{where}: entry {i} of 'cameras' is not a map")
                records.append(camera_from_getter(
                    name, lambda k, n=node, w=where: node_value(n.getNode(k), k, w), where, warnings))
        else:
            names = node_strings(fs.getNode("names"))
            if not names:
                names = [k[2:] for k in node_keys(root) if k.startswith("K_")]
            if not names:
                raise CalibrationError(
                    f"{source}: no cameras found (expected a 'cameras' list or 'names' with K_<cam> keys)"
                )
            for name in names:
                where = f"{source}: camera {name!r}"
                records.append(camera_from_getter(
                    name, lambda k, w=where: node_value(fs.getNode(k), k, w), where, warnings, suffix=f"_{name}"))
        return build_rig(records, source, "opencv", warnings)
    finally:
        fs.release()


# ---------------------------------------------------------------------------- writer
def write_opencv(rig: CameraRig, path: str | Path) -> None:
    """Write a rig as an OpenCV FileStorage file; YAML or JSON from the suffix (.yaml/.yml/.json)."""
    path = Path(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise CalibrationError(f"{path}: cannot open for writing")
    try:
        fs.write("format", FORMAT_TAG)
        fs.startWriteStruct("cameras", cv2.FileNode_SEQ)
        for r in rig_to_records(rig):
            fs.startWriteStruct("", cv2.FileNode_MAP)
            fs.write("name", r.name)
            fs.write("width", int(r.size[0]))
            fs.write("height", int(r.size[1]))
            fs.write("K", np.ascontiguousarray(r.K, dtype=np.float64))
            fs.write("dist", np.ascontiguousarray(r.dist.reshape(1, -1), dtype=np.float64))
            fs.write("R", np.ascontiguousarray(r.R, dtype=np.float64))
            fs.write("t", np.ascontiguousarray(r.t.reshape(3, 1), dtype=np.float64))
            fs.endWriteStruct()
        fs.endWriteStruct()
    finally:
        fs.release()
