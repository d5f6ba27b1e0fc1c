"""Retarget BVH motion capture (e.g. the CMU database) onto the 15-segment body model.

:func:`retarget_bvh` turns a BVH file into a :class:`~torchmocap.synthetic.motions.Motion` for one
subject (an :class:`~torchmocap.body.ArticulatedModel`), ready for
:func:`~torchmocap.synthetic.motions.ground` and :func:`~torchmocap.synthetic.synth.synthesize`.

Method (delta rotations from the BVH rest pose):
    1. The file is parsed with :func:`torchmocap.io.bvh.read_bvh` and posed with
       :func:`torchmocap.io.bvh.bvh_forward_kinematics` (``up="y"``: the file is Y up; the
       conversion to our Z-up metres happens there, at the edge). The same forward kinematics
       with all channels zero gives the BVH rest pose (a T-pose for CMU).
    2. The BVH world is turned about Z so that its rest pose faces +X with the subject's left
       (``Left*`` -> ``Right*`` hip axis) along +Y, like our rest pose; then (``heading="path"``)
       about Z again so that the net horizontal hips displacement of the selected frames runs
       along +X (the subject walks along +X).
    3. Each of our segments is driven by BVH joints (:data:`CMU_MAP`): one joint's world
       rotation, or, for the trunk, the rigid fit (:func:`roma.rigid_points_registration`) of
       several BVH joint positions. Its delta from the BVH rest is ``D(t) = G(t) G_rest^-1``.
    4. Rest alignment: our rest pose is an A-pose, the BVH's a T-pose (and the CMU legs are
       abducted ~20° at rest). For each segment, ``A_s`` is the smallest rotation taking our
       rest bone direction (the long axis Z of its rest anatomical frame, pointing distally for
       limbs, up for trunk and head; the hip axis Y for the pelvis) onto the BVH rest bone
       direction (:data:`CMU_MAP`). Our segment's world-from-rest rotation is then
       ``W_s(t) = H D_s(t) A_s`` (``H`` the heading turn of step 2), so its long axis follows
       the BVH bone exactly.
    5. Local rotations in the anatomical-frame convention of
       :func:`torchmocap.body.forward_kinematics`: ``R_s = F_s^T W_parent^T W_s F_s`` (``F_s``
       the rotation of the segment's rest anatomical frame), ``R_0 = F_0^T W_0 F_0``.
    6. Root translation: the horizontal path of the BVH hip midpoint (mid-point of the two
       ``*UpLeg`` joints), scaled by the ratio of leg lengths (ours hip-knee-ankle over the
       BVH's ``*UpLeg``-``*Leg``-``*Foot``, both sides averaged; the file's length unit
       cancels), turned like the rotations, and centred so that the middle of the path (the
       mid-point of its first and last frames) is above the origin. Its z is 0: vertical
       placement is :func:`~torchmocap.synthetic.motions.ground`'s job (contact ``"floor"`` by default).
    7. Optional resampling to ``fps``: rotations by slerp (``R0 exp(u log(R0^T R1))`` with roma's
       conversions), the root path linearly.

Convention:
    World Z up, metres, subject facing +X with the left along +Y at rest (the body module's
    convention). Motions are float64 on the CPU (like :mod:`torchmocap.synthetic.motions`).

The CMU data (``../shared/data/mocap/cmu_12_01_walk.bvh``): "The data used in this project was
obtained from mocap.cs.cmu.edu. The database was created with funding from NSF EIA-0196217."
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np
import torch

from .. import names
from ..errors import ConfigError, TorchmocapError
from ..io.bvh import Z_UP_TO_Y_UP, bvh_forward_kinematics, read_bvh
from ..utils import smallest_rotation
from .motions import Motion

__all__ = [
    "CMU_MAP",
    "BVH_MOTIONS",
    "retarget_bvh",
    "bvh_motion",
    "bvh_path",
    "rest_alignment",
    "world_to_local",
    "resample_motion",
]

# Our segment -> (driving BVH joints, BVH rest bone direction (from, to)).
# One driving joint: its world rotation; several: the rigid fit of their positions.
# "<Joint>.end" names the joint's End Site.
CMU_MAP: dict[str, tuple[tuple[str, ...], tuple[str, str]]] = {
    "pelvis": (("Hips",), ("RightUpLeg", "LeftUpLeg")),
    "trunk": (("LowerBack", "Spine", "Spine1", "LeftArm", "RightArm"), ("LowerBack", "Neck1")),
    "head": (("Head",), ("Neck1", "Head")),
}
for _side, _S in (("left", "Left"), ("right", "Right")):
    CMU_MAP.update({
        f"{_side}_upper_arm": ((f"{_S}Arm",), (f"{_S}Arm", f"{_S}ForeArm")),
        f"{_side}_forearm": ((f"{_S}ForeArm",), (f"{_S}ForeArm", f"{_S}Hand")),
        f"{_side}_hand": ((f"{_S}Hand",), (f"{_S}Hand", f"{_S}HandIndex1")),
        f"{_side}_thigh": ((f"{_S}UpLeg",), (f"{_S}UpLeg", f"{_S}Leg")),
        f"{_side}_shank": ((f"{_S}Leg",), (f"{_S}Leg", f"{_S}Foot")),
        f"{_side}_foot": ((f"{_S}Foot",), (f"{_S}Foot", f"{_S}ToeBase")),
    })
"""CMU (cgspeed BVH) skeleton -> our 15 segments. The first point of the thigh, shank and foot
bones (hip, knee, ankle) also gives the hip midpoint, the rest facing and the leg length, so a
joint map must have the six leg segments."""

# Our rest bone direction per segment: (rest-frame column, sign).
_OUR_AXIS = {s: (2, -1.0) for s in names.SEGMENTS}
_OUR_AXIS.update({"pelvis": (1, 1.0), "trunk": (2, 1.0), "head": (2, 1.0)})

_LEG_SEGMENTS = tuple(f"{side}_{part}" for side in ("left", "right") for part in ("thigh", "shank", "foot"))

_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BVH_MOTIONS: dict[str, str] = {"cmu_walk": "mocap/cmu_12_01_walk.bvh"}
"""Named BVH motions -> path relative to the data folder (``$TORCHMOCAP_DATA`` or the
``shared/data`` folder beside the checkout)."""
# per named motion: the file's unit and the first frame to use (the cgspeed CMU conversions
# begin with one T-pose frame before the capture)
_BVH_OPTIONS: dict[str, dict] = {"cmu_walk": {"units": "in", "start": 1}}


def bvh_path(name: str) -> Path:
    """The file of a named BVH motion (:data:`BVH_MOTIONS`).

    Raises:
        ConfigError: unknown name, or the file is not there (names the place looked in).
    """
    if name not in BVH_MOTIONS:
        raise ConfigError(f"unknown BVH motion {name!r}; known: {sorted(BVH_MOTIONS)}")
    root = Path(os.environ.get("TORCHMOCAP_DATA", _DATA))
    path = root / BVH_MOTIONS[name]
    if not path.is_file():
        raise ConfigError(
            f"BVH motion {name!r}: {path} not found (set TORCHMOCAP_DATA to the folder holding "
            f"{BVH_MOTIONS[name]}, or pass the file itself)"
        )
    return path


# --------------------------------------------------------------------------- rotations
def rest_alignment(our_directions: np.ndarray, bvh_directions: np.ndarray) -> np.ndarray:
    """Per-segment rest alignment rotations.

    Args:
        our_directions: (S, 3) our rest bone directions (world, Z up).
        bvh_directions: (S, 3) the BVH rest bone directions, in the same world.

    Returns:
        (S, 3, 3) rotations ``A_s`` with ``A_s our_s ∥ bvh_s`` (the smallest such rotation,
        :func:`torchmocap.utils.smallest_rotation`), float64.
    """
    ours = torch.as_tensor(np.asarray(our_directions, dtype=np.float64))
    theirs = torch.as_tensor(np.asarray(bvh_directions, dtype=np.float64))
    return smallest_rotation(ours, theirs).numpy()


def world_to_local(world: torch.Tensor, rest_frames: torch.Tensor,
                   parents: Sequence[int] = names.SEGMENT_PARENT) -> torch.Tensor:
    """Local rotations (anatomical-frame convention) from world-from-rest segment rotations.

    The inverse of the rotation part of :func:`torchmocap.body.forward_kinematics`:
    ``R_s = F_s^T W_parent(s)^T W_s F_s`` and ``R_0 = F_0^T W_0 F_0``.

    Args:
        world: (..., S, 3, 3) world-from-rest rotations of the segments.
        rest_frames: (S, 4, 4) or (S, 3, 3) rest anatomical frames.
        parents: (S,) parent index, -1 for the root.

    Returns:
        (..., S, 3, 3) local rotations, dtype and device of ``world``.
    """
    F = rest_frames[..., :3, :3].to(world)
    par = torch.tensor([max(p, 0) for p in parents], device=world.device)
    Wp = world.index_select(-3, par).clone()
    Wp[..., 0, :, :] = torch.eye(3, dtype=world.dtype, device=world.device)
    return F.transpose(-1, -2) @ Wp.transpose(-1, -2) @ world @ F


def resample_motion(motion: Motion, fps: float) -> Motion:
    """A motion resampled to ``fps`` over the same duration (slerp for rotations, linear for the
    root path). The last frame is at or before the last source time.

    Args:
        motion: the source motion, local rotations (T, S, 3, 3).
        fps: target frames per second (> 0).

    Returns:
        a new :class:`Motion` with T' = floor((T - 1) fps / motion.fps) + 1 frames.
    """
    if not (fps > 0 and np.isfinite(fps)):
        raise ConfigError(f"resample_motion: fps must be a positive number, got {fps}")
    T = motion.num_frames
    if fps == motion.fps or T == 1:
        return Motion(motion.name, float(fps), motion.local_rotations, motion.root_translation,
                      motion.contact, dict(motion.angles))
    R = motion.local_rotations
    n = int(np.floor((T - 1) * fps / motion.fps + 1e-9)) + 1
    u = torch.arange(n, dtype=torch.float64) * (motion.fps / fps)  # source frame index
    i0 = u.floor().long().clamp(0, T - 2)
    w = (u - i0.to(u)).to(R)
    R0, R1 = R[i0], R[i0 + 1]  # (n, S, 3, 3)
    import roma  # here, not at the top: importing roma costs ~2 s (torch._dynamo), every CLI start paid it

    rel = roma.rotmat_to_rotvec(R0.transpose(-1, -2) @ R1)  # (n, S, 3)
    Rn = R0 @ roma.rotvec_to_rotmat(rel * w[:, None, None])
    tr = motion.root_translation
    wt = w[:, None].to(tr)
    trn = tr[i0] * (1 - wt) + tr[i0 + 1] * wt
    return Motion(motion.name, float(fps), Rn, trn, motion.contact, {})


# --------------------------------------------------------------------------- retargeting
def _positions(bvh: dict, pos: np.ndarray, rot: np.ndarray, point: str, index: dict[str, int],
               path) -> np.ndarray:
    """(T, 3) positions of a BVH joint or ``<Joint>.end`` End Site (Z-up world, metres)."""
    if point.endswith(".end"):
        j = index[point[:-4]]
        if j not in bvh["end_sites"]:
            raise TorchmocapError(f"{path}: joint {point[:-4]!r} has no End Site")
        off = Z_UP_TO_Y_UP.T @ bvh["end_sites"][j]  # to our axes, like bvh_forward_kinematics
        return pos[:, j] + rot[:, j] @ off
    return pos[:, index[point]]


def _bvh_pose(bvh: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Forward kinematics of all frames and of the rest pose (all channels zero)."""
    pos, rot = bvh_forward_kinematics(bvh, up="y")
    rest = dict(bvh)
    rest["motion"] = np.zeros((1, bvh["motion"].shape[1]))
    rpos, rrot = bvh_forward_kinematics(rest, up="y")
    # (the rest root sits at the origin; only differences of rest positions are used)
    return pos, rot, rpos[0], rrot[0]


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _PosedBVH:
    """The selected frames of a BVH file, posed, and its rest pose.

    Attributes:
        path: the file (for error messages).
        bvh: the parsed file (:func:`torchmocap.io.bvh.read_bvh`), ``motion`` cut to the frames.
        index: BVH joint name -> joint index.
        pos, rot: (T, J, 3) world positions and (T, J, 3, 3) world rotations of the BVH joints
            (Z-up world, metres).
        rpos, rrot: (J, 3) and (J, 3, 3), the same for the rest pose (all channels zero).
    """

    def __init__(self, path: Path, bvh: dict, index: dict[str, int]):
        self.path, self.bvh, self.index = path, bvh, index
        self.pos, self.rot, self.rpos, self.rrot = _bvh_pose(bvh)

    @property
    def num_frames(self) -> int:
        """T, the number of selected frames."""
        return self.pos.shape[0]

    def at(self, point: str) -> np.ndarray:
        """(T, 3) positions of a BVH joint or ``<Joint>.end`` End Site in every frame."""
        return _positions(self.bvh, self.pos, self.rot, point, self.index, self.path)

    def rest(self, point: str) -> np.ndarray:
        """(3,) position of a BVH joint or ``<Joint>.end`` End Site in the rest pose."""
        return _positions(self.bvh, self.rpos[None], self.rrot[None], point, self.index, self.path)[0]


