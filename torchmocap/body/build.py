"""Build the repository of articulated body models from anny (a build-time extra).

anny (https://pypi.org/project/anny/, Apache-2.0 code, CC0 MakeHuman assets) is imported lazily:
everything else in :mod:`torchmocap.body` works without it.

Pipeline, per phenotype (batched through anny's rest model):

1. anny's rest mesh (topology ``anny-noeyes-notongue``: 13,348 vertices, 26,692 triangles,
   one closed, watertight, consistently wound surface, checked with trimesh) and its 104 bone
   heads, in anny's frame (Z up, metres, subject facing −Y, subject's left +X).
2. Edge conversion to the torchmocap rest frame: rotate +90° about Z (subject faces +X, left
   +Y), put the lowest vertex on the floor (z = 0) and the hip midpoint above x = y = 0.
3. Bones -> segments (:data:`BONE_SEGMENT`); per-segment skin weights are the sums of anny's bone
   weights; each vertex's label is the segment of largest summed weight.
4. Joints from bone heads (:data:`JOINT_BONE`): hip = ``upperleg01``, knee = ``lowerleg01``,
   ankle = ``foot``, shoulder = ``upperarm01``, elbow = ``lowerarm01``, wrist = ``wrist``,
   neck = ``neck01``, and **lumbar = the head of ``spine04``**, i.e. the joint between anny's
   lowest spine bone ``spine05`` (which starts at the pelvis root and stays with the pelvis
   segment) and ``spine04``; it lies 8–11 cm above the hip-joint line (about L4/L5).
5. Optional upper-arm calibration (``upper_arm_ratio``, off by default): anny's local change
   ``measure-upperarm-length`` (:data:`UPPER_ARM_CHANGE`) lengthens both upper arms along their
   long axis; it moves the elbow and wrist bone heads rigidly with the mesh (the shoulder,
   the forearm length and the stature do not change). Its value is set per model so that the
   shoulder->elbow joint-centre distance is ``upper_arm_ratio`` × stature (see
   :func:`calibrate_upper_arm`) and stored as the extra phenotype column ``upperarm_length``.
6. Rest anatomical frames (see :func:`anatomical_frames`), stature (mesh height) and volume
   (signed divergence-theorem volume of the closed mesh, equal to ``trimesh.Trimesh.volume``),
   both computed from the *stored* (quantised) vertices so that they match the loaded meshes.

The comparison with the population (the paper's Figure 2: :func:`read_ansur`,
:func:`trend_vs_population`, the ANSUR-posture measure :func:`hanging_arm_poses` /
:func:`ansur_landmarks` / :func:`ansur_arm_length`, and :func:`plot_figure2`) lives in
:mod:`torchmocap.body.ansur`; it works on the artefact alone and needs
no anny. :func:`reference_model_index` picks the model its landmarks are chosen on.
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from torchmocap import names
from torchmocap.body.model import ArticulatedModel, mesh_volume, stature

ANNY_TOPOLOGY = "anny-noeyes-notongue"
"""anny topology used: the full body without eyes and tongue (a single watertight surface)."""

PHENOTYPE_NAMES: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")
"""anny's default phenotype parameters, each in [0, 1]. anny's ``gender`` is 0 = male,
1 = female (its blendshape anchors are ("male", "female"))."""

ADULT_AGE = 0.79
"""anny ``age`` of the repository: about 31 years on anny's morphological-age mapping
(anny age 0.77 -> 18 y, 0.83 -> 64 y), close to the ANSUR II mean age."""

REFERENCE_PHENOTYPE = np.array([0.0, ADULT_AGE, 0.5, 1 / 3, 0.36, 0.5])
"""Phenotype of the model the surface landmarks are picked on (a man of middle height and
average build; the nearest grid model is used)."""

UPPER_ARM_CHANGE = "measure-upperarm-length-incr"
"""anny local change (positive label; negative values use ``measure-upperarm-length-decr``)
that lengthens both upper arms: about +70 mm of shoulder->elbow distance per unit."""

UPPER_ARM_KEY = "upperarm_length"
"""Phenotype-dict key (and artefact ``phenotype_names`` entry) holding that local change's value;
absent or 0 = anny's own arm."""

WINTER_UPPER_ARM_RATIO = 0.186
"""Upper-arm length / stature of Drillis & Contini (1966), as tabulated by Winter,
*Biomechanics and Motor Control of Human Movement* (segment lengths as fractions of height H).
Winter draws it between shoulder level (0.818 H) and elbow level (0.630 H)."""

VERTEX_QUANTUM = 1e-4
"""Stored vertex coordinates are int16 multiples of this (0.1 mm; range ±3.27 m)."""

# anny bone (side suffix removed) -> segment (side prefix added back).
_BONE_SEGMENT_BASE = {
    "root": "pelvis", "pelvis": "pelvis", "spine05": "pelvis",
    "spine04": "trunk", "spine03": "trunk", "spine02": "trunk", "spine01": "trunk",
    "clavicle": "trunk", "shoulder01": "trunk",
    "neck01": "head", "neck02": "head", "neck03": "head", "head": "head", "eye": "head",
    "upperarm01": "upper_arm", "upperarm02": "upper_arm",
    "lowerarm01": "forearm", "lowerarm02": "forearm",
    "wrist": "hand", "finger": "hand", "metacarpal": "hand",
    "upperleg01": "thigh", "upperleg02": "thigh",
    "lowerleg01": "shank", "lowerleg02": "shank",
    "foot": "foot", "toe": "foot",
}

