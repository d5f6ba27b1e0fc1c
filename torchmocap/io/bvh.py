"""BVH (Biovision hierarchy) writer and reader for the 15-segment skeleton.

Convention:
    * BVH is Y up. Our world is Z up, so at this edge every position and rotation is turned by
      ``Z_UP_TO_Y_UP``: (x, y, z)_ours -> (x, z, -y)_bvh. :func:`read_bvh` /
      :func:`bvh_forward_kinematics` turn them back (``up="y"``); ``up="z"`` skips the turn.
    * Lengths are written in ``units`` ("cm" by default, as most BVH files and Blender's
      importer expect; "m", "mm" and "in" are accepted). Arrays in and out are metres.
    * One BVH joint per segment, named after ``names.SEGMENTS`` and placed at the segment's
      proximal joint centre (the pelvis, the root, at the mid-hip point by default). The tree
      is ``names.SEGMENT_PARENT``; OFFSETs are the rest joint centres' differences, so the
      rest pose (all rotations zero) is the rest pose of the body model.
    * The root has 6 channels ``Xposition Yposition Zposition Zrotation Xrotation Yrotation``,
      every other joint 3 channels ``Zrotation Xrotation Yrotation``; the rotation is the
      intrinsic product ``Rz Rx Ry`` of the joint relative to its parent (degrees). The root
      position channels hold the root's absolute position (Blender's reading), not a delta.
    * Leaf segments (head, hands, feet) end in an ``End Site``: ``end_offsets[segment]`` or,
      by default, 10 cm continuing the parent -> segment direction.
    * A segment without a pose (NaN) gets ``nan`` in its channels; BVH has no gap marker and
      ``float("nan")`` reads it back. Pass ``fill_gaps="hold"`` to repeat the last valid frame.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from .. import names as N
from ..errors import TorchmocapError
from .csv import to_numpy
from .trc import Z_UP_TO_Y_UP

__all__ = ["write_bvh", "read_bvh", "bvh_forward_kinematics", "Z_UP_TO_Y_UP"]

_UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0, "in": 1.0 / 0.0254}
_ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
_JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
_EULER = "ZXY"  # intrinsic, matches the rotation channel order above


def _children(parents: Sequence[int]) -> list[list[int]]:
    ch: list[list[int]] = [[] for _ in parents]
    for s, p in enumerate(parents):
        if p >= 0:
            ch[p].append(s)
    return ch


def _rotations_to_euler(local: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) intrinsic Z-X-Y degrees, NaN where the input is NaN."""
    flat = local.reshape(-1, 3, 3)
    bad = ~np.isfinite(flat).all(axis=(1, 2))
    safe = np.where(bad[:, None, None], np.eye(3), flat)
    eul = Rotation.from_matrix(safe).as_euler(_EULER, degrees=True)
    eul[bad] = np.nan
    return eul.reshape(local.shape[:-2] + (3,))


