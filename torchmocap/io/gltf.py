"""The tracked body as an animated, skinned glTF 2.0 binary (GLB), for Blender or any glTF viewer.

Convention:
    One mesh (the model's rest vertices and faces), one skin with a joint node per segment, and
    one animation with every segment's translation and rotation at every frame (LINEAR
    interpolation, the run's times). A segment's node sits at its rest frame's origin ``B_s``; at
    frame t its transform is ``pose_t @ B_s`` and its inverse bind matrix is ``B_s^-1``, so that
    glTF's skinning ``sum_i w_i (G_i IBM_i) v`` is the model's linear blend skinning
    ``sum_s w_s pose_s v`` (:func:`torchmocap.body.model.lbs`). glTF carries at most 4 influences
    per vertex here: the 4 largest skin weights, renormalised. glTF is Y up: the scene's root node
    turns our Z-up world into it (a -90 degree rotation about X). Metres. Untracked frames hold the
    last tracked pose (glTF has no gaps).
"""
from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import TorchmocapError

__all__ = ["write_glb", "read_glb_json", "skin_influences", "Z_UP_TO_Y_UP"]

#: The root node's rotation (x, y, z, w): world Z up -> glTF Y up (-90 degrees about X).
Z_UP_TO_Y_UP = (-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5))

_FLOAT, _UINT, _USHORT = 5126, 5125, 5123


