"""Procedural, deterministic motions for synthetic captures.

A :class:`Motion` is what :func:`torchmocap.body.forward_kinematics` consumes: per-frame local
segment rotations (T, S, 3, 3) and a root (pelvis origin) displacement (T, 3).

Convention:
    - Subject rest pose facing +X, the subject's left along +Y, Z up (the body module's rest
      pose). A local rotation is the rotation of a segment relative to its parent, about its
      proximal joint, **in the axes of the segment's rest anatomical frame** (X anterior,
      Y left, Z proximal), exactly as :func:`torchmocap.body.forward_kinematics` applies it.
    - Every joint rotation is built as the Grood–Suntay Cardan sequence ``Ry(a) Rx(b) Rz(c)``
      of :func:`torchmocap.kinematics.cardan_yxz` from clinical angles with Plug-in Gait signs
      (flexion, adduction, internal rotation; ankle: dorsiflexion, inversion, internal rotation),
      see :func:`joint_rotation`. So for segments whose rest frames are aligned (legs), the
      angles that :func:`torchmocap.kinematics.joint_angles` reads back from the posed frames are
      the prescribed ones plus the model's rest-pose offset.
    - Pelvis, trunk and head ("axial" segments, Z up): ``a`` > 0 tilts the segment forwards
      (anterior tilt / trunk flexion), ``b`` > 0 tilts it to the subject's right, ``c`` > 0
      turns its front to the subject's left. The root rotation is ``Rz(heading) Ry(a) Rx(b) Rz(c)``.
    - Radians inside; the ``angles`` record of a motion is in degrees (an output).
    - Vertical placement is left to :func:`ground`, which needs the subject: motions give the
      horizontal root path and ``root_translation[:, 2] = 0``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from scipy.interpolate import CubicSpline, PchipInterpolator

from .. import names
from ..errors import ConfigError, ShapeError, check_shape

__all__ = [
    "Motion",
    "joint_rotation",
    "axial_rotation",
    "gait",
    "squat",
    "throw",
    "turn",
    "pivot",
    "jacks",
    "lunge",
    "rom",
    "stand",
    "MOTIONS",
    "get_motion",
    "ground",
]

S = names.NUM_SEGMENTS
_CONTACTS = ("floor", "feet", "walk", "none")


@dataclass
class Motion:
    """A motion for forward kinematics.

    Attributes:
        name: the motion's name (a key of :data:`MOTIONS`).
        fps: frames per second.
        local_rotations: (T, S, 3, 3) float64 local rotations (see the module convention).
        root_translation: (T, 3) float64 displacement of the pelvis origin, metres.
        contact: how :func:`ground` places it: ``"floor"`` (lowest foot point on the floor in
            every frame), ``"feet"`` (also keep the mean of the ankles at its first-frame
            horizontal position: both feet planted), ``"walk"`` (also move the root along x so
            that the stance ankle does not slide), ``"none"``.
        angles: the prescribed clinical angles, joint name (or ``"pelvis"``) -> (T, 3) degrees.
    """

    name: str
    fps: float
    local_rotations: torch.Tensor
    root_translation: torch.Tensor
    contact: str = "floor"
    angles: dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_shape(self.local_rotations, ["T", str(S), "3", "3"], "local_rotations")
        check_shape(self.root_translation, [str(self.local_rotations.shape[0]), "3"], "root_translation")
        if self.contact not in _CONTACTS:
            raise ConfigError(
                f"motion {self.name!r}: contact must be one of {_CONTACTS}, got {self.contact!r}"
            )

    @property
    def num_frames(self) -> int:
        return int(self.local_rotations.shape[0])

    @property
    def times(self) -> torch.Tensor:
        """(T,) frame times in seconds."""
        return torch.arange(self.num_frames, dtype=torch.float64) / self.fps

    def with_root_translation(self, root_translation: torch.Tensor) -> "Motion":
        """A copy with another (T, 3) root translation."""
        return Motion(self.name, self.fps, self.local_rotations, root_translation, self.contact,
                      dict(self.angles))


# --------------------------------------------------------------------------- rotations
def _rx(a: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(*a.shape, 3, 3)


def _ry(a: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(*a.shape, 3, 3)


def _rz(a: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(*a.shape, 3, 3)


_FLEX_SIGN = {"knee": 1.0, "hip": -1.0, "ankle": -1.0, "shoulder": -1.0, "elbow": -1.0, "wrist": -1.0}


def joint_rotation(joint: str, flexion, adduction=0.0, rotation=0.0) -> torch.Tensor:
    """A limb joint's local rotation from clinical angles (Plug-in Gait signs).

    The inverse of :func:`torchmocap.kinematics.joint_angles` for aligned rest frames: with
    s = +1 (right) or -1 (left), ``R = Ry(a) Rx(b) Rz(c)`` where, for knee: a = flexion; for hip,
    shoulder, elbow, wrist: a = -flexion; b = s·adduction, c = s·internal rotation; for the ankle
    (``flexion`` = dorsiflexion, ``adduction`` = inversion, ``rotation`` = internal rotation):
    a = -dorsiflexion, b = s·internal rotation, c = s·inversion (the foot frame's X is dorsal
    and Z along the foot).

    Args:
        joint: a limb joint name of :data:`torchmocap.names.JOINTS` ("left_knee", ...).
        flexion, adduction, rotation: (T,) tensors or floats, radians.

    Returns:
        (T, 3, 3) (or (3, 3)) float64 rotations.
    """
    side, _, kind = joint.partition("_")
    if side not in ("left", "right") or kind not in _FLEX_SIGN:
        raise ConfigError(f"joint_rotation: expected a limb joint like 'left_knee', got {joint!r}")
    s = 1.0 if side == "right" else -1.0
    f, ad, r = (torch.as_tensor(x, dtype=torch.float64) for x in (flexion, adduction, rotation))
    f, ad, r = torch.broadcast_tensors(f, ad, r)
    if kind == "ankle":
        return _ry(-f) @ _rx(s * r) @ _rz(s * ad)
    return _ry(_FLEX_SIGN[kind] * f) @ _rx(s * ad) @ _rz(s * r)


def axial_rotation(tilt, lateral=0.0, twist=0.0, heading=0.0) -> torch.Tensor:
    """``Rz(heading) Ry(tilt) Rx(lateral) Rz(twist)`` for pelvis, trunk or head (radians).

    tilt > 0 leans forwards, lateral > 0 leans to the subject's right, twist and heading > 0
    turn the front to the subject's left (counter-clockwise seen from above).

    Returns:
        (T, 3, 3) (or (3, 3)) float64 rotations.
    """
    t, l, w, h = (torch.as_tensor(x, dtype=torch.float64) for x in (tilt, lateral, twist, heading))
    t, l, w, h = torch.broadcast_tensors(t, l, w, h)
    return _rz(h) @ _ry(t) @ _rx(l) @ _rz(w)


class _Builder:
    """Collects per-joint angle curves (degrees) and assembles a :class:`Motion`."""

    def __init__(self, T: int, fps: float):
        if int(T) < 1:
            raise ConfigError(f"motion: the number of frames must be at least 1, got {T}")
        if not fps > 0:
            raise ConfigError(f"motion: fps must be positive, got {fps}")
        self.T, self.fps = int(T), float(fps)
        self.t = np.arange(self.T) / self.fps
        self.zero = np.zeros(self.T)
        self.curves: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.heading = np.zeros(self.T)
        self.root = np.zeros((self.T, 3))

    def set(self, joint: str, flex=0.0, add=0.0, rot=0.0) -> None:
        z = self.zero
        self.curves[joint] = tuple(np.broadcast_to(np.asarray(x, dtype=np.float64) + z, (self.T,)).copy()
                                   for x in (flex, add, rot))

    def build(self, name: str, contact: str) -> Motion:
        R = torch.eye(3, dtype=torch.float64).repeat(self.T, S, 1, 1)
        angles: dict[str, torch.Tensor] = {}
        for joint, (f, a, r) in self.curves.items():
            ft, at, rt = (torch.deg2rad(torch.from_numpy(x)) for x in (f, a, r))
            angles[joint] = torch.from_numpy(np.stack([f, a, r], -1))
            if joint == "pelvis":
                R[:, 0] = axial_rotation(ft, at, rt, torch.deg2rad(torch.from_numpy(self.heading)))
                continue
            seg = names.JOINT_SEGMENTS[joint][1]
            si = names.SEGMENT_INDEX[seg]
            if joint in ("lumbar", "neck"):
                R[:, si] = axial_rotation(ft, at, rt)
            else:
                R[:, si] = joint_rotation(joint, ft, at, rt)
        if "pelvis" not in self.curves and np.any(self.heading):
            R[:, 0] = axial_rotation(0.0, 0.0, 0.0, torch.deg2rad(torch.from_numpy(self.heading)))
        angles["heading"] = torch.from_numpy(np.stack([self.heading, self.zero, self.zero], -1))
        return Motion(name, self.fps, R, torch.from_numpy(self.root.copy()), contact, angles)


def _periodic(keys: list[tuple[float, float]]) -> CubicSpline:
    x = np.array([k[0] for k in keys])
    y = np.array([k[1] for k in keys])
    return CubicSpline(x, y, bc_type="periodic")


def _keyed(keys: list[tuple[float, float]], u: np.ndarray) -> np.ndarray:
    x = np.array([k[0] for k in keys])
    y = np.array([k[1] for k in keys])
    return PchipInterpolator(x, y, extrapolate=True)(np.clip(u, x[0], x[-1]))


# --------------------------------------------------------------------------- motions
# Normal gait, one stride from heel strike of that leg (phase 0) to the next; degrees.
_HIP_FLEX = _periodic([(0, 28), (0.1, 25), (0.3, 8), (0.5, -10), (0.6, -5), (0.75, 18), (0.87, 31), (1.0, 28)])
_KNEE_FLEX = _periodic([(0, 4), (0.12, 17), (0.25, 10), (0.4, 4), (0.55, 14), (0.62, 37), (0.72, 60),
                        (0.8, 50), (0.9, 20), (1.0, 4)])
_ANKLE_DF = _periodic([(0, 0), (0.08, -6), (0.3, 5), (0.45, 10), (0.58, -5), (0.65, -18), (0.75, -8),
                       (0.88, 2), (1.0, 0)])
_HIP_ADD = _periodic([(0, 1), (0.15, 6), (0.5, -1), (0.7, -5), (0.9, -1), (1.0, 1)])
_HIP_ROT = _periodic([(0, 3), (0.3, -2), (0.6, -5), (0.85, 2), (1.0, 3)])


def gait(
    T: int,
    fps: float = 60.0,
    speed: float = 1.3,
    stride_period: float = 1.1,
    arm_adduction_deg: float = 35.0,
    start_x: float | None = None,
    planted: bool = True,
) -> Motion:
    """Level walking along +X (the rest facing direction).

    Sagittal hip, knee and ankle curves follow normal adult gait (knee ~60° peak swing
    flexion, hip +30°/-10°, ankle +10°/-18°), with small hip ab/adduction and rotation, pelvic
    tilt/obliquity/rotation, counter-rotating trunk, arm swing opposite to the legs and
    flexed elbows. The right leg lags the left by half a stride.

    Args:
        T: number of frames.
        fps: frames per second.
        speed: walking speed of the root path, m/s. With ``planted`` (the default),
            :func:`ground` replaces the x path by the one that keeps the stance foot still, so
            the speed follows from the stride (about 0.9–1.1 m/s for an adult with these angles)
            and ``speed`` only sets the path before grounding.
        stride_period: seconds per stride (two steps).
        arm_adduction_deg: shoulder adduction bringing the arms down from the rest A-pose.
        start_x: pelvis x displacement at frame 0; default centres the walk on the origin.
        planted: contact ``"walk"`` (no foot sliding) instead of ``"floor"`` (constant speed).

    Returns:
        a :class:`Motion` with contact ``"walk"`` (or ``"floor"``).
    """
    b = _Builder(T, fps)
    ph = b.t / stride_period
    for side, off in (("left", 0.0), ("right", 0.5)):
        p = (ph + off) % 1.0
        contra = (ph + off + 0.5) % 1.0
        b.set(f"{side}_hip", _HIP_FLEX(p), _HIP_ADD(p), _HIP_ROT(p))
        b.set(f"{side}_knee", _KNEE_FLEX(p), 0.0, 0.0)
        b.set(f"{side}_ankle", _ANKLE_DF(p), 0.0, 0.0)
        # the arm swings with the opposite leg
        sh = 0.6 * (_HIP_FLEX(contra) - 9.0)
        b.set(f"{side}_shoulder", sh, arm_adduction_deg, 0.0)
        b.set(f"{side}_elbow", 22.0 + 0.5 * sh, 0.0, 0.0)
    w = 2 * np.pi * ph
    b.set("pelvis", 8.0 + 2.0 * np.cos(2 * w), 4.0 * np.sin(w), 5.0 * np.cos(w))
    b.set("lumbar", 3.0, -2.0 * np.sin(w), -7.0 * np.cos(w))
    b.set("neck", -3.0, 0.0, 2.0 * np.cos(w))
    dist = speed * b.t
    x0 = -0.5 * speed * (b.T - 1) / b.fps if start_x is None else start_x
    b.root[:, 0] = x0 + dist
    b.root[:, 1] = 0.02 * np.sin(w)  # lateral sway towards the stance leg
    return b.build("gait", "walk" if planted else "floor")


def squat(
    T: int,
    fps: float = 60.0,
    period: float = 3.0,
    depth_deg: float = 100.0,
    valgus_deg: float = 12.0,
    arm_adduction_deg: float = 35.0,
) -> Motion:
    """Bodyweight squats with dynamic knee valgus (a frontal-plane knee collapse).

    Each repetition (``period`` seconds) goes from standing to ``depth_deg`` knee flexion and
    back. Hip flexion = knee flexion - dorsiflexion + pelvic tilt keeps the feet flat; the knees
    move into valgus (knee abduction, negative Plug-in Gait adduction) together with hip
    adduction and internal rotation, in proportion to the depth. The arms reach forwards.

    Args:
        T: number of frames.
        fps: frames per second.
        period: seconds per repetition.
        depth_deg: peak knee flexion.
        valgus_deg: peak knee valgus (knee abduction) at the bottom.
        arm_adduction_deg: shoulder adduction bringing the arms down from the rest A-pose.

    Returns:
        a :class:`Motion` with contact ``"feet"`` (both feet planted).
    """
    b = _Builder(T, fps)
    p = 0.5 * (1 - np.cos(2 * np.pi * b.t / period))  # 0 standing .. 1 bottom
    knee = depth_deg * p
    dorsi = 0.28 * depth_deg * p
    tilt = 0.12 * depth_deg * p
    hip = knee - dorsi + tilt
    for side in ("left", "right"):
        b.set(f"{side}_hip", hip, 8.0 * p, 10.0 * p)
        b.set(f"{side}_knee", knee, -valgus_deg * p, 0.0)
        b.set(f"{side}_ankle", dorsi, 0.0, 0.0)
        b.set(f"{side}_shoulder", 80.0 * p, arm_adduction_deg * (1 - 0.6 * p), 0.0)
        b.set(f"{side}_elbow", 10.0, 0.0, 0.0)
    b.set("pelvis", tilt, 0.0, 0.0)
    b.set("lumbar", 0.15 * depth_deg * p, 0.0, 0.0)
    b.set("neck", -0.2 * depth_deg * p, 0.0, 0.0)
    return b.build("squat", "feet")


def throw(
    T: int,
    fps: float = 60.0,
    duration: float = 1.6,
    stride: float = 0.5,
    arm_adduction_deg: float = 35.0,
) -> Motion:
    """A right-handed overarm throw: wind-up, stride, arm cocking, release, follow-through.

    Keyframed (monotone cubic interpolation) over ``duration`` seconds, then held. Large
    pelvis and trunk rotations (±45°), shoulder abduction ~90° with external rotation while
    cocking, elbow extension at release, a forward stride of the left leg.

    Args:
        T: number of frames.
        fps: frames per second.
        duration: seconds from the first movement to the end of the follow-through.
        stride: forward pelvis travel, metres.
        arm_adduction_deg: shoulder adduction of the relaxed (left) arm from the rest A-pose.

    Returns:
        a :class:`Motion` with contact ``"floor"``.
    """
    b = _Builder(T, fps)
    u = b.t / duration  # 0 .. 1
    k = lambda keys: _keyed(keys, u)  # noqa: E731
    # times: 0 set, 0.3 wind-up (left knee up), 0.55 foot plant, 0.7 release, 1.0 follow-through
    heading = k([(0, 0), (0.3, -40), (0.55, -30), (0.7, 20), (1.0, 35)])
    b.heading = heading
    b.set("pelvis", k([(0, 0), (0.3, -3), (0.55, 5), (0.7, 12), (1.0, 15)]), 0.0, 0.0)
    b.set("lumbar", k([(0, 0), (0.3, -5), (0.55, 0), (0.7, 15), (1.0, 30)]),
          k([(0, 0), (0.3, 8), (0.55, 10), (0.7, -5), (1.0, -10)]),
          k([(0, 0), (0.3, -15), (0.55, -20), (0.7, 15), (1.0, 20)]))
    b.set("right_shoulder", k([(0, 0), (0.3, -20), (0.55, 10), (0.7, 60), (1.0, 40)]),
          k([(0, arm_adduction_deg), (0.3, -50), (0.55, -80), (0.7, -60), (1.0, 10)]),
          k([(0, 0), (0.3, -40), (0.55, -80), (0.7, 0), (1.0, 40)]))
    b.set("right_elbow", k([(0, 20), (0.3, 60), (0.55, 95), (0.7, 15), (1.0, 30)]), 0.0, 0.0)
    b.set("left_shoulder", k([(0, 0), (0.3, 60), (0.55, 70), (0.7, 20), (1.0, -10)]),
          k([(0, arm_adduction_deg), (0.3, 0), (0.55, -10), (0.7, 10), (1.0, arm_adduction_deg)]), 0.0)
    b.set("left_elbow", k([(0, 20), (0.3, 40), (0.55, 60), (0.7, 80), (1.0, 60)]), 0.0, 0.0)
    b.set("left_hip", k([(0, 0), (0.3, 55), (0.55, 30), (0.7, 35), (1.0, 40)]), 0.0, 0.0)
    b.set("left_knee", k([(0, 0), (0.3, 70), (0.55, 20), (0.7, 30), (1.0, 35)]), 0.0, 0.0)
    b.set("left_ankle", k([(0, 0), (0.3, -15), (0.55, 5), (0.7, 10), (1.0, 10)]), 0.0, 0.0)
    b.set("right_hip", k([(0, 0), (0.3, 10), (0.55, -10), (0.7, -15), (1.0, 10)]), 0.0,
          k([(0, 0), (0.3, 0), (0.55, 10), (0.7, 20), (1.0, 20)]))
    b.set("right_knee", k([(0, 0), (0.3, 20), (0.55, 15), (0.7, 30), (1.0, 45)]), 0.0, 0.0)
    b.set("right_ankle", k([(0, 0), (0.3, 5), (0.55, 0), (0.7, -10), (1.0, -20)]), 0.0, 0.0)
    b.set("neck", k([(0, 0), (0.7, -10), (1.0, -15)]), 0.0, k([(0, 0), (0.3, 35), (0.55, 30), (0.7, -15), (1.0, -30)]))
    b.root[:, 0] = k([(0, 0), (0.3, 0.0), (0.55, 0.6 * stride), (0.7, 0.85 * stride), (1.0, stride)]) - 0.5 * stride
    return b.build("throw", "floor")


def turn(
    T: int,
    fps: float = 60.0,
    duration: float = 3.0,
    steps: int = 6,
    angle_deg: float = 360.0,
    arm_adduction_deg: float = 35.0,
) -> Motion:
    """A full pivot on the spot: the heading goes smoothly through ``angle_deg`` (default 360°).

    The feet step alternately (hip and knee flexion bumps) while the body turns, the arms
    swing out slightly. The pelvis stays above the origin horizontally.

    Args:
        T: number of frames.
        fps: frames per second.
        duration: seconds for the whole turn, then held.
        steps: number of steps (alternating legs, the left first).
        angle_deg: total heading change, counter-clockwise seen from above (to the left).
        arm_adduction_deg: shoulder adduction bringing the arms down from the rest A-pose.

    Returns:
        a :class:`Motion` with contact ``"floor"``.
    """
    b = _Builder(T, fps)
    u = np.clip(b.t / duration, 0, 1)
    b.heading = angle_deg * (u - np.sin(2 * np.pi * u) / (2 * np.pi))  # smooth start and stop
    n = max(int(steps), 1)
    step = u * n
    idx = np.minimum(np.floor(step), n - 1)
    local = step - idx
    bump = np.sin(np.pi * local) ** 2 * (u < 1)
    for side, parity in (("left", 0), ("right", 1)):
        on = ((idx % 2) == parity) * bump
        b.set(f"{side}_hip", 25.0 * on, 0.0, 0.0)
        b.set(f"{side}_knee", 45.0 * on, 0.0, 0.0)
        b.set(f"{side}_ankle", 10.0 * on, 0.0, 0.0)
        b.set(f"{side}_shoulder", 10.0 * np.sin(np.pi * u), arm_adduction_deg - 15.0 * np.sin(np.pi * u), 0.0)
        b.set(f"{side}_elbow", 30.0, 0.0, 0.0)
    b.set("pelvis", 5.0, 0.0, 0.0)
    b.set("lumbar", 0.0, 0.0, 10.0 * np.sin(2 * np.pi * u))
    return b.build("turn", "floor")


def pivot(
    T: int,
    fps: float = 60.0,
    duration: float = 2.0,
    angle_deg: float = 120.0,
    start_heading_deg: float = 30.0,
    knee_lift_deg: float = 70.0,
    arm_adduction_deg: float = 35.0,
) -> Motion:
    """A turn in place on the right foot with the left knee lifted and the right arm raised.

    The heading goes from ``start_heading_deg`` through ``angle_deg`` (counter-clockwise seen
    from above) while the left hip flexes to ``knee_lift_deg`` (the knee a little more) and the
    right arm rises forwards above shoulder height; the pelvis sways over the stance foot. The
    subject does not walk, but the centre of volume moves (the lifted thigh, the arm, the sway):
    a heading taken from the centre's trajectory is wrong here, which is what the motion is for.

    Args:
        T: number of frames.
        fps: frames per second.
        duration: seconds for the whole movement, then held.
        angle_deg: heading change.
        start_heading_deg: heading of the first frame (not a yaw hypothesis of the tracker).
        knee_lift_deg: peak left hip flexion.
        arm_adduction_deg: shoulder adduction of the relaxed (left) arm from the rest A-pose.

    Returns:
        a :class:`Motion` with contact ``"floor"``.
    """
    b = _Builder(T, fps)
    u = b.t / duration
    k = lambda keys: _keyed(keys, u)  # noqa: E731
    b.heading = start_heading_deg + angle_deg * k([(0, 0), (0.2, 0.05), (0.6, 0.6), (0.85, 0.95), (1.0, 1.0)])
    lift = k([(0, 0), (0.25, 0.7), (0.45, 1.0), (0.7, 1.0), (0.9, 0.3), (1.0, 0.0)])
    b.set("left_hip", knee_lift_deg * lift, -5.0 * lift, 0.0)
    b.set("left_knee", (knee_lift_deg + 20.0) * lift, 0.0, 0.0)
    b.set("left_ankle", -15.0 * lift, 0.0, 0.0)
    b.set("right_hip", 5.0 * lift, 4.0 * lift, 0.0)
    b.set("right_knee", 10.0 * lift, 0.0, 0.0)
    raise_ = k([(0, 0), (0.3, 0.5), (0.55, 1.0), (0.8, 1.0), (1.0, 0.6)])
    b.set("right_shoulder", 150.0 * raise_, arm_adduction_deg * (1 - raise_), 0.0)
    b.set("right_elbow", 20.0 + 10.0 * raise_, 0.0, 0.0)
    b.set("left_shoulder", 10.0 * lift, arm_adduction_deg - 20.0 * lift, 0.0)
    b.set("left_elbow", 30.0 + 30.0 * lift, 0.0, 0.0)
    b.set("pelvis", 5.0 * lift, 0.0, 0.0)
    b.set("lumbar", -5.0 * raise_, 6.0 * lift, 0.0)
    # sway over the right (stance) foot, in the pelvis's own frame: its right is -Y turned by the heading
    h = np.radians(b.heading)
    b.root[:, 0] = 0.06 * lift * np.sin(h)
    b.root[:, 1] = -0.06 * lift * np.cos(h)
    return b.build("pivot", "floor")


def jacks(
    T: int,
    fps: float = 60.0,
    period: float = 1.2,
    arm_abduction_deg: float = 120.0,
    leg_abduction_deg: float = 15.0,
    arm_adduction_deg: float = 35.0,
) -> Motion:
    """Jumping jacks on the spot, without the jump: arms and legs abduct and come back.

    Each repetition (``period`` seconds) raises the arms sideways from hanging
    (``arm_adduction_deg``) by ``arm_abduction_deg`` in the frontal plane, and spreads the legs by
    ``leg_abduction_deg`` at each hip with a slight knee bend; the pelvis stays above the origin.
    A frontal-plane, standing-in-place motion (the first frame's heading cannot come from the
    centre's travel).

    Args:
        T: number of frames.
        fps: frames per second.
        period: seconds per repetition.
        arm_abduction_deg: shoulder abduction added at the top.
        leg_abduction_deg: hip abduction at the top (each side).
        arm_adduction_deg: shoulder adduction bringing the arms down from the rest A-pose.

    Returns:
        a :class:`Motion` with contact ``"floor"``.
    """
    b = _Builder(T, fps)
    p = 0.5 * (1 - np.cos(2 * np.pi * b.t / period))  # 0 arms down, legs together .. 1 spread
    for side in ("left", "right"):
        b.set(f"{side}_shoulder", 5.0 * p, arm_adduction_deg - arm_abduction_deg * p, 0.0)
        b.set(f"{side}_elbow", 15.0 - 10.0 * p, 0.0, 0.0)
        b.set(f"{side}_hip", 3.0 * p, -leg_abduction_deg * p, 0.0)
        b.set(f"{side}_knee", 10.0 * p, 0.0, 0.0)
        b.set(f"{side}_ankle", 3.0 * p, 0.0, 0.0)
    b.set("neck", -3.0 * p, 0.0, 0.0)
    return b.build("jacks", "floor")


def lunge(
    T: int,
    fps: float = 60.0,
    period: float = 2.0,
    front: str = "left",
    arm_adduction_deg: float = 35.0,
) -> Motion:
    """Static lunges (split squats): feet planted in a split stance, the body lowered and raised.

    Each repetition (``period`` seconds) goes from the stance (front hip 25°, rear hip −20°, both
    knees at 5°) to the bottom: the front hip at 80° and knee at 95°, the rear thigh near vertical
    (hip 5°) with its knee at 95°, the rear ankle plantar-flexed onto the toes. Deep flexion of
    both knees and one hip, as in a squat, but asymmetric and in a stride.

    Args:
        T: number of frames.
        fps: frames per second.
        period: seconds per repetition.
        front: the leg in front, ``"left"`` or ``"right"``.
        arm_adduction_deg: shoulder adduction bringing the arms down from the rest A-pose.

    Returns:
        a :class:`Motion` with contact ``"feet"`` (both feet planted).
    """
    if front not in ("left", "right"):
        raise ConfigError(f"lunge: front must be 'left' or 'right', got {front!r}")
    rear = "right" if front == "left" else "left"
    b = _Builder(T, fps)
    p = 0.5 * (1 - np.cos(2 * np.pi * b.t / period))  # 0 stance .. 1 bottom
    b.set(f"{front}_hip", 25.0 + 55.0 * p, 0.0, 0.0)
    b.set(f"{front}_knee", 5.0 + 90.0 * p, 0.0, 0.0)
    b.set(f"{front}_ankle", 25.0 * p, 0.0, 0.0)
    b.set(f"{rear}_hip", -20.0 + 25.0 * p, 0.0, 0.0)
    b.set(f"{rear}_knee", 5.0 + 90.0 * p, 0.0, 0.0)
    b.set(f"{rear}_ankle", -25.0 * p, 0.0, 0.0)
    for side in ("left", "right"):
        b.set(f"{side}_shoulder", 10.0 * p, arm_adduction_deg, 0.0)
        b.set(f"{side}_elbow", 15.0, 0.0, 0.0)
    b.set("pelvis", 5.0 + 5.0 * p, 0.0, 0.0)
    b.set("lumbar", -5.0 * p, 0.0, 0.0)
    return b.build("lunge", "feet")


def rom(
    T: int,
    fps: float = 60.0,
    duration: float = 6.0,
    arm_adduction_deg: float = 35.0,
) -> Motion:
    """A functional calibration trial ("range of motion"): every joint moves in two planes.

    What a gait lab records before the trials to locate a subject's joint centres functionally
    (the star-arc and circumduction movements of SCoRE / Ehrig et al. 2006): a joint centre is
    only identifiable from the motion of the two segments about it if it rotates about more than
    one axis. Over ``duration`` seconds the arms circle at the shoulders with internal/external
    rotation, the elbows flex and pronate, the wrists flex and deviate, the trunk and head bend
    forwards, sideways and twist; the left leg circles at the hip with knee flexion and ankle
    circles during the first half while the right leg stands, then the right leg (the mirror).
    Each lifted leg starts and ends in the rest pose (a smooth envelope), so the trial is
    continuous.

    Args:
        T: number of frames.
        fps: frames per second.
        duration: seconds of the whole trial.
        arm_adduction_deg: shoulder adduction about which the arms circle.

    Returns:
        a :class:`Motion` with contact ``"floor"`` (the standing foot on the floor).
    """
    b = _Builder(T, fps)
    u = np.clip(b.t / duration, 0, 1)
    two = 2 * np.pi
    for side, ph in (("left", 0.0), ("right", 0.5)):
        # arms: a full shoulder circle, rotation at another rate; elbows and wrists likewise
        b.set(f"{side}_shoulder", 45.0 + 45.0 * np.sin(two * u + ph),
              arm_adduction_deg - 30.0 - 35.0 * np.cos(two * u + ph), 30.0 * np.sin(two * 1.5 * u))
        b.set(f"{side}_elbow", 60.0 - 45.0 * np.cos(two * 1.5 * u + ph), 0.0, 35.0 * np.sin(two * u))
        b.set(f"{side}_wrist", 30.0 * np.sin(two * 2 * u), 15.0 * np.cos(two * 1.5 * u), 0.0)
        # legs: this leg's half of the trial, the other leg standing
        half = (u < 0.5) if side == "left" else (u >= 0.5)
        v = np.clip(2 * u - (0.0 if side == "left" else 1.0), 0, 1)
        env = np.sin(np.pi * v) ** 2 * half
        b.set(f"{side}_hip", env * (25.0 + 25.0 * np.sin(two * v)), env * (-15.0 + 15.0 * np.cos(two * v)),
              env * 15.0 * np.sin(two * 1.5 * v))
        b.set(f"{side}_knee", 5.0 + env * (35.0 - 30.0 * np.cos(two * 1.5 * v)), 0.0, env * 15.0 * np.sin(two * v))
        b.set(f"{side}_ankle", env * 20.0 * np.sin(two * 1.5 * v), env * 15.0 * np.cos(two * v), 0.0)
    b.set("lumbar", 12.0 * np.sin(two * u), 10.0 * np.sin(two * 1.5 * u), 20.0 * np.sin(two * 0.5 * u))
    b.set("neck", 15.0 * np.sin(two * 1.5 * u), 12.0 * np.cos(two * u), 30.0 * np.sin(two * u))
    return b.build("rom", "floor")


def stand(T: int, fps: float = 60.0, arm_adduction_deg: float = 0.0) -> Motion:
    """The rest pose held still (optionally with the arms brought down).

    Returns:
        a :class:`Motion` with contact ``"floor"``.
    """
    b = _Builder(T, fps)
    if arm_adduction_deg:
        for side in ("left", "right"):
            b.set(f"{side}_shoulder", 0.0, arm_adduction_deg, 0.0)
    return b.build("stand", "floor")


MOTIONS: dict[str, Callable[..., Motion]] = {
    "gait": gait,
    "squat": squat,
    "throw": throw,
    "turn": turn,
    "pivot": pivot,
    "jacks": jacks,
    "lunge": lunge,
    "rom": rom,
    "stand": stand,
}
"""Motion name -> generator ``f(T, fps, **options) -> Motion``."""


def get_motion(name: str, T: int, fps: float = 60.0, **options) -> Motion:
    """Generate the motion called ``name`` (a key of :data:`MOTIONS`)."""
    if name not in MOTIONS:
        raise ConfigError(f"unknown motion {name!r}; known motions: {sorted(MOTIONS)}")
    return MOTIONS[name](T, fps, **options)


# --------------------------------------------------------------------------- grounding
def ground(motion: Motion, model, clearance: float = 0.0) -> Motion:
    """Place a motion on the floor for one subject.

    Adds a per-frame root displacement so that the lowest foot vertex touches z = ``clearance``
    (every contact but "none"). With "feet", also keeps the mean of the two ankle joints at its
    horizontal first-frame position plus the motion's own horizontal root path relative to its
    first frame (both feet planted for a motion without root path). With "walk", the root's x
    path is replaced by the one that keeps the stance foot (the ankle moving backwards fastest
    relative to the body) from sliding along x, centred like the motion's own path. A translation of the root moves
    every point by the same amount, so one pass is exact.

    Args:
        motion: the motion.
        model: an object with ``vertices`` (V, 3), ``labels`` (V,), ``joints`` (J, 3) and
            ``forward_kinematics(local_rotations, root_translation)`` (an
            :class:`~torchmocap.body.ArticulatedModel`).
        clearance: height of the lowest foot point, metres.

    Returns:
        a new :class:`Motion` with the adjusted root translation.
    """
    if motion.contact == "none":
        return motion
    dt = model.vertices.dtype
    rot = motion.local_rotations.to(dt)
    tr = motion.root_translation.to(dt).clone()
    feet = [names.SEGMENT_INDEX["left_foot"], names.SEGMENT_INDEX["right_foot"]]
    ank = [names.JOINT_INDEX["left_ankle"], names.JOINT_INDEX["right_ankle"]]
    q = model.joints[ank]  # (2, 3)
    sel = [model.labels == f for f in feet]
    if not all(bool(s.any()) for s in sel):
        raise ShapeError("ground: the model has no vertices labelled left_foot or right_foot")

    def feet_state(translation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        poses = model.forward_kinematics(rot, translation)  # (T, S, 4, 4)
        lows = []
        for f, s in zip(feet, sel):
            P = poses[:, f]  # (T, 4, 4)
            lows.append((P[:, 2, :3] @ model.vertices[s].T + P[:, 2, 3:4]).amin(-1))  # (T,)
        A = poses[:, feet]  # (T, 2, 4, 4)
        ankles = (A[..., :3, :3] @ q.unsqueeze(-1)).squeeze(-1) + A[..., :3, 3]
        return torch.stack(lows, -1), ankles  # (T, 2), (T, 2, 3)

    if motion.contact == "walk":
        flat = tr.clone()
        flat[:, 0] = 0
        _, ankles = feet_state(flat)
        T = tr.shape[0]
        x = torch.zeros(T, dtype=dt, device=tr.device)
        if T > 1:
            # the stance foot is the one moving backwards (relative to the body) the most; the
            # body moves forwards by as much, so that foot stays still
            step = torch.diff(ankles[..., 0], dim=0).amin(-1)  # (T-1,)
            x[1:] = -torch.cumsum(step, 0)
        x = x - 0.5 * (x[0] + x[-1]) + 0.5 * (tr[0, 0] + tr[-1, 0])
        tr[:, 0] = x
    low, ankles = feet_state(tr)
    shift = torch.zeros_like(tr)
    shift[:, 2] = clearance - low.amin(-1)
    if motion.contact == "feet":
        mid = ankles[..., :2].mean(-2)  # (T, 2)
        target = mid[0] + (tr[:, :2] - tr[0, :2])
        shift[:, :2] = target - mid
    return motion.with_root_translation((tr + shift).to(torch.float64))