JOINT_BONE: dict[str, str] = {
    "lumbar": "spine04",
    "neck": "neck01",
    "left_shoulder": "upperarm01.L", "left_elbow": "lowerarm01.L", "left_wrist": "wrist.L",
    "right_shoulder": "upperarm01.R", "right_elbow": "lowerarm01.R", "right_wrist": "wrist.R",
    "left_hip": "upperleg01.L", "left_knee": "lowerleg01.L", "left_ankle": "foot.L",
    "right_hip": "upperleg01.R", "right_knee": "lowerleg01.R", "right_ankle": "foot.R",
}
"""Joint -> anny bone whose head is the joint centre."""

# Distal landmarks (bone heads) that orient the end segments.
_LANDMARK_BONE = {
    "head_top": "head",  # the skull-base bone head, ~10 cm above neck01
    "left_hand_end": "finger3-1.L", "right_hand_end": "finger3-1.R",  # middle-finger MCP
    "left_toe": "toe2-1.L", "right_toe": "toe2-1.R",  # second-toe MTP (the PiG TOE marker)
}


def bone_segment(bone: str) -> str:
    """The torchmocap segment an anny bone belongs to (``"upperarm02.L"`` -> ``left_upper_arm``)."""
    base, _, side = bone.partition(".")
    key = base.split("-")[0].rstrip("0123456789") if base not in _BONE_SEGMENT_BASE else base
    if key not in _BONE_SEGMENT_BASE:
        raise KeyError(f"anny bone {bone!r}: no segment for it")
    seg = _BONE_SEGMENT_BASE[key]
    if seg in ("pelvis", "trunk", "head"):
        return seg
    if side not in ("L", "R"):
        raise KeyError(f"anny bone {bone!r}: a limb bone without a .L/.R side")
    return ("left_" if side == "L" else "right_") + seg


def default_phenotypes() -> list[dict[str, float]]:
    """The repository's phenotype grid: 120 adults (2 sexes × 5 heights × 4 weights × 3 muscle).

    Heights are anny ``height`` values chosen to span ANSUR II statures (anny's stature is
    linear in ``height``: about 1.353 + 1.089 h m for men, 1.219 + 1.089 h m for women at this
    age): men 1.57–1.92 m, women 1.46–1.81 m. ``proportions`` is 0.5, ``age`` = :data:`ADULT_AGE`.
    """
    grid = []
    heights = {0.0: np.linspace(0.20, 0.52, 5), 1.0: np.linspace(0.22, 0.54, 5)}
    for gender in (0.0, 1.0):
        for h, w, m in itertools.product(heights[gender], (0.0, 1 / 3, 2 / 3, 1.0), (0.0, 0.5, 1.0)):
            grid.append(dict(gender=gender, age=ADULT_AGE, muscle=float(m), weight=float(w),
                             height=float(round(h, 4)), proportions=0.5))
    return grid


def load_anny(cache_dir: Optional[str | Path] = None):
    """anny's model with the repository's topology (float64, CPU) and the upper-arm local change.

    The local change (:data:`UPPER_ARM_CHANGE`) is a blend shape with coefficient 0 unless a
    phenotype sets :data:`UPPER_ARM_KEY`, so models without it are unchanged.

    The first call builds anny's cache (about 75 s and 0.8 GB; ``cache_dir`` or the
    ``ANNY_CACHE_DIR`` environment variable moves it); later calls take about a second.
    """
    try:
        import anny
        import anny.paths
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("building the body repository needs anny: pip install anny") from err
    if cache_dir is not None:
        anny.paths.set_anny_cache_path(cache_dir)
    return anny.Anny(topology=ANNY_TOPOLOGY, phenotypes="default",
                     local_changes=[UPPER_ARM_CHANGE])


def _phenotype_tensor(model, phenotypes: Sequence[dict[str, float]]) -> torch.Tensor:
    labels = list(model.phenotype_labels)
    rows = [[float(p.get(k, 0.5)) for k in labels] for p in phenotypes]
    return torch.tensor(rows, dtype=model.dtype, device=model.device)


def _local_change_tensor(model, upper_arm: torch.Tensor) -> torch.Tensor:
    """(B, L) local-change values of ``model``: :data:`UPPER_ARM_CHANGE` = ``upper_arm`` (B,)."""
    labels = list(getattr(model, "local_change_labels", []) or [])
    out = upper_arm.new_zeros(upper_arm.shape[0], len(labels))
    if UPPER_ARM_CHANGE in labels:
        out[:, labels.index(UPPER_ARM_CHANGE)] = upper_arm
    elif bool((upper_arm != 0).any()):
        raise ValueError(f"anny model lacks the local change {UPPER_ARM_CHANGE!r} (loaded with "
                         f"local_changes={labels}); load it with build.load_anny()")
    return out


def anny_rest(model, phenotype: torch.Tensor, upper_arm: Optional[torch.Tensor] = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """anny's rest vertices (B, V, 3) and bone heads (B, 104, 3), in anny's frame.

    Args:
        model: an ``anny.Anny``.
        phenotype: (B, 6) values of ``model.phenotype_labels``; differentiable.
        upper_arm: optional (B,) values of the local change :data:`UPPER_ARM_CHANGE`
            (default 0: anny's own arm).
    """
    empty = phenotype.new_zeros(phenotype.shape[0], 0)
    if upper_arm is None:
        upper_arm = phenotype.new_zeros(phenotype.shape[0])
    local = _local_change_tensor(model, upper_arm)
    coeffs = model._get_phenotype_blendshape_coefficients(phenotype, local, empty)
    rest = model.get_rest_model(coeffs)
    return rest["rest_vertices"], rest["rest_bone_heads"]


def anny_to_world(vertices: torch.Tensor, points: torch.Tensor, hip_mid: torch.Tensor):
    """anny's frame -> torchmocap rest frame (rotate +90° about Z, feet on the floor, hips at x=y=0).

    Args:
        vertices: (B, V, 3) in anny's frame.
        points: (B, K, 3) other points (bone heads) in anny's frame.
        hip_mid: (B, 3) hip midpoint in anny's frame.

    Returns:
        vertices (B, V, 3) and points (B, K, 3) in the torchmocap rest frame.
    """
    rot = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
                       dtype=vertices.dtype, device=vertices.device)
    v = vertices @ rot.T
    p = points @ rot.T
    h = hip_mid @ rot.T
    offset = torch.stack([-h[:, 0], -h[:, 1], -v[..., 2].amin(-1)], dim=-1).unsqueeze(-2)
    return v + offset, p + offset


