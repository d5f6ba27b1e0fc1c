"""Upper-arm length of the repository against the population (the paper's Figure 2), from the artefact.

The comparison part of :mod:`torchmocap.body.build` (which re-exports every name here); it needs
no anny, only the built artefact:

    - ANSUR II's public tables and the linear trend of a measure against stature
      (:func:`read_ansur`, :func:`trend_vs_population`);
    - ANSUR II's measuring posture and landmarks: both arms hanging with the elbows straight
      (:func:`hanging_arm_poses`), acromion and radiale as face points of the shared topology
      (:func:`ray_outermost_hit`, :func:`ansur_landmarks`), and the acromion–radiale length of
      every model in that posture (:func:`ansur_arm_length`);
    - the figure itself (:func:`plot_figure2`).

Convention: torchmocap rest frame (Z up, metres, subject facing +X, subject's left +Y).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from torchmocap import names
from torchmocap.body.build import _normalize
from torchmocap.body.model import _apply
from torchmocap.body.model import posed_joints as posed_joint_centres
from torchmocap.utils import smallest_rotation

__all__ = [
    "ANSUR_ACROMION_LATERAL",
    "ANSUR_LANDMARKS",
    "ANSUR_RADIALE_DISTAL",
    "ansur_arm_length",
    "ansur_landmarks",
    "hanging_arm_poses",
    "plot_figure2",
    "ray_outermost_hit",
    "read_ansur",
    "trend_vs_population",
]


# --- Comparison with the population (the paper's Figure 2) ------------------------------------

def read_ansur(folder: str | Path, columns: Sequence[str] = ("stature", "acromionradialelength")
               ) -> dict[str, dict[str, np.ndarray]]:
    """ANSUR II public tables (``ansur2_{male,female}_public.csv``, latin-1) -> sex -> column -> mm.

    Raises:
        FileNotFoundError: naming the missing file. KeyError: naming a missing column.
    """
    import csv

    out = {}
    for sex in ("male", "female"):
        path = Path(folder) / f"ansur2_{sex}_public.csv"
        with open(path, encoding="latin-1", newline="") as fh:
            rows = list(csv.DictReader(fh))
        cols = {}
        for c in columns:
            if rows and c not in rows[0]:
                raise KeyError(f"{path}: no column {c!r}")
            cols[c] = np.array([float(r[c]) for r in rows])
        out[sex] = cols
    return out


def trend_vs_population(stature_m: np.ndarray, length_m: np.ndarray, pop_stature_mm: np.ndarray,
                        pop_length_mm: np.ndarray, n: int = 50) -> dict[str, np.ndarray | float]:
    """The repository's linear trend against the population's regression, in residual SDs.

    Fits ``length = a·stature + b`` to the repository (metres) and to the population (mm), and
    evaluates both on ``n`` statures spanning the repository.

    Returns:
        ``stature_mm`` (n,), ``repo_mm`` (n,), ``pop_mm`` (n,), ``z`` (n,) = (repo − pop) /
        residual SD of the population regression, ``resid_sd_mm``, ``repo_slope``, ``pop_slope``.
    """
    s = np.asarray(stature_m) * 1000.0
    q = np.polyfit(s, np.asarray(length_m) * 1000.0, 1)
    p = np.polyfit(pop_stature_mm, pop_length_mm, 1)
    resid_sd = float(np.std(pop_length_mm - np.polyval(p, pop_stature_mm), ddof=2))
    grid = np.linspace(s.min(), s.max(), n)
    repo, pop = np.polyval(q, grid), np.polyval(p, grid)
    return dict(stature_mm=grid, repo_mm=repo, pop_mm=pop, z=(repo - pop) / resid_sd,
                resid_sd_mm=resid_sd, repo_slope=float(q[0]), pop_slope=float(p[0]))


# --- ANSUR II's measuring posture and landmarks (the Figure 2 measure) -------------------------

ANSUR_ACROMION_LATERAL = 0.010
"""Acromion rule offset (metres): the vertical ray starts this far lateral of the shoulder joint.

Anatomy, fixed before any measurement: the lateral edge of the acromial process lies about 1 cm
lateral of the glenohumeral centre (glenoid -> lateral acromion is ~0.65-0.7 of glenoid -> lateral
greater tuberosity, the "acromion index", and the glenohumeral centre lies one humeral-head
radius, ~2.4 cm, lateral of the glenoid)."""

ANSUR_RADIALE_DISTAL = 0.010
"""Radiale rule offset (metres): the lateral ray starts this far distal of the elbow joint.