def write_bvh(
    path,
    rest_joint_centers,
    poses,
    rate: float,
    root_rest=None,
    units: str = "cm",
    end_offsets: Mapping[str, Sequence[float]] | None = None,
    fill_gaps: str = "nan",
) -> None:
    """Write a tracked sequence of the 15-segment model as BVH.

    Args:
        path: output file.
        rest_joint_centers: (14, 3) rest-pose joint centres (``names.JOINTS`` order), metres,
            world Z up.
        poses: (T, 15, 4, 4) world-from-rest segment transforms (``names.SEGMENTS`` order);
            only the rotations and the pelvis translation are used (BVH is a rigid chain).
        rate: frame rate in Hz.
        root_rest: (3,) rest position of the root joint; default the mid-point of the hips.
        units: length unit written in the file: "cm", "m", "mm" or "in".
        end_offsets: leaf segment name -> (3,) rest End Site offset in metres (world Z up).
        fill_gaps: "nan" writes ``nan`` for missing poses; "hold" repeats the last valid
            frame (frames before the first valid one stay ``nan``).

    Raises:
        TorchmocapError: on wrong shapes, units or options.
    """
    rest = to_numpy(rest_joint_centers, "rest_joint_centers")
    P = to_numpy(poses, "poses")
    if rest.shape != (N.NUM_JOINTS, 3):
        raise TorchmocapError(f"{path}: rest_joint_centers: expected shape ({N.NUM_JOINTS}, 3), got {rest.shape}")
    if P.ndim != 4 or P.shape[1:] != (N.NUM_SEGMENTS, 4, 4):
        raise TorchmocapError(f"{path}: poses: expected shape (T, {N.NUM_SEGMENTS}, 4, 4), got {P.shape}")
    if units not in _UNITS:
        raise TorchmocapError(f"{path}: units must be one of {sorted(_UNITS)}, got {units!r}")
    if fill_gaps not in ("nan", "hold"):
        raise TorchmocapError(f"{path}: fill_gaps must be 'nan' or 'hold', got {fill_gaps!r}")
    if not rate > 0:
        raise TorchmocapError(f"{path}: rate must be positive, got {rate}")
    if not np.isfinite(rest).all():
        raise TorchmocapError(f"{path}: rest_joint_centers must be finite")
    scale = _UNITS[units]
    C = Z_UP_TO_Y_UP
    if root_rest is None:
        root = 0.5 * (rest[N.JOINT_INDEX["left_hip"]] + rest[N.JOINT_INDEX["right_hip"]])
    else:
        root = to_numpy(root_rest, "root_rest").reshape(3)
    parents = N.SEGMENT_PARENT
    kids = _children(parents)
    head = np.stack([root if s == 0 else rest[N.SEGMENT_JOINT[s]] for s in range(N.NUM_SEGMENTS)])
    offsets = np.stack([head[s] - (head[parents[s]] if s else 0.0) for s in range(N.NUM_SEGMENTS)])
    end_offsets = dict(end_offsets or {})
    for seg in end_offsets:
        if seg not in N.SEGMENT_INDEX or kids[N.SEGMENT_INDEX[seg]]:
            raise TorchmocapError(f"{path}: end_offsets: {seg!r} is not a leaf segment")

    def end_site(s: int) -> np.ndarray:
        if N.SEGMENTS[s] in end_offsets:
            return np.asarray(end_offsets[N.SEGMENTS[s]], dtype=np.float64).reshape(3)
        d = offsets[s]
        n = np.linalg.norm(d)
        return d / n * 0.1 if n > 0 else np.array([0.0, 0.0, 0.1])

    # Motion: global BVH-frame rotations, local = parent^T @ global.
    R = np.einsum("ab,tsbc,dc->tsad", C, P[:, :, :3, :3], C)
    local = R.copy()
    for s in range(1, N.NUM_SEGMENTS):
        local[:, s] = np.swapaxes(R[:, parents[s]], -1, -2) @ R[:, s]
    euler = _rotations_to_euler(local)  # (T, S, 3)
    root_pos = (P[:, 0, :3, :3] @ root + P[:, 0, :3, 3]) @ C.T * scale  # (T, 3)
    if fill_gaps == "hold":
        for t in range(1, euler.shape[0]):
            for s in range(N.NUM_SEGMENTS):
                if not np.isfinite(euler[t, s]).all():
                    euler[t, s] = euler[t - 1, s]
            if not np.isfinite(root_pos[t]).all():
                root_pos[t] = root_pos[t - 1]

    order: list[int] = []
    lines = ["HIERARCHY"]

    def emit(s: int, depth: int) -> None:
        ind = "\t" * depth
        kw = "ROOT" if s == 0 else "JOINT"
        off = C @ offsets[s] * scale
        chans = _ROOT_CHANNELS if s == 0 else _JOINT_CHANNELS
        lines.append(f"{ind}{kw} {N.SEGMENTS[s]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}\tOFFSET {off[0]:.8f} {off[1]:.8f} {off[2]:.8f}")
        lines.append(f"{ind}\tCHANNELS {len(chans)} {' '.join(chans)}")
        order.append(s)
        for c in kids[s]:
            emit(c, depth + 1)
        if not kids[s]:
            e = C @ end_site(s) * scale
            lines.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {e[0]:.8f} {e[1]:.8f} {e[2]:.8f}", f"{ind}\t}}"])
        lines.append(f"{ind}}}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {P.shape[0]}", f"Frame Time: {1.0 / rate:.8f}"]
    for t in range(P.shape[0]):
        vals = list(root_pos[t])
        for s in order:
            vals += list(euler[t, s])
        lines.append(" ".join("nan" if not np.isfinite(v) else f"{v:.8f}" for v in vals))
    Path(path).write_text("\n".join(lines) + "\n")