def _check_options(jmap: Mapping, heading: str, step: int) -> None:
    """The checks of :func:`retarget_bvh`'s options that need no file.

    Raises:
        ConfigError: unknown segments in the joint map, bad heading or step.
    """
    unknown = sorted(set(jmap) - set(names.SEGMENTS))
    if unknown:
        raise ConfigError(f"retarget_bvh: joint_map has unknown segments {unknown}")
    if heading not in ("path", "rest"):
        raise ConfigError(f"retarget_bvh: heading must be 'path' or 'rest', got {heading!r}")
    if int(step) < 1:
        raise ConfigError(f"retarget_bvh: step must be >= 1, got {step}")


def _read_frames(path: Path, jmap: Mapping, units: str, start: int, stop: Optional[int],
                 step: int) -> tuple[_PosedBVH, dict[str, tuple[str, str, str]], float]:
    """Read a BVH, check it against the joint map and pose its frames ``[start:stop:step]``.

    Returns:
        the posed frames, the (hip, knee, ankle) BVH points of each side ("left", "right": the
        first points of the thigh, shank and foot bones) and the frame rate of the selection.

    Raises:
        ConfigError: empty frame range, leg segments missing from the joint map.
        TorchmocapError: unreadable file, BVH joints missing, NaN channel values.
    """
    bvh = read_bvh(path, units=units)
    n_all = bvh["motion"].shape[0]
    frames = range(n_all)[start:stop:int(step)]
    if len(frames) < 1:
        raise ConfigError(f"{path}: frames [{start}:{stop}:{step}] select nothing of {n_all} frames")
    index = {n: i for i, n in enumerate(bvh["names"])}
    lacking = [s for s in _LEG_SEGMENTS if s not in jmap]
    if lacking:
        raise ConfigError(f"retarget_bvh: joint_map must map the leg segments, missing {lacking}")
    # hip, knee, ankle of each side: the first point of the thigh, shank and foot bones
    legs = {sd: tuple(jmap[f"{sd}_{p}"][1][0] for p in ("thigh", "shank", "foot"))
            for sd in ("left", "right")}
    needed = {p.removesuffix(".end") for drv, bone in jmap.values() for p in (*drv, *bone)}
    missing = sorted(needed - set(index))
    if missing:
        raise TorchmocapError(
            f"{path}: the BVH has no joints {missing} (it has {bvh['names']}); pass a joint_map"
        )
    bvh = dict(bvh)
    bvh["motion"] = bvh["motion"][list(frames)]
    if not np.isfinite(bvh["motion"]).all():
        raise TorchmocapError(f"{path}: NaN channel values in the selected frames")
    src_fps = float(bvh["rate"]) / int(step)
    return _PosedBVH(path, bvh, index), legs, src_fps