def segment_skin_weights(model) -> torch.Tensor:
    """anny's bone weights summed per segment, (V, S) float64, rows summing to 1."""
    seg_of_bone = torch.tensor([names.SEGMENT_INDEX[bone_segment(b)] for b in model.bone_labels])
    idx = model.vertex_bone_indices.long()
    w = model.vertex_bone_weights.to(torch.float64)
    out = torch.zeros(idx.shape[0], names.NUM_SEGMENTS, dtype=torch.float64)
    out.scatter_add_(1, seg_of_bone[idx], w)
    total = out.sum(1, keepdim=True)
    if bool((total <= 0).any()):
        raise RuntimeError("anny: some vertices have no skin weight")
    return out / total


def _normalize(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def anatomical_frames(joints: torch.Tensor, landmarks: dict[str, torch.Tensor]) -> torch.Tensor:
    """Rest anatomical frames (B, S, 4, 4) from joints and distal landmarks (rest frame, facing +X).

    Each frame has columns (X = anterior, Y = subject's left, Z = proximal/long axis) and its
    origin at the segment's proximal joint (pelvis: hip midpoint). Z is:

    - pelvis: world up made orthogonal to the hip axis; Y is the hip axis (right -> left hip);
    - trunk: lumbar -> neck; Y from the right to the left shoulder, made orthogonal to Z;
    - head: neck -> the ``head`` bone head;
    - limbs: distal joint -> proximal joint (e.g. knee -> hip for the thigh);
    - hands: middle-finger MCP -> wrist; feet: second-toe MTP -> ankle (Z points posteriorly
      and up, so the foot's X points forwards and up).

    For all but pelvis and trunk, Y is the world left axis (+Y) made orthogonal to Z; then
    X = Y × Z.

    Args:
        joints: (B, J, 3) joint centres.
        landmarks: name -> (B, 3): ``head_top``, ``left_hand_end``, ``right_hand_end``,
            ``left_toe``, ``right_toe``.
    """
    J = {n: joints[:, i] for i, n in enumerate(names.JOINTS)}
    B = joints.shape[0]
    up = joints.new_tensor([0.0, 0.0, 1.0]).expand(B, 3)
    left = joints.new_tensor([0.0, 1.0, 0.0]).expand(B, 3)
    spec = {}
    hip_mid = 0.5 * (J["left_hip"] + J["right_hip"])
    spec["pelvis"] = (hip_mid, None, J["left_hip"] - J["right_hip"], up)
    spec["trunk"] = (J["lumbar"], J["neck"] - J["lumbar"],
                     J["left_shoulder"] - J["right_shoulder"], None)
    spec["head"] = (J["neck"], landmarks["head_top"] - J["neck"], left, None)
    for side in ("left", "right"):
        s = side + "_"
        spec[s + "upper_arm"] = (J[s + "shoulder"], J[s + "shoulder"] - J[s + "elbow"], left, None)
        spec[s + "forearm"] = (J[s + "elbow"], J[s + "elbow"] - J[s + "wrist"], left, None)
        spec[s + "hand"] = (J[s + "wrist"], J[s + "wrist"] - landmarks[s + "hand_end"], left, None)
        spec[s + "thigh"] = (J[s + "hip"], J[s + "hip"] - J[s + "knee"], left, None)
        spec[s + "shank"] = (J[s + "knee"], J[s + "knee"] - J[s + "ankle"], left, None)
        spec[s + "foot"] = (J[s + "ankle"], J[s + "ankle"] - landmarks[s + "toe"], left, None)
    frames = torch.zeros(B, names.NUM_SEGMENTS, 4, 4, dtype=joints.dtype, device=joints.device)
    for seg, (origin, z, y, z_hint) in spec.items():
        if z is None:  # pelvis: Y exact, Z from the hint
            y = _normalize(y)
            z = _normalize(z_hint - (z_hint * y).sum(-1, keepdim=True) * y)
        else:
            z = _normalize(z)
            y = _normalize(y - (y * z).sum(-1, keepdim=True) * z)
        x = torch.linalg.cross(y, z, dim=-1)
        i = names.SEGMENT_INDEX[seg]
        frames[:, i, :3, 0], frames[:, i, :3, 1], frames[:, i, :3, 2] = x, y, z
        frames[:, i, :3, 3] = origin
        frames[:, i, 3, 3] = 1.0
    return frames


def surface_landmarks(vertices: torch.Tensor, joints: torch.Tensor) -> dict[str, int]:
    """Vertex indices of acromion/radiale-like landmarks on one A-pose rest mesh (shared topology).

    These are the artefact's ``landmark_vertices``, the earlier, A-pose Figure 2 measure
    (``Repository.landmark_distance``), kept for comparison. ANSUR II measures with the arms
    hanging; the Figure 2 measure is now :func:`ansur_arm_length` (its own landmark rule,
    :func:`ansur_landmarks`). Heuristics, in the rest frame (facing +X, left +Y), for each side:

    - ``<side>_acromion``: the highest vertex within 2.5 cm (horizontally) of the vertical line
      1.5 cm lateral of the shoulder joint centre (the top of the shoulder over the joint);
    - ``<side>_radiale``: among vertices within 8 cm of the elbow joint centre whose projection
      on the shoulder->elbow axis is within 1 cm of the elbow, the most lateral one (lateral =
      perpendicular to the arm axis in the frontal plane, away from the body).

    Args:
        vertices: (V, 3) rest vertices of a reference model.
        joints: (J, 3) its joints.
    """
    v = vertices.to(torch.float64)
    out = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        sh = joints[names.JOINT_INDEX[side + "_shoulder"]].to(torch.float64)
        el = joints[names.JOINT_INDEX[side + "_elbow"]].to(torch.float64)
        d = torch.hypot(v[:, 0] - sh[0], v[:, 1] - (sh[1] + sign * 0.015))
        cand = torch.nonzero((d < 0.025) & (v[:, 2] > sh[2])).flatten()
        out[side + "_acromion"] = int(cand[v[cand, 2].argmax()])
        axis = _normalize(el - sh)
        lateral = torch.stack([torch.zeros_like(axis[0]), axis[2], -axis[1]])
        lateral = lateral * torch.sign(lateral[1]) * sign
        t = (v - el) @ axis
        cand = torch.nonzero((t.abs() < 0.01) & ((v - el).norm(dim=-1) < 0.08)).flatten()
        out[side + "_radiale"] = int(cand[((v[cand] - el) @ lateral).argmax()])
    return out


@dataclass
class BuiltModels:
    """Arrays of a batch of built models (numpy, torchmocap rest frame).

    Fields are (M, ...) per model or shared; see :func:`build_models`.
    """

    vertices_q: np.ndarray  # (M, V, 3) int16, multiples of VERTEX_QUANTUM
    joints: np.ndarray  # (M, J, 3) float64
    rest_frames: np.ndarray  # (M, S, 4, 4) float64
    stature: np.ndarray  # (M,) float64, from the quantised vertices
    volume: np.ndarray  # (M,) float64, from the quantised vertices
    phenotype: np.ndarray  # (M, P) float64 in phenotype_names order
    faces: np.ndarray = field(repr=False)  # (F, 3) int32
    labels: np.ndarray = field(repr=False)  # (V,) int8
    skin_weights: np.ndarray = field(repr=False)  # (V, S) float16
    phenotype_names: tuple[str, ...] = PHENOTYPE_NAMES  # + (UPPER_ARM_KEY,) when calibrated


def build_models(model, phenotypes: Sequence[dict[str, float]], batch_size: int = 16) -> BuiltModels:
    """Build models for ``phenotypes`` with anny's batched rest model.

    Args:
        model: ``anny.Anny`` from :func:`load_anny`.
        phenotypes: M phenotype dicts (keys of :data:`PHENOTYPE_NAMES`; missing ones are 0.5),
            optionally with :data:`UPPER_ARM_KEY` (the upper-arm local change; missing = 0).
            When any dict has that key, ``phenotype`` gets it as a 7th column.
        batch_size: phenotypes per anny call (bounds memory; anny's rest model is ~10 ms per model).
    """
    bone = {b: i for i, b in enumerate(model.bone_labels)}
    joint_idx = [bone[JOINT_BONE[j]] for j in names.JOINTS]
    lm_idx = {k: bone[b] for k, b in _LANDMARK_BONE.items()}
    faces = model.faces.long()
    weights = segment_skin_weights(model)
    labels = weights.argmax(1)
    P = _phenotype_tensor(model, phenotypes)
    arm = torch.tensor([float(p.get(UPPER_ARM_KEY, 0.0)) for p in phenotypes],
                       dtype=P.dtype, device=P.device)
    pnames = PHENOTYPE_NAMES + ((UPPER_ARM_KEY,) if any(UPPER_ARM_KEY in p for p in phenotypes)
                                else ())
    out = {k: [] for k in ("vq", "joints", "frames", "stature", "volume")}
    with torch.no_grad():
        for start in range(0, len(P), batch_size):
            verts, heads = anny_rest(model, P[start:start + batch_size],
                                     arm[start:start + batch_size])
            hip_mid = 0.5 * (heads[:, bone["upperleg01.L"]] + heads[:, bone["upperleg01.R"]])
            verts, heads = anny_to_world(verts, heads, hip_mid)
            vq = torch.round(verts / VERTEX_QUANTUM)
            if float(vq.abs().max()) > 32767:
                raise RuntimeError("vertex out of the int16 quantisation range")
            vstored = vq * VERTEX_QUANTUM
            joints = heads[:, joint_idx]
            lms = {k: heads[:, i] for k, i in lm_idx.items()}
            out["vq"].append(vq.to(torch.int16))
            out["joints"].append(joints)
            out["frames"].append(anatomical_frames(joints, lms))
            out["stature"].append(stature(vstored))
            out["volume"].append(mesh_volume(vstored, faces))
    cat = {k: torch.cat(v).numpy() for k, v in out.items()}
    return BuiltModels(
        vertices_q=cat["vq"], joints=cat["joints"], rest_frames=cat["frames"],
        stature=cat["stature"].astype(np.float64), volume=cat["volume"].astype(np.float64),
        phenotype=np.array([[float(p.get(k, 0.0 if k == UPPER_ARM_KEY else 0.5)) for k in pnames]
                            for p in phenotypes]),
        faces=faces.numpy().astype(np.int32), labels=labels.numpy().astype(np.int8),
        skin_weights=weights.numpy().astype(np.float16), phenotype_names=pnames,
    )


def calibrate_upper_arm(model, phenotypes: Sequence[dict[str, float]], ratio: float,
                        tol: float = 1e-5) -> list[dict[str, float]]:
    """Phenotypes with :data:`UPPER_ARM_KEY` set so that shoulder->elbow = ``ratio`` × stature.

    The joint-centre distance (left side; anny is symmetric) is piecewise linear in the local
    change (the ``-incr`` blend shape for positive values, ``-decr`` for negative ones) and the
    stature does not depend on it, so the value is solved from the models at −1, 0 and +1 and
    then checked.

    Args:
        model: ``anny.Anny`` from :func:`load_anny`.
        phenotypes: M phenotype dicts (an existing :data:`UPPER_ARM_KEY` is replaced).
        ratio: target shoulder->elbow distance / stature, e.g. :data:`WINTER_UPPER_ARM_RATIO`.
        tol: accepted error of the result, metres.

    Raises:
        ValueError: for a ratio outside (0, 1), or when the solved models miss the target by
            more than ``tol``.
    """
    if not 0.0 < float(ratio) < 1.0:
        raise ValueError(f"calibrate_upper_arm: ratio must be in (0, 1), got {ratio!r}")
    base = [{k: v for k, v in p.items() if k != UPPER_ARM_KEY} for p in phenotypes]
    sh, el = names.JOINT_INDEX["left_shoulder"], names.JOINT_INDEX["left_elbow"]

    def arm_and_stature(values):
        b = build_models(model, [dict(p, **{UPPER_ARM_KEY: v}) for p, v in zip(base, values)])
        return np.linalg.norm(b.joints[:, el] - b.joints[:, sh], axis=-1), b.stature

    M = len(base)
    d0, s0 = arm_and_stature([0.0] * M)
    dp, _ = arm_and_stature([1.0] * M)
    dm, _ = arm_and_stature([-1.0] * M)
    need = float(ratio) * s0 - d0
    value = np.where(need >= 0, need / (dp - d0), -need / (dm - d0))
    out = [dict(p, **{UPPER_ARM_KEY: float(v)}) for p, v in zip(base, value)]
    d, s = arm_and_stature(value.tolist())
    err = np.abs(d - float(ratio) * s)
    if float(err.max()) > tol:
        raise ValueError(f"calibrate_upper_arm: shoulder->elbow misses {ratio} x stature by "
                         f"{err.max() * 1000:.3f} mm (tolerance {tol * 1000:.3f} mm)")
    return out


def reference_model_index(phenotype: np.ndarray) -> int:
    """Index of the grid model nearest to :data:`REFERENCE_PHENOTYPE` (L1 over its 6 columns).

    Args:
        phenotype: (M, P) phenotype table, first 6 columns in :data:`PHENOTYPE_NAMES` order.
    """
    P = np.asarray(phenotype, dtype=np.float64)[:, :len(REFERENCE_PHENOTYPE)]
    return int(np.argmin(np.abs(P - REFERENCE_PHENOTYPE).sum(1)))


def build_repository(
    path: str | Path,
    phenotypes: Optional[Sequence[dict[str, float]]] = None,
    cache_dir: Optional[str | Path] = None,
    batch_size: int = 16,
    check_watertight: bool = True,
    upper_arm_ratio: Optional[float] = None,
) -> dict[str, float]:
    """Build the repository and write it as a compressed ``.npz``.

    Args:
        path: output file (``torchmocap/data/repository.npz``).
        phenotypes: defaults to :func:`default_phenotypes`.
        cache_dir: anny's cache directory (see :func:`load_anny`).
        batch_size: phenotypes per anny call.
        check_watertight: verify with trimesh that the first mesh is watertight (the volume
            is then well defined).
        upper_arm_ratio: if given, calibrate each model's upper arm with
            :func:`calibrate_upper_arm` (shoulder->elbow = ratio × stature; e.g.
            :data:`WINTER_UPPER_ARM_RATIO`) and store the local-change value as the phenotype
            column :data:`UPPER_ARM_KEY`. None (default): anny's own arms, 6 phenotype columns.

    Returns:
        timings and sizes: ``load_s``, ``build_s``, ``models``, ``bytes``.
    """
    phenotypes = list(phenotypes or default_phenotypes())
    t0 = time.perf_counter()
    model = load_anny(cache_dir)
    t1 = time.perf_counter()
    if upper_arm_ratio is not None:
        phenotypes = calibrate_upper_arm(model, phenotypes, upper_arm_ratio)
    built = build_models(model, phenotypes, batch_size=batch_size)
    if check_watertight:
        import trimesh

        # The upper-arm local change moves vertices per model: check them all then.
        for i in (range(len(phenotypes)) if upper_arm_ratio is not None else [0]):
            mesh = trimesh.Trimesh(built.vertices_q[i] * VERTEX_QUANTUM, built.faces,
                                   process=False)
            if not (mesh.is_watertight and mesh.is_winding_consistent):
                raise RuntimeError(f"anny mesh {i} is not watertight: the volume would be "
                                   "ill-defined")
    # Landmarks on the man of middle height and average build (the topology is shared).
    ref = reference_model_index(built.phenotype)
    lms = surface_landmarks(torch.from_numpy(built.vertices_q[ref] * VERTEX_QUANTUM),
                            torch.from_numpy(built.joints[ref]))
    t2 = time.perf_counter()
    import anny

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        format_version=np.int32(1),
        vertices_q=built.vertices_q,
        vertex_quantum=np.float64(VERTEX_QUANTUM),
        faces=built.faces,
        labels=built.labels,
        skin_weights=built.skin_weights,
        joints=built.joints,
        rest_frames=built.rest_frames,
        stature=built.stature,
        volume=built.volume,
        phenotype=built.phenotype,
        phenotype_names=np.array(built.phenotype_names),
        landmark_names=np.array(list(lms)),
        landmark_vertices=np.array(list(lms.values()), dtype=np.int64),
        segment_names=np.array(names.SEGMENTS),
        joint_names=np.array(names.JOINTS),
        source=np.array(f"anny {anny.__version__}, topology {ANNY_TOPOLOGY}" + (
            "" if upper_arm_ratio is None else
            f", upper arm = {upper_arm_ratio} x stature ({UPPER_ARM_CHANGE})")),
    )
    return dict(load_s=t1 - t0, build_s=t2 - t1, models=len(phenotypes),
                bytes=path.stat().st_size)