def read_bvh(path, units: str = "cm") -> dict:
    """Parse a BVH file.

    Args:
        path: the BVH file.
        units: the file's length unit ("cm", "m", "mm" or "in"); lengths are returned in metres.

    Returns:
        dict with ``names`` (N joint names in file order), ``parents`` (N,) parent indices
        (-1 root), ``offsets`` (N, 3) metres in the file's frame, ``channels`` (list of N
        channel-name tuples), ``end_sites`` (joint index -> (3,) metres), ``motion``
        (T, total channels) raw values (degrees, file units for positions; NaN kept),
        ``frame_time`` (s), ``rate`` (Hz), ``scale`` (metres per file unit).

    Raises:
        TorchmocapError: malformed hierarchy, channel counts that do not match the motion
            lines, or a frame count that differs from ``Frames:``.
    """
    path = Path(path)
    if units not in _UNITS:
        raise TorchmocapError(f"{path}: units must be one of {sorted(_UNITS)}, got {units!r}")
    if not path.is_file():
        raise TorchmocapError(f"{path}: file not found")
    tokens_lines = path.read_text().splitlines()
    if not tokens_lines or tokens_lines[0].strip() != "HIERARCHY":
        raise TorchmocapError(f"{path}: first line must be HIERARCHY")
    scale = 1.0 / _UNITS[units]
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []  # open joints; -2 marks an End Site block
    pending: int | None = None
    i = 1
    motion_at = None
    while i < len(tokens_lines):
        tok = tokens_lines[i].split()
        i += 1
        if not tok:
            continue
        key = tok[0]
        if key in ("ROOT", "JOINT"):
            if len(tok) < 2:
                raise TorchmocapError(f"{path}: line {i}: {key} without a name")
            if key == "ROOT" and names:
                raise TorchmocapError(f"{path}: line {i}: only one ROOT is supported")
            names.append(" ".join(tok[1:]))
            parents.append(next((s for s in reversed(stack) if s >= 0), -1) if key == "JOINT" else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append(())
            pending = len(names) - 1
        elif key == "End":
            pending = -2
        elif key == "{":
            if pending is None:
                raise TorchmocapError(f"{path}: line {i}: '{{' without ROOT/JOINT/End Site")
            stack.append(pending)
            pending = None
        elif key == "}":
            if not stack:
                raise TorchmocapError(f"{path}: line {i}: unbalanced '}}'")
            stack.pop()
        elif key == "OFFSET":
            if len(tok) != 4 or not stack:
                raise TorchmocapError(f"{path}: line {i}: bad OFFSET")
            vec = [float(v) * scale for v in tok[1:]]
            if stack[-1] == -2:
                owner = next(s for s in reversed(stack) if s >= 0)
                end_sites[owner] = np.asarray(vec)
            else:
                offsets[stack[-1]] = vec
        elif key == "CHANNELS":
            if not stack or stack[-1] < 0:
                raise TorchmocapError(f"{path}: line {i}: CHANNELS outside a joint")
            n = int(tok[1])
            if len(tok) != 2 + n:
                raise TorchmocapError(f"{path}: line {i}: CHANNELS {n} lists {len(tok) - 2} names")
            channels[stack[-1]] = tuple(tok[2:])
        elif key == "MOTION":
            motion_at = i
            break
        else:
            raise TorchmocapError(f"{path}: line {i}: unexpected {key!r} in HIERARCHY")
    if stack or motion_at is None or not names:
        raise TorchmocapError(f"{path}: unbalanced hierarchy or no MOTION section")
    try:
        n_frames = int(tokens_lines[motion_at].split(":")[1])
        frame_time = float(tokens_lines[motion_at + 1].split(":")[1])
    except (IndexError, ValueError) as err:
        raise TorchmocapError(f"{path}: expected 'Frames:' and 'Frame Time:' after MOTION") from err
    n_ch = sum(len(c) for c in channels)
    rows = []
    for k, line in enumerate(tokens_lines[motion_at + 2:], start=motion_at + 3):
        if not line.strip():
            continue
        vals = line.split()
        if len(vals) != n_ch:
            raise TorchmocapError(f"{path}: line {k}: expected {n_ch} channel values, got {len(vals)}")
        rows.append([float(v) for v in vals])
    if len(rows) != n_frames:
        raise TorchmocapError(f"{path}: Frames: {n_frames} but {len(rows)} motion lines")
    return {
        "names": names,
        "parents": np.asarray(parents),
        "offsets": np.asarray(offsets, dtype=np.float64),
        "channels": channels,
        "end_sites": end_sites,
        "motion": np.asarray(rows, dtype=np.float64).reshape(n_frames, n_ch),
        "frame_time": frame_time,
        "rate": 1.0 / frame_time if frame_time > 0 else float("nan"),
        "scale": scale,
    }


def bvh_forward_kinematics(bvh: dict, up: str = "y") -> tuple[np.ndarray, np.ndarray]:
    """Joint positions and global rotations of a parsed BVH (:func:`read_bvh`).

    A joint with position channels is placed at those values (absolute, as Blender reads the
    root); other joints at ``parent + R_parent @ OFFSET``. Rotation channels compose
    intrinsically in their listed order.

    Args:
        bvh: the dict returned by :func:`read_bvh`.
        up: "y" to return our Z-up world (the file is Y up), "z" to keep the file's frame.

    Returns:
        (positions (T, N, 3) metres, rotations (T, N, 3, 3)); NaN where a channel is NaN.
    """
    if up not in ("y", "z"):
        raise TorchmocapError(f"up must be 'y' or 'z', got {up!r}")
    motion = bvh["motion"]
    n_t, n = motion.shape[0], len(bvh["names"])
    pos = np.zeros((n_t, n, 3))
    rot = np.zeros((n_t, n, 3, 3))
    col = 0
    for j in range(n):
        chans = bvh["channels"][j]
        vals = motion[:, col:col + len(chans)]
        col += len(chans)
        rot_names = [c[0].upper() for c in chans if c.lower().endswith("rotation")]
        rot_vals = np.stack([vals[:, k] for k, c in enumerate(chans) if c.lower().endswith("rotation")], -1) if rot_names else np.zeros((n_t, 0))
        local = np.broadcast_to(np.eye(3), (n_t, 3, 3)).copy()
        if rot_names:
            bad = ~np.isfinite(rot_vals).all(-1)
            safe = np.where(bad[:, None], 0.0, rot_vals)
            local = Rotation.from_euler("".join(rot_names), safe, degrees=True).as_matrix()
            local[bad] = np.nan
        trans = np.broadcast_to(bvh["offsets"][j], (n_t, 3)).copy()
        pchans = {c[0].upper(): k for k, c in enumerate(chans) if c.lower().endswith("position")}
        if pchans:
            trans = np.stack([vals[:, pchans[a]] if a in pchans else trans[:, i] / bvh["scale"]
                              for i, a in enumerate("XYZ")], -1) * bvh["scale"]
        p = bvh["parents"][j]
        if p < 0 or pchans:
            base_r = np.eye(3) if p < 0 else rot[:, p]
            base_p = np.zeros(3) if p < 0 else pos[:, p]
            pos[:, j] = base_p + (trans if p < 0 else np.einsum("tab,tb->ta", base_r, trans))
            rot[:, j] = base_r @ local
        else:
            pos[:, j] = pos[:, p] + np.einsum("tab,tb->ta", rot[:, p], trans)
            rot[:, j] = rot[:, p] @ local
    if up == "y":
        C = Z_UP_TO_Y_UP
        pos = pos @ C  # C^T p for row vectors
        rot = np.einsum("ba,tjbc,cd->tjad", C, rot, C)
    return pos, rot