def _rest_leg_length(src: _PosedBVH, legs: Mapping[str, tuple[str, str, str]]) -> float:
    """The BVH's rest leg length (hip-knee plus knee-ankle, mean of both sides), file units.

    Raises:
        TorchmocapError: zero length.
    """
    rp = src.rest
    theirs_leg = np.mean([np.linalg.norm(rp(a) - rp(b)) + np.linalg.norm(rp(b) - rp(c))
                          for a, b, c in legs.values()])
    if not theirs_leg > 0:
        raise TorchmocapError(f"{src.path}: the BVH legs {legs} have zero length at rest")
    return theirs_leg


def _heading(src: _PosedBVH, legs: Mapping[str, tuple[str, str, str]], heading: str,
             theirs_leg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 2: the turns about Z of the BVH world and the turned hip midpoint path.

    Returns:
        ``H0`` (3, 3), the turn that makes the rest pose face +X (left hip axis along +Y);
        ``H`` (3, 3), that turn followed, for ``heading="path"`` and a subject who moves more
        than 0.1 leg length, by the one that puts the net hips displacement along +X; and the
        hip midpoint path turned by ``H``, (T, 3).
    """
    hips = (legs["left"][0], legs["right"][0])
    left = src.rest(hips[0]) - src.rest(hips[1])
    yaw_rest = np.pi / 2 - np.arctan2(left[1], left[0])
    H = _rz(yaw_rest)
    mid = 0.5 * (src.at(hips[0]) + src.at(hips[1])) @ H.T  # (T, 3)
    if heading == "path":
        d = mid[-1, :2] - mid[0, :2]
        if np.linalg.norm(d) > 0.1 * theirs_leg:  # else: in place, keep the rest facing
            H = _rz(-np.arctan2(d[1], d[0])) @ H
            mid = 0.5 * (src.at(hips[0]) + src.at(hips[1])) @ H.T
    return _rz(yaw_rest), H, mid


def _bvh_delta(src: _PosedBVH, drivers: Sequence[str]) -> np.ndarray:
    """(T, 3, 3) rotations from the BVH rest of one segment's driving joints (step 3).

    One driver: its world rotation times its rest rotation's inverse; several: the rigid fit
    (:func:`roma.rigid_points_registration`) of their rest positions onto each frame's.
    """
    drivers = tuple(drivers)
    if len(drivers) == 1:
        j = src.index[drivers[0]]
        return src.rot[:, j] @ src.rrot[j].T  # (T, 3, 3) delta from the BVH rest
    x = np.stack([src.rest(d) for d in drivers])  # (N, 3)
    y = np.stack([src.at(d) for d in drivers], 1)  # (T, N, 3)
    import roma

    Rt, _ = roma.rigid_points_registration(
        torch.from_numpy(x).expand(src.num_frames, -1, -1), torch.from_numpy(y))
    return Rt.numpy()


def _world_rotations(src: _PosedBVH, jmap: Mapping, rest_rotations: np.ndarray, H0: np.ndarray,
                     H: np.ndarray) -> np.ndarray:
    """Steps 3-4: world-from-rest rotations ``W_s(t) = H D_s(t) A_s`` of our segments.

    Args:
        src: the posed BVH.
        jmap: our segment name -> (driving BVH joints, (from, to) BVH rest bone).
        rest_rotations: (S, 3, 3) rotations of our rest anatomical frames.
        H0, H: (3, 3) the rest-facing and the final turns (:func:`_heading`).

    Returns:
        (T, S, 3, 3); a segment without a source keeps its rest pose relative to its parent.

    Raises:
        TorchmocapError: a BVH rest bone of zero length.
    """
    W = np.broadcast_to(np.eye(3), (src.num_frames, names.NUM_SEGMENTS, 3, 3)).copy()
    have = np.zeros(names.NUM_SEGMENTS, bool)
    for seg, (drivers, bone) in jmap.items():
        s = names.SEGMENT_INDEX[seg]
        col, sign = _OUR_AXIS[seg]
        ours = sign * rest_rotations[s][:, col]
        theirs = H0 @ (src.rest(bone[1]) - src.rest(bone[0]))  # rest alignment in the rest-facing world
        if np.linalg.norm(theirs) < 1e-9:
            raise TorchmocapError(f"{src.path}: segment {seg!r}: BVH bone {bone} has zero length at rest")
        A = smallest_rotation(torch.from_numpy(ours), torch.from_numpy(theirs)).numpy()
        W[:, s] = H @ _bvh_delta(src, drivers) @ H0.T @ A
        have[s] = True
    for s in range(1, names.NUM_SEGMENTS):
        if not have[s]:
            W[:, s] = W[:, names.SEGMENT_PARENT[s]]
    return W


def _root_path(mid: np.ndarray, joints: np.ndarray, theirs_leg: float) -> tuple[np.ndarray, float]:
    """Step 6: the root path from the turned hip midpoint path.

    Args:
        mid: (T, 3) hip midpoint path (file units, turned).
        joints: (J, 3) our rest joints.
        theirs_leg: the BVH's rest leg length (:func:`_rest_leg_length`).

    Returns:
        (T, 3) path scaled by the leg-length ratio, centred, z = 0, and the ratio (ours / BVH).
    """
    JI = names.JOINT_INDEX
    ours_leg = np.mean([np.linalg.norm(joints[JI[f"{sd}_hip"]] - joints[JI[f"{sd}_knee"]])
                        + np.linalg.norm(joints[JI[f"{sd}_knee"]] - joints[JI[f"{sd}_ankle"]])
                        for sd in ("left", "right")])
    k = ours_leg / theirs_leg
    root = k * (mid - 0.5 * (mid[0] + mid[-1]))
    root[:, 2] = 0.0
    return root, k


def retarget_bvh(
    path,
    model,
    fps: Optional[float] = None,
    start: int = 0,
    stop: Optional[int] = None,
    step: int = 1,
    units: str = "in",
    joint_map: Optional[Mapping[str, tuple[Sequence[str], tuple[str, str]]]] = None,
    heading: str = "path",
    contact: str = "floor",
    name: Optional[str] = None,
) -> Motion:
    """Retarget a Y-up BVH onto a body model (see the module docstring for the method).

    Args:
        path: the BVH file (Y up, e.g. the CMU database's cgspeed conversion).
        model: the subject, an :class:`~torchmocap.body.ArticulatedModel` (uses ``joints``
            (J, 3) and ``rest_frames`` (S, 4, 4)).
        fps: resample to this frame rate (default: the file's rate divided by ``step``).
        start, stop, step: the BVH frames ``[start:stop:step]`` to use.
        units: the file's length unit ("in", "cm", "m", "mm"); only the reported BVH geometry
            depends on it: the root path is scaled by a ratio of leg lengths.
        joint_map: our segment name -> (driving BVH joints, (from, to) BVH rest bone direction);
            default :data:`CMU_MAP`. A segment left out keeps its rest pose relative to its
            parent.
        heading: "path" turns the motion so that the net hips displacement runs along +X;
            "rest" keeps the file's heading (its rest pose facing +X).
        contact: the motion's contact for :func:`~torchmocap.synthetic.motions.ground`.
        name: the motion's name (default the file's stem).

    Returns:
        a :class:`~torchmocap.synthetic.motions.Motion`: local rotations (T, 15, 3, 3) and root path
        (T, 3) (z = 0), float64, ``angles`` empty.

    Raises:
        TorchmocapError: unreadable file, missing joints (names them), bad frame range or
            options.
    """
    path = Path(path)
    jmap = dict(CMU_MAP if joint_map is None else joint_map)
    _check_options(jmap, heading, step)
    src, legs, src_fps = _read_frames(path, jmap, units, start, stop, step)
    theirs_leg = _rest_leg_length(src, legs)
    H0, H, mid = _heading(src, legs, heading, theirs_leg)
    F = model.rest_frames.detach().to("cpu", torch.float64)
    W = _world_rotations(src, jmap, F[:, :3, :3].numpy(), H0, H)
    local = world_to_local(torch.from_numpy(W), F)
    # re-orthonormalise (numerical drift of the products)
    import roma

    local = roma.special_procrustes(local)
    root, k = _root_path(mid, model.joints.detach().to("cpu", torch.float64).numpy(), theirs_leg)
    motion = Motion(name or path.stem, src_fps, local, torch.from_numpy(root), contact, {})
    motion.leg_ratio = float(k)  # type: ignore[attr-defined]  # ours / BVH, for reports
    if fps is not None and float(fps) != src_fps:
        motion = resample_motion(motion, float(fps))
        motion.leg_ratio = float(k)  # type: ignore[attr-defined]
    return motion


def bvh_motion(source: str, model, frames: Optional[int] = None, fps: Optional[float] = None,
               units: Optional[str] = None, **options) -> Motion:
    """A retargeted motion from a named BVH motion (:data:`BVH_MOTIONS`) or a BVH file path.

    Args:
        source: "cmu_walk" or the path of a BVH file.
        model: the subject (see :func:`retarget_bvh`).
        frames: keep at most this many frames (after resampling); None keeps all.
        fps: resample to this rate; None keeps the file's.
        units: the file's length unit; default "in" for the CMU motions, "cm" for files.
        **options: more :func:`retarget_bvh` keywords (a named CMU motion starts at frame 1 by
            default: frame 0 of the cgspeed files is a T-pose).

    Returns:
        the :class:`~torchmocap.synthetic.motions.Motion`.
    """
    if source in BVH_MOTIONS:
        path, name = bvh_path(source), source
        defaults = dict(_BVH_OPTIONS.get(source, {}))
    else:
        path, name = Path(source), Path(source).stem
        defaults = {"units": "cm"}
    if units is not None:
        defaults["units"] = units
    defaults.update(options)
    defaults.setdefault("name", name)
    motion = retarget_bvh(path, model, fps=fps, **defaults)
    if frames is not None:
        if int(frames) < 1:
            raise ConfigError(f"bvh_motion: frames must be >= 1, got {frames}")
        k = getattr(motion, "leg_ratio", None)
        motion = Motion(motion.name, motion.fps, motion.local_rotations[:frames],
                        motion.root_translation[:frames], motion.contact, {})
        motion.leg_ratio = k  # type: ignore[attr-defined]
    return motion