def model_from_phenotype(
    model, phenotype: dict[str, float], name: str = "fit", dtype: torch.dtype = torch.float32
) -> ArticulatedModel:
    """One :class:`ArticulatedModel` straight from anny (no quantisation)."""
    built = build_models(model, [phenotype], batch_size=1)
    v = torch.from_numpy(built.vertices_q[0].astype(np.float64) * VERTEX_QUANTUM)
    return ArticulatedModel(
        vertices=v.to(dtype), faces=torch.from_numpy(built.faces.astype(np.int64)),
        labels=torch.from_numpy(built.labels.astype(np.int64)),
        skin_weights=torch.from_numpy(built.skin_weights.astype(np.float32)).to(dtype),
        joints=torch.from_numpy(built.joints[0]).to(dtype),
        rest_frames=torch.from_numpy(built.rest_frames[0]).to(dtype),
        stature=float(built.stature[0]), volume=float(built.volume[0]),
        sex="female" if phenotype.get("gender", 0.5) > 0.5 else "male",
        phenotype=dict(phenotype), name=name,
    )


def fit_phenotype(
    target_stature: float,
    target_volume: float,
    sex: str = "male",
    model=None,
    steps: int = 60,
    fixed: Optional[dict[str, float]] = None,
) -> tuple[dict[str, float], ArticulatedModel]:
    """Continuous fit of anny's ``height`` and ``weight`` to a stature and a volume (needs anny).

    Gradient descent (Adam, float64) on ``((s − s*)/s*)² + ((v − v*)/v*)²`` where ``s`` is the mesh
    height and ``v`` its divergence-theorem volume; ``gender`` from ``sex``, ``age`` =
    :data:`ADULT_AGE`, ``muscle`` and ``proportions`` 0.5 unless given in ``fixed``. Parameters are
    kept in [0, 1] through a sigmoid.

    Returns:
        the fitted phenotype dict and its :class:`ArticulatedModel`.
    """
    if sex not in ("male", "female"):
        raise ValueError(f"fit_phenotype: sex must be 'male' or 'female', got {sex!r}")
    model = model if model is not None else load_anny()
    base = dict(gender=0.0 if sex == "male" else 1.0, age=ADULT_AGE, muscle=0.5, weight=0.5,
                height=0.5, proportions=0.5)
    base.update(fixed or {})
    labels = list(model.phenotype_labels)
    faces = model.faces.long()
    free = torch.zeros(2, dtype=model.dtype, requires_grad=True)  # logits of height, weight
    opt = torch.optim.Adam([free], lr=0.1)
    for _ in range(steps):
        values = dict(base)
        values["height"], values["weight"] = torch.sigmoid(free[0]), torch.sigmoid(free[1])
        P = torch.stack([torch.as_tensor(values[k], dtype=model.dtype) for k in labels])[None]
        verts, _ = anny_rest(model, P)
        s = stature(verts)[0]
        v = mesh_volume(verts, faces)[0]
        loss = ((s - target_stature) / target_stature) ** 2 + ((v - target_volume) / target_volume) ** 2
        opt.zero_grad()
        loss.backward()
        opt.step()
    fitted = dict(base)
    fitted["height"] = float(torch.sigmoid(free[0].detach()))
    fitted["weight"] = float(torch.sigmoid(free[1].detach()))
    return fitted, model_from_phenotype(model, fitted, name="fit")


