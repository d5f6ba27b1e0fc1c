"""Segment anatomical frames and Grood–Suntay joint angles.

Convention:
    A segment's anatomical frame is a (4, 4) homogeneous transform whose rotation columns are
    (X = anterior, Y = the subject's LEFT, Z = proximal, i.e. along the long axis towards the
    parent). This is the Plug-in Gait / CGM ``<SEG>O/A/L/P`` convention: Y points to the
    subject's left on BOTH sides. The foot follows the same rule literally: its Z runs from the
    toe towards the ankle (posterior), so its X = Y × Z points dorsally (up) in neutral stance,
    exactly like the Plug-in Gait foot frame.

    Tracked segment poses are (T, S, 4, 4) world-from-rest transforms; the world anatomical
    frame of a segment is ``pose @ rest_anatomical_frame``.

    Joint angles follow the Grood–Suntay joint coordinate system, which for these axes is the
    Cardan sequence Y–X'–Z'' of the distal frame relative to the proximal one
    (``R = Rp^T Rd = Ry(a) Rx(b) Rz(c)``): ``a`` about the proximal medio-lateral axis,
    ``b`` about the floating axis, ``c`` about the distal long axis. Outputs are in degrees as
    (flexion, adduction, rotation) with Plug-in Gait signs: flexion (hip, knee), dorsiflexion
    (ankle) positive; adduction / varus positive; internal rotation positive, for both sides.
    The ankle reproduces Plug-in Gait's ``LAnkleAngles``/``RAnkleAngles`` exactly (see
    :func:`joint_angles`); its second angle is the rotation about the foot's long axis with
    Plug-in Gait's sign, which reads NEGATIVE for a foot rolled so that the sole faces medially
    (inversion) on both sides. The angles are computed with ``atan2`` and stay finite through
    ±90°.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import torch

from .errors import ShapeError, TorchmocapError, check_shape
from .names import JOINT_SEGMENTS, SEGMENT_INDEX, SEGMENTS

__all__ = [
    "LOWER_LIMB_JOINTS",
    "JOINT_TYPES",
    "FLEXION_SIGN",
    "segment_frames",
    "frames_from_points",
    "cardan_yxz",
    "joint_angles",
    "shoulder_angles_isb",
    "all_joint_angles",
    "angles_from_poses",
    "gait_events",
    "time_normalise",
    "gait_cycles",
    "gait_summary",
    "gait_points",
    "pelvis_trunk_angles",
]

LOWER_LIMB_JOINTS: tuple[str, ...] = (
    "left_knee",
    "right_knee",
    "left_hip",
    "right_hip",
    "left_ankle",
    "right_ankle",
)
"""The six lower-limb joints reported by default (the angles CSV order)."""

# Sign of the raw Cardan angles (a, b, c) that gives (flexion, adduction, internal rotation).
# a > 0 tilts the distal long axis (Z, pointing proximally) anteriorly: knee flexion, but hip /
# shoulder / elbow / wrist extension (the ankle has its own Plug-in Gait mapping, see
# joint_angles). b > 0 tilts it towards the subject's right:
# adduction of a right limb, abduction of a left limb. c > 0 turns the distal anterior axis to
# the subject's left: internal rotation of a right limb, external of a left limb.
FLEXION_SIGN = {
    "knee": 1.0,
    "hip": -1.0,
    "ankle": -1.0,  # unused: listed so that "ankle" is a known joint type
    "shoulder": -1.0,
    "elbow": -1.0,
    "wrist": -1.0,
}
"""Joint type -> sign of the raw Cardan angle a that gives flexion (see the comment above)."""
_SIDE_SIGN = {"left": -1.0, "right": 1.0}
JOINT_TYPES: tuple[str, ...] = tuple(FLEXION_SIGN)


def _as_tensor(x, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    try:
        t = torch.as_tensor(x)
    except (TypeError, ValueError) as err:
        raise ShapeError(f"{name}: expected a tensor or array, got {type(x).__name__}") from err
    return t if t.is_floating_point() else t.to(torch.float64)


def segment_frames(poses: torch.Tensor, rest_frames: torch.Tensor) -> torch.Tensor:
    """World anatomical frames of tracked segments.

    Args:
        poses: (T, S, 4, 4) or (S, 4, 4) world-from-rest segment transforms.
        rest_frames: (S, 4, 4) anatomical frames of the segments in the rest pose.

    Returns:
        (T, S, 4, 4) or (S, 4, 4) world anatomical frames ``poses @ rest_frames``, in the
        dtype and on the device of ``poses``.
    """
    poses = _as_tensor(poses, "poses")
    rest_frames = _as_tensor(rest_frames, "rest_frames")
    check_shape(poses, ["*", "S", "4", "4"], "poses")
    check_shape(rest_frames, ["S", "4", "4"], "rest_frames")
    if poses.dim() not in (3, 4):
        raise ShapeError(f"poses: expected shape (T, S, 4, 4) or (S, 4, 4), got {tuple(poses.shape)}")
    if poses.shape[-3] != rest_frames.shape[0]:
        raise ShapeError(
            f"rest_frames: expected {poses.shape[-3]} segments to match poses, "
            f"got {rest_frames.shape[0]}"
        )
    return poses @ rest_frames.to(device=poses.device, dtype=poses.dtype)


def _normalize(v: torch.Tensor, eps: float) -> torch.Tensor:
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    bad = ~(n > eps)  # also catches NaN
    out = v / n.clamp_min(eps)
    return out.masked_fill(bad, float("nan"))


def frames_from_points(
    origin: torch.Tensor,
    anterior: torch.Tensor | None,
    left: torch.Tensor | None,
    proximal: torch.Tensor,
    eps: float = 1e-9,
) -> torch.Tensor:
    """Orthonormal anatomical frames from an origin and three axis points (Plug-in Gait style).

    Z is the unit vector origin -> proximal. Y is origin -> left made orthogonal to Z
    (Gram–Schmidt), and X = Y × Z. When ``left`` is None, X comes from origin -> anterior
    made orthogonal to Z and Y = Z × X. Any frame with a missing (NaN) or degenerate input is
    all NaN (a gap); the bottom row of valid frames is (0, 0, 0, 1).

    Args:
        origin: (..., 3) segment origins (for example ``LFEO``).
        anterior: (..., 3) points along the anterior axis (``LFEA``), or None.
        left: (..., 3) points along the axis to the subject's left (``LFEL``), or None.
        proximal: (..., 3) points along the proximal axis (``LFEP``).
        eps: axis lengths at or below this are treated as degenerate.

    Returns:
        (..., 4, 4) frames, dtype and device of ``origin``.
    """
    origin = _as_tensor(origin, "origin")
    check_shape(origin, ["*", "3"], "origin")
    proximal = _as_tensor(proximal, "proximal").to(origin)
    if proximal.shape != origin.shape:
        raise ShapeError(f"proximal: expected shape {tuple(origin.shape)}, got {tuple(proximal.shape)}")
    if left is None and anterior is None:
        raise ShapeError("frames_from_points: give at least one of 'left' or 'anterior'")
    work = torch.float64 if origin.dtype != torch.float64 else origin.dtype
    o = origin.to(work)
    z = _normalize(proximal.to(work) - o, eps)
    if left is not None:
        left = _as_tensor(left, "left").to(origin)
        if left.shape != origin.shape:
            raise ShapeError(f"left: expected shape {tuple(origin.shape)}, got {tuple(left.shape)}")
        y = left.to(work) - o
        y = _normalize(y - (y * z).sum(-1, keepdim=True) * z, eps)
        x = torch.linalg.cross(y, z, dim=-1)
    else:
        anterior = _as_tensor(anterior, "anterior").to(origin)
        if anterior.shape != origin.shape:
            raise ShapeError(
                f"anterior: expected shape {tuple(origin.shape)}, got {tuple(anterior.shape)}"
            )
        x = anterior.to(work) - o
        x = _normalize(x - (x * z).sum(-1, keepdim=True) * z, eps)
        y = torch.linalg.cross(z, x, dim=-1)
    frame = torch.zeros(origin.shape[:-1] + (4, 4), dtype=work, device=origin.device)
    frame[..., :3, 0] = x
    frame[..., :3, 1] = y
    frame[..., :3, 2] = z
    frame[..., :3, 3] = o
    frame[..., 3, 3] = 1.0
    gap = ~torch.isfinite(frame[..., :3, :]).all(dim=-1).all(dim=-1)
    frame = frame.masked_fill(gap[..., None, None], float("nan"))
    return frame.to(origin.dtype)


def _rotation_part(m: torch.Tensor, name: str) -> torch.Tensor:
    m = _as_tensor(m, name)
    if m.dim() < 2 or tuple(m.shape[-2:]) not in ((3, 3), (4, 4)):
        raise ShapeError(f"{name}: expected shape (..., 4, 4) or (..., 3, 3), got {tuple(m.shape)}")
    return m[..., :3, :3]


def cardan_yxz(rotation: torch.Tensor) -> torch.Tensor:
    """Intrinsic Y–X'–Z'' Cardan angles of rotation matrices.

    Args:
        rotation: (..., 3, 3) rotation matrices ``R = Ry(a) Rx(b) Rz(c)``.

    Returns:
        (..., 3) angles (a, b, c) in radians, with b in [-pi/2, pi/2]; computed with atan2 so
        that b = ±pi/2 (gimbal lock) stays finite (then a + c or a - c is what is defined).
    """
    r = rotation
    a = torch.atan2(r[..., 0, 2], r[..., 2, 2])
    b = torch.atan2(-r[..., 1, 2], torch.hypot(r[..., 1, 0], r[..., 1, 1]))
    c = torch.atan2(r[..., 1, 0], r[..., 1, 1])
    return torch.stack([a, b, c], dim=-1)


def _parse_joint(joint: str, side: str | None) -> tuple[str, str]:
    j = joint.lower()
    for s in ("left", "right"):
        if j.startswith(s + "_"):
            if side is not None and side.lower() != s:
                raise TorchmocapError(f"joint_angles: joint {joint!r} contradicts side={side!r}")
            side, j = s, j[len(s) + 1:]
    if j not in FLEXION_SIGN:
        raise TorchmocapError(
            f"joint_angles: unknown joint {joint!r}; expected one of {sorted(FLEXION_SIGN)}"
        )
    if side is None or side.lower() not in _SIDE_SIGN:
        raise TorchmocapError(f"joint_angles: side must be 'left' or 'right', got {side!r}")
    return j, side.lower()


def joint_angles(
    proximal: torch.Tensor,
    distal: torch.Tensor,
    joint: str,
    side: str | None = None,
) -> torch.Tensor:
    """Grood–Suntay joint angles with Plug-in Gait signs.

    The distal frame is expressed in the proximal one, ``R = Rp^T Rd``, and decomposed as
    ``Ry(a) Rx(b) Rz(c)`` (:func:`cardan_yxz`): flexion about the proximal Y (medio-lateral)
    axis, ab/adduction about the floating axis, rotation about the distal Z (long) axis. This
    is the Grood–Suntay JCS for hip, knee and ankle and the ISB JCS for elbow and wrist
    (flexion axis of the proximal segment, long axis of the distal one); the shoulder uses the
    same flexion-first sequence here; see :func:`shoulder_angles_isb` for ISB's Y–X–Y
    (plane of elevation, elevation, axial rotation) sequence.

    Ankle (Plug-in Gait): the foot frame keeps its own axes (Z toe -> ankle along the foot's
    long axis, X dorsal), so the same Y–X'–Z'' sequence gives dorsiflexion about the tibia's
    Y axis with a 90° offset (foot perpendicular to the shank reads 0°), a rotation about the
    foot's long axis (c) and one about the floating axis, close to the tibia's long axis (b):
    ``(dorsiflexion, s·c, s·b)`` with dorsiflexion ``-(a + 90°)`` wrapped to (-180°, 180°]
    and s = +1 right, -1 left, the order and signs of ``LAnkleAngles``. Toe-in reads as
    positive (internal) rotation; a foot rolled so that its sole faces medially (inversion)
    reads negative in the second angle, on both sides (Plug-in Gait's sign).

    Args:
        proximal: (..., 4, 4) or (..., 3, 3) anatomical frames of the proximal segment.
        distal: (..., 4, 4) or (..., 3, 3) anatomical frames of the distal segment, same
            leading dimensions.
        joint: "knee", "hip", "ankle", "shoulder", "elbow" or "wrist", optionally prefixed
            with the side ("left_knee").
        side: "left" or "right" (may be omitted when ``joint`` carries the side).

    Returns:
        (..., 3) angles in degrees (flexion, adduction, internal rotation), dtype and device
        of ``proximal``; computed in float64. NaN where either frame is NaN.
    """
    kind, side = _parse_joint(joint, side)
    rp = _rotation_part(proximal, "proximal")
    rd = _rotation_part(distal, "distal")
    if rp.shape != rd.shape:
        raise ShapeError(
            f"distal: expected the leading shape of proximal {tuple(rp.shape[:-2])}, "
            f"got {tuple(rd.shape[:-2])}"
        )
    out_dtype = rp.dtype if rp.is_floating_point() else torch.float64
    rp64 = rp.to(torch.float64)
    rd64 = rd.to(device=rp.device, dtype=torch.float64)
    rel = rp64.transpose(-1, -2) @ rd64
    a, b, c = cardan_yxz(rel).unbind(-1)
    s = _SIDE_SIGN[side]
    if kind == "ankle":
        flex = -(a + math.pi / 2)
        flex = torch.where(flex <= -math.pi, flex + 2 * math.pi, flex)  # wrap to (-pi, pi]
        out = torch.stack([flex, s * c, s * b], dim=-1)
    else:
        out = torch.stack([FLEXION_SIGN[kind] * a, s * b, s * c], dim=-1)
    return torch.rad2deg(out).to(out_dtype)


_MIRROR_Y = (1.0, -1.0, 1.0)


def shoulder_angles_isb(thorax: torch.Tensor, humerus: torch.Tensor, side: str) -> torch.Tensor:
    """ISB-style shoulder angles: plane of elevation, elevation, axial rotation.

    The ISB (Wu et al. 2005) humerus-to-thorax sequence Y–X–Y, written with our long axis Z:
    ``R = Rp^T Rd = Rz(alpha) Rx(beta) Rz(gamma)``. A right arm is first mirrored through the
    sagittal plane so that both sides read the same: plane of elevation 0° = abduction in the
    frontal plane, +90° = forward flexion; elevation 0° = arm along the trunk, 90° = horizontal;
    axial rotation internal positive. With the arm along the trunk (elevation 0, the sequence's
    gimbal lock) the plane of elevation is set to 0 and the whole twist goes to axial rotation.

    Args:
        thorax: (..., 4, 4) or (..., 3, 3) trunk anatomical frames.
        humerus: (..., 4, 4) or (..., 3, 3) upper-arm anatomical frames.
        side: "left" or "right".

    Returns:
        (..., 3) degrees (plane of elevation, elevation, axial rotation), dtype of ``thorax``.
    """
    _, side = _parse_joint("shoulder", side)
    rp = _rotation_part(thorax, "thorax")
    rd = _rotation_part(humerus, "humerus")
    if rp.shape != rd.shape:
        raise ShapeError(f"humerus: expected the leading shape {tuple(rp.shape[:-2])}, got {tuple(rd.shape[:-2])}")
    out_dtype = rp.dtype if rp.is_floating_point() else torch.float64
    rel = rp.to(torch.float64).transpose(-1, -2) @ rd.to(device=rp.device, dtype=torch.float64)
    if side == "right":  # mirror: M rel M with M = diag(1, -1, 1) (frames M F M stay proper)
        m = torch.tensor(_MIRROR_Y, dtype=torch.float64, device=rp.device)
        rel = m[:, None] * rel * m[None, :]
    sb = torch.hypot(rel[..., 0, 2], rel[..., 1, 2])
    beta = torch.atan2(sb, rel[..., 2, 2])
    lock = sb < 1e-12
    alpha = torch.where(lock, torch.zeros_like(beta), torch.atan2(rel[..., 0, 2], -rel[..., 1, 2]))
    gamma = torch.where(
        lock,
        torch.atan2(rel[..., 1, 0], rel[..., 0, 0]),
        torch.atan2(rel[..., 2, 0], rel[..., 2, 1]),
    )
    out = torch.stack([-alpha, beta, -gamma], dim=-1)
    return torch.rad2deg(out).to(out_dtype)


def all_joint_angles(
    frames: Mapping[str, torch.Tensor],
    joints: Sequence[str] = LOWER_LIMB_JOINTS,
    strict: bool = True,
) -> dict[str, torch.Tensor]:
    """Joint angles for several joints from per-segment frames.

    Args:
        frames: segment name (``names.SEGMENTS``, e.g. "left_thigh") -> (T, 4, 4) or
            (T, 3, 3) world anatomical frames.
        joints: joint names (``names.JOINTS``); default the six lower-limb joints.
        strict: if True a joint whose segments are missing raises; otherwise it is skipped.

    Returns:
        joint name -> (T, 3) degrees (flexion, adduction, internal rotation).
    """
    out: dict[str, torch.Tensor] = {}
    for j in joints:
        if j not in JOINT_SEGMENTS:
            raise TorchmocapError(f"all_joint_angles: unknown joint {j!r}")
        p, d = JOINT_SEGMENTS[j]
        if p not in frames or d not in frames:
            if strict:
                missing = [s for s in (p, d) if s not in frames]
                raise TorchmocapError(
                    f"all_joint_angles: joint {j!r} needs segment frames {missing}, "
                    f"available: {sorted(frames)}"
                )
            continue
        out[j] = joint_angles(frames[p], frames[d], j)
    return out


def angles_from_poses(
    poses: torch.Tensor,
    rest_frames: torch.Tensor,
    joints: Sequence[str] = LOWER_LIMB_JOINTS,
) -> torch.Tensor:
    """Joint angles of a tracked sequence.

    Args:
        poses: (T, 15, 4, 4) world-from-rest segment transforms (``names.SEGMENTS`` order).
        rest_frames: (15, 4, 4) rest anatomical frames.
        joints: K joint names.

    Returns:
        (T, K, 3) degrees (flexion, adduction, internal rotation).
    """
    poses = _as_tensor(poses, "poses")
    check_shape(poses, ["T", str(len(SEGMENTS)), "4", "4"], "poses")
    world = segment_frames(poses, rest_frames)
    frames = {name: world[:, SEGMENT_INDEX[name]] for name in SEGMENTS}
    ang = all_joint_angles(frames, joints)
    return torch.stack([ang[j] for j in joints], dim=1)


# --------------------------------------------------------------------------------------------
# gait events, cycles and spatio-temporal parameters
# --------------------------------------------------------------------------------------------

def _fill_gaps(x: np.ndarray) -> np.ndarray:
    """Linear interpolation over NaN samples of a (T,) series (edges held)."""
    x = np.asarray(x, dtype=np.float64).copy()
    ok = np.isfinite(x)
    if ok.sum() >= 2 and not ok.all():
        idx = np.arange(len(x))
        x[~ok] = np.interp(idx[~ok], idx[ok], x[ok])
    return x


def gait_events(heel: np.ndarray, toe: np.ndarray, pelvis: np.ndarray, forward: np.ndarray, times: np.ndarray,
                min_interval: float = 0.6, min_prominence: float = 0.05) -> dict[str, np.ndarray]:
    """Foot strikes and foot offs of one foot by the coordinate method of Zeni et al. (2008).

    A foot strikes when its heel is furthest in front of the pelvis along the direction of
    progression, and comes off when its toe is furthest behind it (Zeni, Richards and Higginson,
    "Two simple methods for determining gait events during treadmill and overground walking
    using kinematic data", Gait & Posture 27 (2008) 710-714).

    Args:
        heel, toe, pelvis: (T, 3) positions, metres (NaN = untracked; an event is never placed on
            an untracked frame).
        forward: (T, 3) the direction of progression per frame (e.g. the pelvis's anterior axis);
            only its horizontal part is used.
        times: (T,) seconds.
        min_interval: seconds between two events of one kind (about half a stride at most).
        min_prominence: metres an extremum must stand out (rejects standing still and noise).

    Returns:
        ``strike`` and ``off``: frame indices (ascending) of the events.
    """
    heel, toe, pelvis, forward = (np.asarray(a, dtype=np.float64) for a in (heel, toe, pelvis, forward))
    times = np.asarray(times, dtype=np.float64)
    from scipy.signal import find_peaks

    f = forward.copy()
    f[:, 2] = 0.0
    f /= np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    ok = np.isfinite(heel).all(1) & np.isfinite(toe).all(1) & np.isfinite(pelvis).all(1) & np.isfinite(f).all(1)
    dt = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
    dist = max(1, int(round(min_interval / dt)))
    out = {}
    for kind, point, sign in (("strike", heel, 1.0), ("off", toe, -1.0)):
        d = sign * _fill_gaps(((point - pelvis) * f).sum(1))
        if not np.isfinite(d).any():
            out[kind] = np.zeros(0, dtype=int)
            continue
        peaks, _ = find_peaks(np.nan_to_num(d, nan=-np.inf), distance=dist, prominence=min_prominence)
        out[kind] = peaks[ok[peaks]].astype(int)
    return out


def time_normalise(signal: np.ndarray, times: np.ndarray, start: float, end: float, points: int = 101) -> np.ndarray:
    """A (T, ...) signal resampled to ``points`` samples from ``start`` to ``end`` seconds (0-100 %
    of a cycle), linearly; NaN where the cycle has untracked frames."""
    signal = np.asarray(signal, dtype=np.float64)
    t = np.linspace(start, end, points)
    flat = signal.reshape(len(signal), -1)
    inside = (times >= start - 1e-9) & (times <= end + 1e-9)
    out = np.stack([np.interp(t, times, flat[:, k]) for k in range(flat.shape[1])], 1)
    if not np.isfinite(flat[inside]).all():
        out[:] = np.nan
    return out.reshape((points,) + signal.shape[1:])


def gait_cycles(events: dict[str, dict[str, np.ndarray]], times: np.ndarray, heels: dict[str, np.ndarray],
                forward: np.ndarray) -> list[dict]:
    """One record per stride (foot strike to the next strike of the same foot).

    Args:
        events: side (``left``/``right``) -> :func:`gait_events`' result.
        times: (T,) seconds.
        heels: side -> (T, 3) heel positions, metres.
        forward: (T, 3) direction of progression.

    Returns:
        records with ``side``, ``cycle``, ``strike_frame``, ``next_strike_frame``, ``off_frame``
        (None without a foot off inside), ``start_s``, ``end_s``, ``stride_time_s``,
        ``stride_length_m`` (the heel's horizontal travel), ``stance_percent``,
        ``speed_m_s``, and ``step_length_m`` (along the progression, from the other heel at
        this strike; None when the other heel is not tracked there).
    """
    times = np.asarray(times, dtype=np.float64)
    f = np.asarray(forward, dtype=np.float64).copy()
    f[:, 2] = 0
    f /= np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    out = []
    for side in ("left", "right"):
        if side not in events:
            continue
        ev = events[side]
        other = heels.get("right" if side == "left" else "left")
        s = np.asarray(ev["strike"], dtype=int)
        for k in range(len(s) - 1):
            a, b = int(s[k]), int(s[k + 1])
            offs = [int(o) for o in ev["off"] if a < o < b]
            h = heels[side]
            stride = float(np.linalg.norm((h[b] - h[a])[:2]))
            T = float(times[b] - times[a])
            step = None
            if other is not None and np.isfinite(other[a]).all():
                step = float(((h[a] - other[a]) * f[a]).sum())
            out.append({"side": side, "cycle": k, "strike_frame": a, "next_strike_frame": b,
                        "off_frame": offs[0] if offs else None, "start_s": float(times[a]), "end_s": float(times[b]),
                        "stride_time_s": T, "stride_length_m": stride,
                        "stance_percent": 100.0 * (times[offs[0]] - times[a]) / T if offs else None,
                        "speed_m_s": stride / T if T > 0 else None, "step_length_m": step})
    return out


def gait_summary(cycles: list[dict]) -> dict:
    """Spatio-temporal parameters over the cycles: per side the means of stride time and length,
    stance percentage, speed and step length, and the cadence (steps per minute, both feet)."""
    out: dict = {}
    for side in ("left", "right"):
        cs = [c for c in cycles if c["side"] == side]
        if not cs:
            continue
        mean = lambda k: (float(np.mean([c[k] for c in cs if c[k] is not None]))  # noqa: E731
                          if any(c[k] is not None for c in cs) else None)
        out[side] = {"cycles": len(cs), **{k: mean(k) for k in ("stride_time_s", "stride_length_m", "stance_percent",
                                                                  "speed_m_s", "step_length_m")}}
    st = [c["stride_time_s"] for c in cycles]
    if st:
        out["cadence_steps_per_min"] = float(2 * 60.0 / np.mean(st))
    return out


def gait_points(poses, rest_frames, rest_joints, foot_length: dict[str, float]) -> dict[str, np.ndarray]:
    """The points the gait events need, from tracked poses: per side the heel (the ankle joint
    centre) and the toe (``foot_length`` metres from it along the foot's long axis), the pelvis
    (the midpoint of the hip joint centres) and the direction of progression (the pelvis's
    anterior axis).

    Args:
        poses: (T, 15, 4, 4) world-from-rest segment transforms; rest_frames (15, 4, 4) and
            rest_joints (14, 3) of the model.
        foot_length: side -> metres from the ankle joint centre to the toe tip.

    Returns:
        ``left_heel``, ``left_toe``, ``right_heel``, ``right_toe``, ``pelvis``, ``forward``: (T, 3).
    """
    from .names import JOINT_INDEX

    P = torch.as_tensor(np.asarray(poses), dtype=torch.float64)
    F = segment_frames(P, torch.as_tensor(np.asarray(rest_frames), dtype=torch.float64)).numpy()
    q = np.asarray(rest_joints, dtype=np.float64)
    Pn = P.numpy()

    def posed(seg: str, joint: str) -> np.ndarray:
        A = Pn[:, SEGMENT_INDEX[seg]]
        return A[:, :3, :3] @ q[JOINT_INDEX[joint]] + A[:, :3, 3]

    out = {"pelvis": 0.5 * (posed("pelvis", "left_hip") + posed("pelvis", "right_hip")),
           "forward": F[:, SEGMENT_INDEX["pelvis"], :3, 0]}
    for side in ("left", "right"):
        heel = posed(f"{side}_foot", f"{side}_ankle")
        z = F[:, SEGMENT_INDEX[f"{side}_foot"], :3, 2]  # toe -> ankle
        out[f"{side}_heel"] = heel
        out[f"{side}_toe"] = heel - float(foot_length[side]) * z
    return out


def pelvis_trunk_angles(pelvis: torch.Tensor, trunk: torch.Tensor, heading: float | None = None) -> dict[str, torch.Tensor]:
    """The pelvis against the floor and the trunk against the pelvis, in three planes.

    The pelvis is expressed in a *progression frame*: Z up, X horizontal along ``heading`` (default
    the circular mean of the pelvis's horizontal anterior axis over the frames, so that a walk's
    pelvis rotation swings about 0), and the trunk in the pelvis frame; each is decomposed with
    the same Y–X'–Z'' Cardan sequence as the joints (:func:`cardan_yxz`). Signs:

    - pelvis: tilt (+ anterior: the pelvis's proximal axis leans forwards), obliquity (+ the left
      side up: the proximal axis leans to the right), rotation (+ facing left of the progression:
      the right side forwards);
    - trunk: flexion (+ forwards), lateral bending (+ to the right), rotation (+ to the left).

    Args:
        pelvis, trunk: (T, 4, 4) or (T, 3, 3) world anatomical frames (X anterior, Y left, Z up).
        heading: progression direction, radians from world X towards world Y; optional.

    Returns:
        ``pelvis`` and ``trunk``: (T, 3) degrees; NaN where a frame is NaN.
    """
    rp = _rotation_part(pelvis, "pelvis").to(torch.float64)
    rt = _rotation_part(trunk, "trunk").to(device=rp.device, dtype=torch.float64)
    if heading is None:
        x = rp[..., :2, 0]
        ok = torch.isfinite(x).all(-1)
        heading = float(torch.atan2(x[ok, 1].sum(), x[ok, 0].sum())) if bool(ok.any()) else 0.0
    c, s = math.cos(heading), math.sin(heading)
    prog = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64, device=rp.device)
    pel = torch.rad2deg(cardan_yxz(prog.T @ rp))
    tru = torch.rad2deg(cardan_yxz(rp.transpose(-1, -2) @ rt))
    return {"pelvis": pel, "trunk": tru}