def skin_influences(weights: np.ndarray, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` largest skin weights of each vertex, renormalised: joints (V, k) uint16 and
    weights (V, k) float32 (rows summing to 1)."""
    w = np.asarray(weights, dtype=np.float64)
    idx = np.argsort(-w, axis=1)[:, :k]
    top = np.take_along_axis(w, idx, 1)
    top = top / np.maximum(top.sum(1, keepdims=True), 1e-12)
    return idx.astype(np.uint16), top.astype(np.float32)


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (x, y, z, w), sign-continuous over time."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(R.shape[:-2] + (4,))
    for t in range(1, q.shape[0]):  # the shorter way between frames
        flip = (q[t] * q[t - 1]).sum(-1) < 0
        q[t, flip] *= -1
    return q


def write_glb(path: str | Path, vertices: np.ndarray, faces: np.ndarray, skin_weights: np.ndarray,
              rest_origins: np.ndarray, poses: np.ndarray, times: np.ndarray,
              segment_names: Sequence[str], valid: np.ndarray | None = None) -> None:
    """Write the animated skinned body (see the module docstring).

    Args:
        path: output ``.glb``.
        vertices: (V, 3) rest vertices, metres; faces (F, 3).
        skin_weights: (V, S) blend weights (rows sum to 1).
        rest_origins: (S, 3) each segment's joint-node position at rest (its rest frame's origin).
        poses: (T, S, 4, 4) rigid world-from-rest segment transforms.
        times: (T,) seconds.
        segment_names: S names.
        valid: (T,) tracked frames; the others hold the last tracked pose (default all tracked).
    """
    V = np.asarray(vertices, dtype=np.float32)
    Fc = np.asarray(faces, dtype=np.uint32)
    P = np.asarray(poses, dtype=np.float64)
    t = np.asarray(times, dtype=np.float32)
    T, S = P.shape[:2]
    if P.shape[2:] != (4, 4) or len(segment_names) != S or np.asarray(skin_weights).shape != (len(V), S):
        raise TorchmocapError(f"{path}: inconsistent shapes: poses {P.shape}, {len(segment_names)} segment names, "
                              f"skin weights {np.asarray(skin_weights).shape} for {len(V)} vertices")
    valid = np.ones(T, bool) if valid is None else np.asarray(valid, dtype=bool)
    if not valid.any():
        raise TorchmocapError(f"{path}: no tracked frame to animate")
    # untracked frames hold the last tracked pose (the first tracked one before it)
    keep = np.maximum.accumulate(np.where(valid, np.arange(T), -1))
    keep[keep < 0] = int(np.argmax(valid))
    P = P[keep]
    B = np.asarray(rest_origins, dtype=np.float64)
    node_t = P[:, :, :3, :3] @ B[None, :, :, None]  # (T, S, 3, 1): pose @ B_s, translation part
    trans = (node_t[..., 0] + P[:, :, :3, 3]).astype(np.float32)  # (T, S, 3)
    rot = np.stack([_quat_xyzw(P[:, s, :3, :3]) for s in range(S)], 1).astype(np.float32)  # (T, S, 4)
    ibm = np.tile(np.eye(4, dtype=np.float32), (S, 1, 1))
    ibm[:, :3, 3] = -B
    joints, weights = skin_influences(skin_weights)

    blobs: list[bytes] = []
    views, accessors = [], []

    def add(arr: np.ndarray, comp: int, kind: str, target: int | None = None, minmax: bool = False) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\0" * (-len(data) % 4))
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        acc = {"bufferView": len(views) - 1, "componentType": comp, "count": int(arr.shape[0]), "type": kind}
        if minmax:
            acc["min"] = [float(v) for v in np.asarray(arr).reshape(arr.shape[0], -1).min(0)]
            acc["max"] = [float(v) for v in np.asarray(arr).reshape(arr.shape[0], -1).max(0)]
        accessors.append(acc)
        return len(accessors) - 1

    a_pos = add(V, _FLOAT, "VEC3", 34962, minmax=True)
    a_idx = add(Fc.reshape(-1), _UINT, "SCALAR", 34963)
    a_jnt = add(joints, _USHORT, "VEC4", 34962)
    a_wgt = add(weights, _FLOAT, "VEC4", 34962)
    a_ibm = add(ibm.transpose(0, 2, 1).reshape(S, 16), _FLOAT, "MAT4")  # column-major
    a_time = add(t, _FLOAT, "SCALAR", minmax=True)
    channels, samplers = [], []
    for s in range(S):
        for prop, arr, kind in (("translation", trans[:, s], "VEC3"), ("rotation", rot[:, s], "VEC4")):
            samplers.append({"input": a_time, "output": add(arr, _FLOAT, kind), "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": 2 + s, "path": prop}})
    nodes = [{"name": "world (Z up)", "rotation": list(Z_UP_TO_Y_UP), "children": [1] + [2 + s for s in range(S)]},
             {"name": "body", "mesh": 0, "skin": 0}]
    nodes += [{"name": str(n), "translation": [float(v) for v in trans[0, s]],
               "rotation": [float(v) for v in rot[0, s]]} for s, n in enumerate(segment_names)]
    doc = {
        "asset": {"version": "2.0", "generator": "torchmocap"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": nodes,
        "meshes": [{"name": "body", "primitives": [{"attributes": {"POSITION": a_pos, "JOINTS_0": a_jnt,
                                                                    "WEIGHTS_0": a_wgt}, "indices": a_idx}]}],
        "skins": [{"joints": [2 + s for s in range(S)], "inverseBindMatrices": a_ibm, "skeleton": 0}],
        "animations": [{"name": "tracked", "channels": channels, "samplers": samplers}],
        "buffers": [{"byteLength": sum(len(b) for b in blobs)}],
        "bufferViews": views, "accessors": accessors,
    }
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary = b"".join(blobs)
    out = struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + 8 + len(binary))
    out += struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
    Path(path).write_bytes(out)


def read_glb_json(path: str | Path) -> tuple[dict, bytes]:
    """The JSON chunk (as a dict) and the binary chunk of a GLB file."""
    data = Path(path).read_bytes()
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != 0x46546C67 or version != 2 or length != len(data):
        raise TorchmocapError(f"{path}: not a glTF 2.0 binary")
    n, kind = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20:20 + n])
    m, _ = struct.unpack_from("<II", data, 20 + n)
    return doc, data[28 + n:28 + n + m]