# ---------------------------------------------------------------------------------------------
# The shape space (a linear basis over anny bodies, shipped as torchmocap/data/shape_space.npz)
# ---------------------------------------------------------------------------------------------

BODY_CHANGES: tuple[str, ...] = (
    # trunk and pelvis
    "stomach-pregnant-incr", "stomach-tone-incr", "pelvis-tone-incr", "buttocks-volume-incr",
    "breast-volume-vert-up", "breast-dist-incr",
    "torso-scale-horiz-incr", "torso-scale-depth-incr", "torso-scale-vert-incr", "torso-vshape-incr",
    "torso-muscle-pectoral-incr", "torso-muscle-dorsi-incr",
    "measure-waist-circ-incr", "measure-hips-circ-incr", "measure-bust-circ-incr",
    "measure-underbust-circ-incr", "measure-shoulder-dist-incr", "measure-frontchest-dist-incr",
    "measure-napetowaist-dist-incr", "measure-waisttohip-dist-incr",
    "hip-scale-horiz-incr", "hip-scale-depth-incr", "hip-scale-vert-incr", "hip-waist-up",
    # neck and head
    "measure-neck-circ-incr", "measure-neck-height-incr", "neck-scale-horiz-incr",
    "neck-scale-depth-incr", "head-scale-vert-incr", "head-scale-horiz-incr",
    "head-scale-depth-incr", "head-fat-incr",
    # arms
    "measure-upperarm-length-incr", "measure-lowerarm-length-incr", "measure-upperarm-circ-incr",
    "l-upperarm-fat-incr", "r-upperarm-fat-incr", "l-upperarm-muscle-incr", "r-upperarm-muscle-incr",
    "l-lowerarm-fat-incr", "r-lowerarm-fat-incr", "l-lowerarm-muscle-incr", "r-lowerarm-muscle-incr",
    # legs and feet
    "measure-upperleg-height-incr", "measure-lowerleg-height-incr", "measure-thigh-circ-incr",
    "measure-knee-circ-incr", "measure-calf-circ-incr", "measure-ankle-circ-incr",
    "l-upperleg-fat-incr", "r-upperleg-fat-incr", "l-upperleg-muscle-incr", "r-upperleg-muscle-incr",
    "l-lowerleg-fat-incr", "r-lowerleg-fat-incr", "l-lowerleg-muscle-incr", "r-lowerleg-muscle-incr",
    "l-foot-scale-incr", "r-foot-scale-incr",
)
"""anny local changes of the body (not the face or the fingers) that the shape space samples and
the benchmark's off-grid subjects use: belly, trunk proportions, limb girths and lengths.
``l-``/``r-`` pairs are drawn nearly equal (people are close to symmetric)."""

