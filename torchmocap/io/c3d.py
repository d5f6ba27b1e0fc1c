"""C3D reading and writing (through ezc3d), and joint angles from Plug-in Gait C3D files.

Convention:
    ``read_c3d`` returns marker positions in metres (converted from ``POINT:UNITS``) and
    angle points (those listed in ``POINT:ANGLES``) in degrees, untouched. A sample is a gap
    (NaN) when its residual is negative, when any coordinate is not finite or when all three
    coordinates are exactly zero. ``write_c3d`` writes positions in millimetres and angles as
    points in degrees listed in ``POINT:ANGLES`` (as Vicon Nexus does, e.g. ``LKneeAngles``);
    gaps are written with residual -1 (coordinates 0, the C3D gap convention).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import TorchmocapError

__all__ = [
    "read_c3d",
    "write_c3d",
    "pig_segment_frames",
    "segment_frame_points",
    "write_segments_c3d",
    "angles_from_c3d",
    "cli_angles",
    "PIG_SEGMENTS",
    "PIG_ANGLE_LABELS",
]

_UNIT_SCALE = {"mm": 1e-3, "cm": 1e-2, "m": 1.0, "dm": 1e-1, "in": 0.0254}
_TYPED_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS")

PIG_SEGMENTS: dict[str, str] = {
    "pelvis": "PEL",
    "left_thigh": "LFE",
    "left_shank": "LTI",
    "left_foot": "LFO",
    "right_thigh": "RFE",
    "right_shank": "RTI",
    "right_foot": "RFO",
    "trunk": "TRX",
    "head": "HED",
    "left_upper_arm": "LHU",
    "left_forearm": "LRA",
    "left_hand": "LHN",
    "right_upper_arm": "RHU",
    "right_forearm": "RRA",
    "right_hand": "RHN",
}
"""Our segment name -> Plug-in Gait segment prefix (``<SEG>O/A/L/P`` points)."""

PIG_ANGLE_LABELS: dict[str, str] = {
    "left_knee": "LKneeAngles",
    "right_knee": "RKneeAngles",
    "left_hip": "LHipAngles",
    "right_hip": "RHipAngles",
    "left_ankle": "LAnkleAngles",
    "right_ankle": "RAnkleAngles",
    "left_shoulder": "LShoulderAngles",
    "right_shoulder": "RShoulderAngles",
    "left_elbow": "LElbowAngles",
    "right_elbow": "RElbowAngles",
    "left_wrist": "LWristAngles",
    "right_wrist": "RWristAngles",
}
"""Our joint name -> Plug-in Gait angle point label."""


def _param(params: dict, group: str, name: str, default=None):
    try:
        return params[group][name]["value"]
    except KeyError:
        return default


def _labels(params: dict) -> list[str]:
    labels = list(_param(params, "POINT", "LABELS", []))
    k = 2
    while True:  # long files continue the list in LABELS2, LABELS3, ...
        more = _param(params, "POINT", f"LABELS{k}")
        if more is None:
            break
        labels += list(more)
        k += 1
    return [str(s).strip() for s in labels]


def read_c3d(path: str | Path, keep_unlabeled: bool = False) -> dict:
    """Read the 3-D points of a C3D file (analog data is ignored).

    Args:
        path: the C3D file.
        keep_unlabeled: keep Vicon's unlabeled ``*NNN`` points (under their name).

    Returns:
        A dict with
            ``points``: label -> (T, 3) float64 marker positions in metres, NaN in gaps;
            ``angles``: label -> (T, 3) float64 angles in degrees (``POINT:ANGLES``), NaN in gaps;
            ``other``: label -> (T, 3) other typed points (forces, moments, powers), as stored;
            ``rate``: point rate in Hz; ``first_frame``: the first frame number;
            ``units``: the file's ``POINT:UNITS``; ``frames``: T.

    Raises:
        TorchmocapError: unreadable file or unknown units, naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise TorchmocapError(f"{path}: C3D file not found")
    import ezc3d

    try:
        c = ezc3d.c3d(str(path))
    except Exception as err:  # ezc3d raises plain RuntimeError/IOError
        raise TorchmocapError(f"{path}: cannot read C3D ({err})") from err
    params = c["parameters"]
    labels = _labels(params)
    units_v = _param(params, "POINT", "UNITS", ["mm"])
    units = str(units_v[0]).strip().lower() if len(units_v) else "mm"
    if units not in _UNIT_SCALE:
        raise TorchmocapError(f"{path}: POINT:UNITS {units!r} not understood; expected one of {sorted(_UNIT_SCALE)}")
    scale = _UNIT_SCALE[units]
    data = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, N, T)
    if data.shape[1] != len(labels):
        labels = labels[: data.shape[1]] + [f"POINT{i}" for i in range(len(labels), data.shape[1])]
    res = np.asarray(c["data"]["meta_points"]["residuals"], dtype=np.float64)[0]  # (N, T)
    xyz = np.transpose(data[:3], (2, 1, 0)).copy()  # (T, N, 3)
    gap = (res.T < 0) | ~np.isfinite(xyz).all(-1) | (xyz == 0).all(-1)
    xyz[gap] = np.nan
    typed = {}
    for g in _TYPED_GROUPS:
        for lab in _param(params, "POINT", g, []) or []:
            typed[str(lab).strip()] = g
    out_points, out_angles, out_other = {}, {}, {}
    for i, lab in enumerate(labels):
        if lab.startswith("*") and not keep_unlabeled:
            continue
        g = typed.get(lab)
        if g is None:
            out_points[lab] = xyz[:, i] * scale
        elif g == "ANGLES":
            out_angles[lab] = xyz[:, i]
        else:
            out_other[lab] = xyz[:, i]
    rate = float(np.asarray(_param(params, "POINT", "RATE", [c["header"]["points"]["frame_rate"]]))[0])
    return {
        "points": out_points,
        "angles": out_angles,
        "other": out_other,
        "rate": rate,
        "first_frame": int(c["header"]["points"]["first_frame"]),
        "units": units,
        "frames": xyz.shape[0],
    }