Anatomy, fixed before any measurement: the top of the radial head is at the humeroradial joint
line, about one capitulum radius (~1 cm) distal of the elbow flexion axis (anny's ``lowerarm01``
head, the repository's elbow joint centre)."""

ANSUR_LANDMARKS: tuple[str, ...] = ("left_acromion", "left_radiale", "right_acromion",
                                    "right_radiale")
"""Names of the landmarks of :func:`ansur_landmarks`."""


def _rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) minimal rotation taking the direction of a (..., 3) to that of b (..., 3)."""
    cos = (_normalize(a) * _normalize(b)).sum(-1)
    if bool((cos < -1.0 + 1e-9).any()):
        raise ValueError("hanging_arm_poses: an arm points straight up; the rotation that brings "
                         "it down is not unique")
    return smallest_rotation(a, b)


def _rotation_about(rotation: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) rigid transform rotating by (..., 3, 3) about the point (..., 3)."""
    out = torch.zeros(*rotation.shape[:-2], 4, 4, dtype=rotation.dtype, device=rotation.device)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = point - (rotation @ point.unsqueeze(-1)).squeeze(-1)
    out[..., 3, 3] = 1.0
    return out


def hanging_arm_poses(joints: torch.Tensor) -> torch.Tensor:
    """World-from-rest segment poses of ANSUR II's posture: both arms hanging, elbows straight.

    For each side, the upper arm (and everything distal of it) is rotated about the shoulder
    joint by the minimal rotation that points the shoulder->elbow axis straight down (−Z); then
    the forearm and the hand are rotated about the (moved) elbow joint by the minimal rotation
    that points the elbow->wrist axis straight down, i.e. the elbow is straight. Every other
    segment keeps the identity (the trunk, with the scapula and clavicle, does not move).

    Convention:
        Torchmocap rest frame (Z up, facing +X, subject's left +Y). Use the poses with
        :func:`torchmocap.body.lbs` / ``ArticulatedModel.pose_lbs`` (the repository's skinning)
        and move the joints with their distal segment (``ArticulatedModel.posed_joints``).

    Args:
        joints: (..., J, 3) rest joint centres.

    Returns:
        (..., S, 4, 4) world-from-rest poses.

    Raises:
        ValueError: when an arm points straight up (the rotation is not unique).
    """
    from torchmocap.errors import check_shape

    check_shape(joints, ["*", str(names.NUM_JOINTS), "3"], "joints")
    S = names.NUM_SEGMENTS
    eye = torch.eye(4, dtype=joints.dtype, device=joints.device)
    poses = eye.expand(*joints.shape[:-2], S, 4, 4).clone()
    down = joints.new_tensor([0.0, 0.0, -1.0]).expand(joints[..., 0, :].shape)
    J, seg = names.JOINT_INDEX, names.SEGMENT_INDEX
    for side in ("left", "right"):
        s, e, w = (joints[..., J[f"{side}_{n}"], :] for n in ("shoulder", "elbow", "wrist"))
        upper = _rotation_about(_rotation_between(e - s, down), s)
        e1, w1 = _apply(upper, e), _apply(upper, w)
        lower = _rotation_about(_rotation_between(w1 - e1, down), e1) @ upper
        poses[..., seg[f"{side}_upper_arm"], :, :] = upper
        poses[..., seg[f"{side}_forearm"], :, :] = lower
        poses[..., seg[f"{side}_hand"], :, :] = lower
    return poses