SHAPE_POINT_NAMES: tuple[str, ...] = names.JOINTS + tuple(_LANDMARK_BONE)
"""The points the shape space carries besides the vertices: the 14 joints, then the distal
landmarks of :func:`anatomical_frames` (head top, hand ends, toes)."""


def load_anny_body(cache_dir: Optional[str | Path] = None):
    """anny with the repository's topology and the local changes of :data:`BODY_CHANGES`."""
    try:
        import anny
        import anny.paths
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("building the shape space needs anny: pip install anny") from err
    if cache_dir is not None:
        anny.paths.set_anny_cache_path(cache_dir)
    return anny.Anny(topology=ANNY_TOPOLOGY, phenotypes="default", local_changes=list(BODY_CHANGES))


_LENGTH_WORDS = ("height", "length", "vert", "dist")


def sample_body_parameters(n: int, seed: int, change_sd: float = 0.2,
                           height: tuple[float, float] = (0.1, 0.65)) -> list[dict[str, float]]:
    """``n`` random adult bodies: continuous phenotypes and the local changes of :data:`BODY_CHANGES`.

    Half men, half women (anny ``gender`` within 0.1 of 0 or 1); ``age`` 0.77–0.85 (anny's
    18–~70 y); ``muscle``, ``weight`` uniform in [0, 1]; ``height`` uniform in ``height``;
    ``proportions`` in [0.25, 0.75]; every local change N(0, ``change_sd``) clipped to [−1, 1]
    (half that SD for the lengths: ``height``, ``length``, ``vert``, ``dist`` changes), the right
    side of an ``l-``/``r-`` pair within ±0.05 of the left.
    """
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        female = i % 2 == 1
        p = dict(gender=float(1 - rng.uniform(0, 0.1) if female else rng.uniform(0, 0.1)),
                 age=float(rng.uniform(0.77, 0.85)), muscle=float(rng.uniform()),
                 weight=float(rng.uniform()), height=float(rng.uniform(*height)),
                 proportions=float(rng.uniform(0.25, 0.75)))
        for c in BODY_CHANGES:
            if c.startswith("r-") and "l-" + c[2:] in p:
                p[c] = float(np.clip(p["l-" + c[2:]] + rng.uniform(-0.05, 0.05), -1, 1))
            else:
                sd = change_sd * (0.5 if any(w in c for w in _LENGTH_WORDS) else 1.0)
                p[c] = float(np.clip(rng.normal(0, sd), -1, 1))
        out.append(p)
    return out