def write_c3d(
    path: str | Path,
    rate: float,
    points: Mapping[str, np.ndarray] | None = None,
    angles: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Write 3-D points and angles to a C3D file.

    Args:
        path: output file.
        rate: frame rate in Hz.
        points: label -> (T, 3) positions in metres (joint centres as markers), NaN = gap.
        angles: label -> (T, 3) angles in degrees (e.g. ``{"LKneeAngles": ...}``), NaN = gap.
            A C3D point is present or missing as a whole, so a sample with any NaN component
            is written as a gap.

    Raises:
        TorchmocapError: on inconsistent lengths or duplicate labels.
    """
    import ezc3d

    points = dict(points or {})
    angles = dict(angles or {})
    labels = list(points) + list(angles)
    if not labels:
        raise TorchmocapError(f"{path}: nothing to write (no points and no angles)")
    if len(set(labels)) != len(labels):
        raise TorchmocapError(f"{path}: duplicate point labels {labels}")
    arrays = []
    for lab in labels:
        a = np.asarray(points[lab] if lab in points else angles[lab], dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 3:
            raise TorchmocapError(f"{path}: point {lab!r}: expected shape (T, 3), got {a.shape}")
        arrays.append(a * 1000.0 if lab in points else a)
    n_frames = {a.shape[0] for a in arrays}
    if len(n_frames) != 1:
        raise TorchmocapError(f"{path}: all points need the same number of frames, got {sorted(n_frames)}")
    xyz = np.stack(arrays, axis=1)  # (T, N, 3)
    gap = ~np.isfinite(xyz).all(-1)
    data = np.zeros((4, len(labels), xyz.shape[0]))
    data[:3] = np.transpose(np.where(gap[..., None], 0.0, xyz), (2, 1, 0))
    data[3] = 1.0
    res = np.where(gap.T, -1.0, 0.0)[None]
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = labels
    if "UNITS" in c["parameters"]["POINT"]:
        c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    else:
        c.add_parameter("POINT", "UNITS", ["mm"])
    c["data"]["points"] = data
    c["data"]["meta_points"] = {"residuals": res, "camera_masks": np.zeros((7, len(labels), xyz.shape[0]), dtype=bool)}
    if angles:
        c.add_parameter("POINT", "ANGLES", list(angles))
        c.add_parameter("POINT", "ANGLE_UNITS", ["deg"])
    c.write(str(path))


# Plug-in Gait frames that do not follow our (X anterior, Y left, Z proximal) convention, and
# the constant right-multiplied rotation that brings them to it (measured on the pyCGM trial:
# PiG's thorax Z points down and its Y to the right; its humerus and radius X point posterior
# and Y to the right). The PiG hand frames carry a segment-specific twist and are left as stored.
_PIG_TO_OURS: dict[str, tuple[tuple[float, ...], ...]] = {
    "trunk": ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)),  # Rx(180°)
    **{
        f"{side}_{seg}": ((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0))  # Rz(180°)
        for side in ("left", "right")
        for seg in ("upper_arm", "forearm")
    },
}


def pig_segment_frames(points: Mapping[str, np.ndarray], dtype=None, convert: bool = True):
    """Anatomical frames of the Plug-in Gait segments found in a C3D's points.

    The pelvis, thigh, shank and foot frames of Plug-in Gait already follow our convention
    (see :mod:`torchmocap.kinematics`). With ``convert`` the thorax, upper-arm and forearm
    frames are turned by a constant 180° to follow it too; hand frames are kept as stored.

    Args:
        points: label -> (T, 3) positions (``read_c3d(...)["points"]``).
        dtype: torch dtype of the result (default float64).
        convert: bring the PiG thorax and arm frames to our convention.

    Returns:
        Our segment name -> (T, 4, 4) torch frames, for each segment whose ``O/A/L/P`` points
        are all present.
    """
    import torch

    from ..kinematics import frames_from_points

    dtype = dtype or torch.float64
    out = {}
    for seg, pre in PIG_SEGMENTS.items():
        keys = [pre + k for k in "OALP"]
        if all(k in points for k in keys):
            o, a, l, p = (torch.as_tensor(points[k], dtype=dtype) for k in keys)
            frame = frames_from_points(o, a, l, p)
            if convert and seg in _PIG_TO_OURS:
                fix = torch.eye(4, dtype=dtype)
                fix[:3, :3] = torch.tensor(_PIG_TO_OURS[seg], dtype=dtype)
                frame = frame @ fix
            out[seg] = frame
    return out


def segment_frame_points(frames: Mapping[str, np.ndarray], axis_length: float = 0.1) -> dict[str, np.ndarray]:
    """Plug-in Gait-style ``<SEG>O/A/L/P`` points of anatomical frames: the inverse of
    :func:`pig_segment_frames`.

    ``O`` is the frame's origin and ``A``, ``L``, ``P`` lie ``axis_length`` metres along its
    anterior, left and proximal axes. The thorax and arm frames are turned back to Plug-in Gait's
    own axes first, so that ``pig_segment_frames`` (which turns them to ours) gives the frames back.

    Args:
        frames: our segment name (``names.SEGMENTS``) -> (T, 4, 4) world anatomical frames
            (metres; NaN = gap).
        axis_length: metres.

    Returns:
        label (``PELO``, ``PELA``, ...) -> (T, 3) metres.
    """
    out: dict[str, np.ndarray] = {}
    for seg, f in frames.items():
        if seg not in PIG_SEGMENTS:
            raise TorchmocapError(f"segment_frame_points: unknown segment {seg!r}")
        f = np.asarray(f, dtype=np.float64)
        if f.ndim != 3 or f.shape[1:] != (4, 4):
            raise TorchmocapError(f"segment_frame_points: {seg}: expected (T, 4, 4) frames, got {f.shape}")
        R, o = f[:, :3, :3], f[:, :3, 3]
        if seg in _PIG_TO_OURS:  # the fixes are 180-degree turns: their own inverses
            R = R @ np.asarray(_PIG_TO_OURS[seg], dtype=np.float64)
        pre = PIG_SEGMENTS[seg]
        out[pre + "O"] = o
        for k, axis in enumerate("ALP"):
            out[pre + axis] = o + axis_length * R[:, :, k]
    return out


def write_segments_c3d(path: str | Path, rate: float, frames: Mapping[str, np.ndarray],
                       joint_centers: Mapping[str, np.ndarray] | None = None,
                       angles: Mapping[str, np.ndarray] | None = None) -> list[str]:
    """A C3D for Visual3D and C3D viewers: the segments' 6-DOF frames as Plug-in Gait
    ``<SEG>O/A/L/P`` points (:func:`segment_frame_points`), the joint centres as points under our
    joint names, and joint angles as Plug-in Gait angle points (``LKneeAngles``, ...).

    ``torchmocap angles`` on this file computes the lower-limb angles from the stored frames
    again (:func:`angles_from_c3d`).

    Args:
        path: output file.
        rate: frames per second.
        frames: our segment name -> (T, 4, 4) anatomical frames.
        joint_centers: joint name -> (T, 3) metres, optional.
        angles: our joint name (``left_knee``) -> (T, 3) degrees, optional.

    Returns:
        The point labels written.
    """
    points = segment_frame_points(frames)
    for j, v in (joint_centers or {}).items():
        if j in points:
            raise TorchmocapError(f"{path}: joint name {j!r} clashes with a segment point label")
        points[j] = np.asarray(v, dtype=np.float64)
    ang = {}
    for j, v in (angles or {}).items():
        if j not in PIG_ANGLE_LABELS:
            raise TorchmocapError(f"{path}: no Plug-in Gait angle label for joint {j!r}")
        ang[PIG_ANGLE_LABELS[j]] = np.asarray(v, dtype=np.float64)
    write_c3d(path, rate, points=points, angles=ang)
    return list(points) + list(ang)


def angles_from_c3d(path: str | Path, joints: Sequence[str] | None = None) -> list[tuple]:
    """Lower-limb joint angles from the Plug-in Gait segment frames stored in a C3D file.

    Args:
        path: C3D holding ``PELO/PELA/PELL/PELP``, ``LFEO...``, ``LTIO...``, ``LFOO...`` etc.
        joints: joint names, default ``kinematics.LOWER_LIMB_JOINTS``.

    Returns:
        Rows ``(frame, time, joint, flexion, adduction, rotation)`` (degrees; NaN in gaps),
        frame-major, ``frame`` counted from 0 and ``time = frame / rate``.

    Raises:
        TorchmocapError: when the file lacks the segment frames a joint needs.
    """
    from ..kinematics import LOWER_LIMB_JOINTS, all_joint_angles

    joints = tuple(joints or LOWER_LIMB_JOINTS)
    c3d = read_c3d(path)
    frames = pig_segment_frames(c3d["points"])
    try:
        ang = all_joint_angles(frames, joints)
    except TorchmocapError as err:
        raise TorchmocapError(f"{path}: {err}") from err
    rate = c3d["rate"]
    rows = []
    for t in range(c3d["frames"]):
        for j in joints:
            f, a, r = (float(v) for v in ang[j][t])
            rows.append((t, t / rate, j, f, a, r))
    return rows


def cli_angles(c3d_path: str, out_path: str) -> int:
    """Command-line entry: C3D with Plug-in Gait segment frames -> angles CSV.

    Writes ``frame,time,joint,flexion,adduction,rotation`` for the six lower-limb joints.

    Returns:
        0 on success.

    Raises:
        TorchmocapError: bad input; :func:`torchmocap.cli.main` prints it as one line and exits 2.
    """
    from .csv import write_angle_rows

    rows = angles_from_c3d(c3d_path)
    write_angle_rows(out_path, rows)
    return 0