def ray_outermost_hit(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray,
                      direction: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """The farthest intersection of a ray with a triangle mesh (Möller–Trumbore, vectorised).

    Args:
        vertices: (V, 3). faces: (F, 3). origin: (3,). direction: (3,), any length.

    Returns:
        face index, barycentric coordinates (3,) of the hit in that face (weights of its
        vertices 0, 1, 2) and the hit point (3,).

    Raises:
        ValueError: when the ray (t > 0) misses the mesh.
    """
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-14
    inv = 1.0 / np.where(ok, det, 1.0)
    s = o - tri[:, 0]
    u = (s * p).sum(1) * inv
    q = np.cross(s, e1)
    v = (q * d).sum(1) * inv
    t = (q * e2).sum(1) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    if not hit.any():
        raise ValueError(f"ray_outermost_hit: the ray from {o.tolist()} along {d.tolist()} misses "
                         "the mesh")
    k = int(np.flatnonzero(hit)[np.argmax(t[hit])])
    return k, np.array([1.0 - u[k] - v[k], u[k], v[k]]), o + t[k] * d


def ansur_landmarks(vertices: np.ndarray, joints: np.ndarray, faces: np.ndarray
                    ) -> dict[str, tuple[int, np.ndarray]]:
    """Acromion and radiale of both sides on one mesh in ANSUR II's posture, as face points.

    The rule (world frame, facing +X, left +Y; the mesh posed with :func:`hanging_arm_poses`):

    - ``<side>_acromion``: the outermost skin point on the vertical (+Z) ray from the point
      :data:`ANSUR_ACROMION_LATERAL` (1 cm) lateral (±Y) of the shoulder joint centre;
    - ``<side>_radiale``: the outermost skin point on the lateral ray from the point
      :data:`ANSUR_RADIALE_DISTAL` (1 cm) distal of the elbow joint centre along the
      shoulder->elbow axis; lateral = world ±Y made perpendicular to that axis (the arm hangs
      in the coronal plane, so this is the outward normal of the arm there).

    "Outermost" is the farthest intersection along the ray. A landmark is stored as a point of
    a face (face index, barycentric coordinates), not as the nearest vertex: the topology is
    shared, so the same face point is the landmark on every model.

    Args:
        vertices: (V, 3) posed mesh. joints: (J, 3) posed joint centres. faces: (F, 3).

    Returns:
        name (:data:`ANSUR_LANDMARKS`) -> (face index, barycentric (3,)).
    """
    v = np.asarray(vertices, dtype=np.float64)
    j = np.asarray(joints, dtype=np.float64)
    out = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        sh, el = j[names.JOINT_INDEX[side + "_shoulder"]], j[names.JOINT_INDEX[side + "_elbow"]]
        axis = (el - sh) / np.linalg.norm(el - sh)
        lateral = np.array([0.0, sign, 0.0])
        lateral = lateral - (lateral @ axis) * axis
        start = sh + ANSUR_ACROMION_LATERAL * np.array([0.0, sign, 0.0])
        f, b, _ = ray_outermost_hit(v, faces, start, np.array([0.0, 0.0, 1.0]))
        out[side + "_acromion"] = (f, b)
        f, b, _ = ray_outermost_hit(v, faces, el + ANSUR_RADIALE_DISTAL * axis, lateral)
        out[side + "_radiale"] = (f, b)
    return out


def ansur_arm_length(vertices: np.ndarray, joints: np.ndarray, faces: np.ndarray,
                     skin_weights: np.ndarray, reference: int, side: str = "left") -> np.ndarray:
    """Acromion–radiale length in ANSUR II's posture: the repository's Figure 2 measure.

    ANSUR II measures acromion–radiale standing, arms hanging at the sides, parallel to the long
    axis of the upper arm. Here, for every model:

    1. pose the arms hanging with the elbows straight (:func:`hanging_arm_poses`) and skin the
       mesh with the repository's own segment skin weights (:func:`torchmocap.body.lbs`);
    2. pick the landmarks once, with :func:`ansur_landmarks`, on the posed mesh of model
       ``reference`` (the builder's reference man, :func:`~torchmocap.body.build.reference_model_index`), as face
       points of the shared topology;
    3. measure the landmark difference along the posed shoulder->elbow axis (vertical).

    (The earlier measure, ``Repository.landmark_distance("left_acromion", "left_radiale",
    along=("left_shoulder", "left_elbow"))``, takes two vertices of the A-pose rest mesh and is
    kept for comparison.)

    Args:
        vertices: (M, V, 3) rest vertices, metres.
        joints: (M, J, 3) rest joint centres.
        faces: (F, 3) shared triangles.
        skin_weights: (V, S) shared skin weights (rows summing to 1).
        reference: index of the model the landmarks are picked on.
        side: ``"left"`` or ``"right"``.

    Returns:
        (M,) lengths in metres.
    """
    if side not in ("left", "right"):
        raise ValueError(f"ansur_arm_length: side must be 'left' or 'right', got {side!r}")
    M = len(vertices)
    if not 0 <= int(reference) < M:
        raise ValueError(f"ansur_arm_length: reference must be in [0, {M}), got {reference}")
    from torchmocap.body.model import lbs

    faces = np.asarray(faces, dtype=np.int64)
    w = torch.as_tensor(np.asarray(skin_weights, dtype=np.float64))
    J = torch.as_tensor(np.asarray(joints, dtype=np.float64))
    poses = hanging_arm_poses(J)  # (M, S, 4, 4)
    posed_j = posed_joint_centres(poses, J).numpy()
    ref_v = lbs(poses[reference], torch.as_tensor(np.asarray(vertices[reference], np.float64)), w)
    marks = ansur_landmarks(ref_v.numpy(), posed_j[reference], faces)
    pts = []
    for name in (side + "_acromion", side + "_radiale"):
        f, b = marks[name]
        idx = faces[f]
        rest = torch.as_tensor(np.asarray(vertices[:, idx], dtype=np.float64))  # (M, 3, 3)
        # LBS of the face's three vertices on every model (the formula of torchmocap.body.lbs)
        blended = torch.einsum("ks,msij->mkij", w[idx], poses[..., :3, :])
        posed = (blended[..., :3] @ rest.unsqueeze(-1)).squeeze(-1) + blended[..., 3]
        pts.append(np.einsum("mkc,k->mc", posed.numpy(), b))
    axis = (posed_j[:, names.JOINT_INDEX[side + "_elbow"]]
            - posed_j[:, names.JOINT_INDEX[side + "_shoulder"]])
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return np.abs(((pts[1] - pts[0]) * axis).sum(1))


def plot_figure2(repo, ansur_folder: str | Path, out: str | Path) -> dict[str, dict]:
    """Figure 2: upper-arm length against stature, repository over ANSUR II (PNG at ``out``).

    Plots, per sex, ANSUR II acromion–radiale length (points, with the regression ±2 residual
    SD) and three repository measures (left side): the acromion–radiale in ANSUR II's posture
    (``repo.acromion_radiale()``, :func:`ansur_arm_length`; the Figure 2 measure), the earlier
    A-pose mesh measure (``repo.landmark_distance(..., along=...)``, drawn lighter) and the
    shoulder->elbow joint-centre distance (which is *not* the same quantity).

    Returns:
        sex -> {"ansur_posture": ..., "a_pose": ..., "joint": ...}, each a
        :func:`trend_vs_population` result.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pop = read_ansur(ansur_folder)
    measures = {
        "ansur_posture": repo.acromion_radiale("left"),
        "a_pose": repo.landmark_distance("left_acromion", "left_radiale",
                                         along=("left_shoulder", "left_elbow")),
        "joint": repo.joint_distance("left_shoulder", "left_elbow"),
    }
    style = {  # marker, line, alpha, label
        "ansur_posture": ("o", "-", 1.0,
                          "repository: acromion–radiale, arms hanging (ANSUR posture)"),
        "a_pose": ("^", "--", 0.35,
                   "repository: acromion–radiale on the A-pose rest mesh (earlier)"),
        "joint": ("x", ":", 1.0, "repository: shoulder–elbow joint centres"),
    }
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2), sharey=True)
    result = {}
    for ax, sex, colour in zip(axes, ("male", "female"), ("tab:blue", "tab:red")):
        ps, pl = pop[sex]["stature"], pop[sex]["acromionradialelength"]
        m = repo.sex == sex
        result[sex] = {k: trend_vs_population(repo.stature[m], L[m], ps, pl)
                       for k, L in measures.items()}
        ax.scatter(ps, pl, s=2, c="0.75", label=f"ANSUR II {sex} (n={len(ps)}), acromion–radiale")
        g = np.linspace(ps.min(), ps.max(), 20)
        pfit = np.polyfit(ps, pl, 1)
        sd = result[sex]["joint"]["resid_sd_mm"]
        ax.plot(g, np.polyval(pfit, g), "k-", lw=1, label="ANSUR regression")
        for k in (-2, 2):
            ax.plot(g, np.polyval(pfit, g) + k * sd, "k--", lw=0.8,
                    label="±2 residual SD" if k == 2 else None)
        st = repo.stature[m] * 1000
        for key, L in measures.items():
            marker, line, alpha, label = style[key]
            r = result[sex][key]
            colours = (dict(c=colour) if marker != "^"
                       else dict(facecolors="none", edgecolors=colour))
            ax.scatter(st, L[m] * 1000, s=14, marker=marker, alpha=alpha, label=label, **colours)
            ax.plot(r["stature_mm"], r["repo_mm"], line, c=colour, lw=1.5, alpha=alpha)
        z = {k: result[sex][k]["z"] for k in measures}
        zh = z["ansur_posture"]
        ax.set_title(f"{sex}: hanging {zh.min():+.1f}..{zh.max():+.1f}"
                     f" SD, A-pose {z['a_pose'].min():+.1f}..{z['a_pose'].max():+.1f} SD, "
                     f"joints {z['joint'].min():+.1f}..{z['joint'].max():+.1f} SD", fontsize=8.5)
        ax.set_xlabel("stature (mm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, loc="upper left")
    axes[0].set_ylabel("upper-arm length (mm)")
    fig.suptitle("Figure 2: upper-arm length vs stature, anny repository over ANSUR II")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return result