def body_rest(model, parameters: Sequence[dict[str, float]], batch_size: int = 16
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rest vertices (B, V, 3) and :data:`SHAPE_POINT_NAMES` points (B, P, 3), float64, in the
    torchmocap rest frame, of bodies given as phenotype + local-change dicts (``model`` from
    :func:`load_anny_body`; missing phenotypes are 0.5, missing changes 0)."""
    bone = {b: i for i, b in enumerate(model.bone_labels)}
    idx = [bone[JOINT_BONE[j]] for j in names.JOINTS] + [bone[b] for b in _LANDMARK_BONE.values()]
    P = _phenotype_tensor(model, parameters)
    labels = list(getattr(model, "local_change_labels", []) or [])
    unknown = {k for p in parameters for k in p} - set(PHENOTYPE_NAMES) - set(labels)
    if unknown:
        raise ValueError(f"anny model lacks the local changes {sorted(unknown)} (load it with load_anny_body())")
    L = torch.tensor([[float(p.get(c, 0.0)) for c in labels] for p in parameters], dtype=P.dtype)
    empty = P.new_zeros(1, 0)
    vs, ps = [], []
    with torch.no_grad():
        for s in range(0, len(P), batch_size):
            coeffs = model._get_phenotype_blendshape_coefficients(P[s:s + batch_size], L[s:s + batch_size], empty)
            rest = model.get_rest_model(coeffs)
            verts, heads = rest["rest_vertices"].to(torch.float64), rest["rest_bone_heads"].to(torch.float64)
            hip_mid = 0.5 * (heads[:, bone["upperleg01.L"]] + heads[:, bone["upperleg01.R"]])
            verts, heads = anny_to_world(verts, heads, hip_mid)
            vs.append(verts)
            ps.append(heads[:, idx])
    return torch.cat(vs), torch.cat(ps)


def body_model(model, parameters: dict[str, float], name: str = "anny_body",
               dtype: torch.dtype = torch.float64) -> ArticulatedModel:
    """One off-grid :class:`ArticulatedModel` straight from anny (phenotype and local changes;
    ``model`` from :func:`load_anny_body`), with anny's own joints."""
    verts, pts = body_rest(model, [parameters], batch_size=1)
    J = len(names.JOINTS)
    lms = {k: pts[:, J + i] for i, k in enumerate(_LANDMARK_BONE)}
    frames = anatomical_frames(pts[:, :J], lms)
    weights = segment_skin_weights(model)
    faces = model.faces.long()
    return ArticulatedModel(
        vertices=verts[0].to(dtype), faces=faces, labels=weights.argmax(1),
        skin_weights=weights.to(dtype), joints=pts[0, :J].to(dtype), rest_frames=frames[0].to(dtype),
        stature=float(stature(verts)[0]), volume=float(mesh_volume(verts, faces)[0]),
        sex="female" if parameters.get("gender", 0.5) > 0.5 else "male",
        phenotype={k: float(v) for k, v in parameters.items()}, name=name)


def build_shape_space(
    path: str | Path,
    samples: int = 600,
    components: int = 40,
    seed: int = 0,
    stature_range: tuple[float, float] = (1.42, 2.05),
    repository=None,
    cache_dir: Optional[str | Path] = None,
    batch_size: int = 16,
) -> dict[str, float]:
    """Write the shape space: a PCA over anny bodies of the vertices **and** the joints and frame
    landmarks (:data:`SHAPE_POINT_NAMES`), so the chain moves with the shape.

    The bodies are the repository's grid plus ``samples`` random ones
    (:func:`sample_body_parameters`, seed ``seed``, the first ``samples`` whose stature is in
    ``stature_range``). Components are stored as float16 multiples of
    their standard deviation (a coefficient of 1 is one SD), the mean in float64; the repository
    models' coefficients (least squares) and the random bodies' coefficients and parameters are
    stored for priors and tests. See :mod:`torchmocap.body.shape_space`.

    Returns:
        ``models``, ``components``, ``bytes``, ``explained`` (variance fraction kept),
        ``rms_mm`` (the vertices' reconstruction RMS over the bodies), ``build_s``.
    """
    from torchmocap.body.repository import load_repository

    t0 = time.perf_counter()
    repo = repository if repository is not None else load_repository()
    model = load_anny_body(cache_dir)
    params = sample_body_parameters(2 * samples, seed)
    verts, pts = body_rest(model, params, batch_size)
    s = stature(verts)
    keep = torch.nonzero((s >= stature_range[0]) & (s <= stature_range[1])).flatten()[:samples]
    if len(keep) < samples:
        raise RuntimeError(f"only {len(keep)} of {2 * samples} random bodies within {stature_range} m")
    params = [params[int(i)] for i in keep]
    verts, pts = verts[keep], pts[keep]
    grid = [dict(zip(repo.phenotype_names, map(float, row))) for row in repo.phenotype]
    gv, gp = body_rest(model, grid, batch_size)
    V = verts.shape[1]
    X = torch.cat([torch.cat([verts, gv]).flatten(1), torch.cat([pts, gp]).flatten(1)], 1)
    mean = X.mean(0)
    U, S, Vh = torch.linalg.svd(X - mean, full_matrices=False)
    n = X.shape[0]
    sd = S / math.sqrt(n - 1)
    K = int(components)
    basis = (Vh[:K] * sd[:K, None])  # (K, D): one SD per coefficient
    basis16 = basis.to(torch.float16)
    b64 = basis16.to(torch.float64)
    coeffs = torch.linalg.lstsq(b64.T, (X - mean).T).solution.T  # (n, K)
    recon = mean + coeffs @ b64
    rms = float(((recon - X)[:, :3 * V].reshape(n, V, 3).norm(dim=-1) ** 2).mean().sqrt())
    repo_x = torch.cat([torch.from_numpy(repo.vertices_q.astype(np.float64) * repo.vertex_quantum).flatten(1),
                        torch.cat([torch.from_numpy(repo.joints), gp[:, len(names.JOINTS):]], 1).flatten(1)], 1)
    repo_c = torch.linalg.lstsq(b64.T, (repo_x - mean).T).solution.T
    import anny

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pnames = PHENOTYPE_NAMES + BODY_CHANGES
    np.savez_compressed(
        path,
        format_version=np.int32(1),
        num_vertices=np.int64(V),
        mean=mean.numpy(),
        components=basis16.numpy(),
        point_names=np.array(SHAPE_POINT_NAMES),
        repository_coefficients=repo_c.numpy().astype(np.float32),
        sample_coefficients=coeffs[:samples].numpy().astype(np.float32),
        sample_parameters=np.array([[p.get(k, 0.0) for k in pnames] for p in params], dtype=np.float32),
        parameter_names=np.array(pnames),
        singular_sd=sd[: min(len(sd), 4 * K)].numpy(),
        source=np.array(f"anny {anny.__version__}, topology {ANNY_TOPOLOGY}, {samples} random bodies "
                        f"(seed {seed}) + the {len(repo)} repository phenotypes, {K} components"),
    )
    explained = float((sd[:K] ** 2).sum() / (sd ** 2).sum())
    return dict(models=n, components=K, bytes=path.stat().st_size, explained=explained,
                rms_mm=1000 * rms, build_s=time.perf_counter() - t0)
