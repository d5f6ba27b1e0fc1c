"""Reader for Qualisys Track Manager calibrations (``*.qca.txt`` / ``.qca`` XML).

Convention (checked by projection on the Pose2Sim demo, see ``docs/calibration.md``):
    - ``intrinsic`` focal lengths and centre points are in sub-pixel units of 1/64 pixel,
      relative to the sensor; the ``fov_video`` window (``left``/``top``) is subtracted to get
      image pixels, and its extent gives the image size (``right - left + 1`` by
      ``bottom - top + 1``). Distortion coefficients are stored as plain numbers (not /64).
    - ``transform`` holds the camera position ``x, y, z`` in the world, in millimetres, and a
      matrix ``M = [[r11, r12, r13], [r21, r22, r23], [r31, r32, r33]]`` whose rows are the
      Qualisys camera axes in world coordinates (``M.T`` is camera-to-world). A Qualisys camera
      looks down its -z axis with y up, so the OpenCV world-to-camera rotation is
      ``R = diag(1, -1, -1) @ M`` and ``t = -R @ position / 1000``.
    - The camera name is the ``serial`` attribute.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..cameras import CameraRig
from ..errors import CalibrationError
from ._common import CameraRecord, build_rig

#: Qualisys intrinsics are stored in 1/64 pixel.
SUBPIXELS = 64.0
#: Qualisys camera frame (looking down -z, y up) to OpenCV (looking down +z, y down).
QUALISYS_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def _num(el: ET.Element, key: str, where: str, default: float | None = None) -> float:
    raw = el.get(key)
    if raw is None:
        if default is not None:
            return default
        raise CalibrationError(f"{where}: <{el.tag}> has no attribute {key!r}")
    try:
        return float(raw)
    except ValueError:
        raise CalibrationError(f"{where}: <{el.tag} {key}={raw!r}> is not a number") from None


def read_qualisys(path: str | Path) -> CameraRig:
    """Read a Qualisys QCA XML calibration.

    Args:
        path: the ``.qca.txt`` / ``.qca`` / ``.xml`` file.

    Returns:
        a float64 :class:`CameraRig` (not validated; :func:`read_calibration` validates).
        Inactive cameras (``active="0"``) are skipped with a warning.
    """
    path = Path(path)
    source = str(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise CalibrationError(f"{source}: not a valid Qualisys QCA XML file ({e})") from None
    cams = root.findall("cameras/camera")
    if not cams:
        raise CalibrationError(f"{source}: no <cameras>/<camera> elements; not a Qualisys calibration")
    records: list[CameraRecord] = []
    warnings: list[str] = []
    for i, cam in enumerate(cams):
        name = cam.get("serial") or f"cam{i + 1:02d}"
        where = f"{source}: camera {name!r}"
        if cam.get("active", "1").strip() == "0":
            warnings.append(f"{where}: inactive camera skipped")
            continue
        fov = cam.find("fov_video")
        if fov is None:
            fov = cam.find("fov_marker")
        intr = cam.find("intrinsic")
        tr = cam.find("transform")
        for tag, el in (("fov_video", fov), ("intrinsic", intr), ("transform", tr)):
            if el is None:
                raise CalibrationError(f"{where}: missing <{tag}> element")
        left, top = _num(fov, "left", where), _num(fov, "top", where)
        width = int(round(_num(fov, "right", where) - left + 1))
        height = int(round(_num(fov, "bottom", where) - top + 1))
        fx = _num(intr, "focalLengthU", where) / SUBPIXELS
        fy = _num(intr, "focalLengthV", where) / SUBPIXELS
        cx = _num(intr, "centerPointU", where) / SUBPIXELS - left
        cy = _num(intr, "centerPointV", where) / SUBPIXELS - top
        skew = _num(intr, "skew", where, 0.0) / SUBPIXELS
        K = np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        dist = np.array([
            _num(intr, "radialDistortion1", where, 0.0),
            _num(intr, "radialDistortion2", where, 0.0),
            _num(intr, "tangentalDistortion1", where, 0.0),
            _num(intr, "tangentalDistortion2", where, 0.0),
            _num(intr, "radialDistortion3", where, 0.0),
        ])
        M = np.array([[_num(tr, f"r{r}{c}", where) for c in (1, 2, 3)] for r in (1, 2, 3)])
        pos_m = np.array([_num(tr, k, where) for k in "xyz"]) / 1000.0
        R = QUALISYS_TO_OPENCV @ M
        t = -R @ pos_m
        res = cam.get("video_resolution")
        if res not in (None, "", "N/A"):
            warnings.append(
                f"{where}: video_resolution={res!r} is ignored; intrinsics are taken at the "
                f"fov_video size {width}x{height}"
            )
        records.append(CameraRecord(name, K, R, t, dist, (width, height),
                                    {"avg_residual": cam.get("avg-residual"), "model": cam.get("model")}))
    return build_rig(records, source, "qualisys", warnings)
