"""Articulated ICP with soft-joint constraints (paper, section 3.4), batched Gauss–Newton.

Each of the S = 15 segments carries one rigid transform, its pose ``T_s`` (world-from-rest,
(4, 4)). A model point ``x_i`` of segment ``l[i]`` is placed at ``R_l x_i + t_l``. The fit
minimises, per sample,

    F = w_H * sum_i w_i ||R_l[i] x_i + t_l[i] - z_c(i)||^2
        + sum_j w_G * w_G[j] ||R_p q_j + t_p - R_c q_j - t_c||^2,

where ``z_c(i)`` is the hull point matched to ``x_i`` (:mod:`torchmocap.correspondence`),
``q_j`` the rest location of joint j, and (p, c) its proximal and distal segments
(:data:`torchmocap.names.JOINT_PAIRS`).

Convention:
    Increments are left-multiplied and rotate about each segment's current centroid ``c_s``
    (the posed centroid of its rest points): a posed point ``y`` moves to
    ``exp(dr) (y - c_s) + c_s + dt``, i.e. ``T_s <- [exp(dr), c_s - exp(dr) c_s + dt] @ T_s``.
    The parameter vector of one sample is ``(dr_0, dt_0, ..., dr_14, dt_14)`` (90 entries);
    ``delta`` tensors have shape (B, S, 6) with the rotation vector (radians) first. Rotating
    about the centroid rather than the world origin keeps the normal equations well scaled
    wherever the subject stands.

The normal equations are never built from a dense (3M x 90) Jacobian: every point pair touches
the 6 parameters of one segment, so its contribution reduces to per-segment sums
(``sum w``, ``sum w d``, ``sum w d d^T``, ``sum w e``, ``sum w d x e``, with ``d = y - c``
and ``e = y - z``) gathered with a one-hot batched product; every joint couples two segments (6 x 6
off-diagonal blocks). The (B, 90, 90) system is solved in float64 with a Cholesky factorisation
and Levenberg–Marquardt damping; a step is kept only when it lowers F for the current pairs.
:func:`residuals` and :func:`jacobian` give the same problem densely for tests and baselines.

With an exact backend (k-d tree, brute force) the model->hull neighbours are cached between
iterations and only re-queried for points that may have changed neighbour (a provable bound
from the two nearest distances, ``ICPOptions.cache_nn``); late iterations re-query 15-20 % of
the points.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Sequence

import roma
import torch

from torchmocap.correspondence import (
    Correspondences,
    NearestNeighbor,
    find_correspondences,
    make_nn,
    valid_mask,
)
from torchmocap.errors import ConfigError, ShapeError, check_shape
from torchmocap.names import JOINT_PAIRS, NUM_SEGMENTS, SEGMENT_PARENT

__all__ = [
    "ICPOptions",
    "PoseSolution",
    "TrackerOptions",
    "TrackResult",
    "Tracker",
    "ProceduralBody",
    "solve_pose",
    "residuals",
    "jacobian",
    "normal_equations",
    "apply_increment",
    "transform_points",
    "joint_predictions",
    "segment_centroids",
    "consistent_chain",
    "yaw_hypotheses",
    "centroid_alignment",
    "heading_from_trajectory",
    "forward_kinematics",
    "procedural_body",
]


# --------------------------------------------------------------------------------------------
# Options and results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ICPOptions:
    """Settings of one articulated ICP solve."""

    w_H: float = 1.0
    """Weight of the point term H (per pair)."""
    w_G: float = 100.0
    """Global weight of the joint term G, multiplied by the per-joint weights. One joint then
    weighs about as much as the points of a small segment (with ``w_H = 1``); much larger values
    make the joints practically hard, smaller ones let them drift."""
    max_iterations: int = 15
    """ICP iterations (one correspondence search and one damped Gauss–Newton step each)."""
    nn: str = "kdtree"
    """Nearest-neighbour backend: ``"kdtree"``, ``"voxel"`` or ``"brute"``."""
    voxel_size: float = 0.02
    """Voxel edge (metres) of the ``"voxel"`` backend (its build time grows as 1 / size^3;
    the refined lookup stays close to exact at 2 cm, see :mod:`torchmocap.correspondence`)."""
    max_distance: float = math.inf
    """Pairs farther apart than this (metres) are rejected."""
    max_normal_angle: float | None = None
    """Pairs whose normals differ by more than this angle (radians) are rejected; None: off."""
    symmetric: bool = False
    """Also match each hull point to its nearest model point."""
    damping: float = 1e-4
    """Initial Levenberg–Marquardt damping factor (relative to the diagonal)."""
    max_trials: int = 8
    """Damping increases tried per iteration before the step is given up."""
    xtol: float = 1e-6
    """Converged when the largest step component (rad or m) falls below this."""
    ftol: float = 1e-10
    """... or when the relative decrease of F falls below this."""
    cache_nn: bool = True
    """Re-query a model point's neighbour only when it may have changed: with exact backends
    (kdtree, brute) the two nearest hull points are kept, and the neighbour provably stays
    the same while the point has moved less than half their distance gap. Same results, fewer
    queries."""

    def __post_init__(self) -> None:
        if self.max_iterations < 0:
            raise ConfigError(f"icp.max_iterations: expected >= 0, got {self.max_iterations}")
        if self.w_H <= 0 or self.w_G < 0:
            raise ConfigError(f"icp weights: expected w_H > 0 and w_G >= 0, got {self.w_H}, {self.w_G}")
        if self.max_trials < 1:
            raise ConfigError(f"icp.max_trials: expected >= 1, got {self.max_trials}")
        if self.nn not in ("kdtree", "voxel", "brute"):
            raise ConfigError(f"icp.nn: unknown backend {self.nn!r}; valid: brute, kdtree, voxel")


class PoseSolution(NamedTuple):
    """Result of :func:`solve_pose` (B samples).

    Attributes:
        poses: (B, S, 4, 4) world-from-rest segment transforms.
        converged: (B,) bool, before ``max_iterations`` the step fell below ``xtol``, the relative
            decrease of F below ``ftol``, or no damped step lowered F for the current pairs
            (a fixed point of the ICP); never set for a diverged sample.
        iterations: (B,) long, iterations run for each sample.
        rms: (B,) root-mean-square distance of the kept pairs at ``poses`` (metres; ``inf``
            for a sample without pairs).
        joint_mismatch: (B, J) distance between the two segments' predictions of each joint.
        cost: (B,) objective F at ``poses`` (fresh correspondences).
        num_pairs: (B,) long, number of kept pairs.
        diverged: (B,) bool, a non-finite value appeared or F per kept pair ended above 1.5
            times its start; the returned pose is then the best iterate seen (never NaN).
    """

    poses: torch.Tensor
    converged: torch.Tensor
    iterations: torch.Tensor
    rms: torch.Tensor
    joint_mismatch: torch.Tensor
    cost: torch.Tensor
    num_pairs: torch.Tensor
    diverged: torch.Tensor


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------


def _pairs_tensor(pairs: Sequence[Sequence[int]] | torch.Tensor | None, device) -> torch.Tensor:
    if pairs is None:
        pairs = JOINT_PAIRS
    p = torch.as_tensor(pairs, dtype=torch.long, device=device).reshape(-1, 2)
    return p


def segment_centroids(points: torch.Tensor, labels: torch.Tensor, num_segments: int = NUM_SEGMENTS) -> torch.Tensor:
    """Rest centroid of each segment's points (zero for a segment without points).

    Args:
        points: (M, 3) rest model points.
        labels: (M,) long segment index of each point.
        num_segments: S.

    Returns:
        (S, 3) centroids.
    """
    s = torch.zeros(num_segments, 3, dtype=points.dtype, device=points.device)
    s.scatter_add_(0, labels[:, None].expand(-1, 3), points)
    n = torch.bincount(labels, minlength=num_segments).to(points.dtype)
    return s / n.clamp(min=1)[:, None]


def transform_points(poses: torch.Tensor, points: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Place rest model points with their segments' poses.

    Args:
        poses: (B, S, 4, 4) segment poses.
        points: (M, 3) rest points.
        labels: (M,) segment of each point.

    Returns:
        (B, M, 3) posed points.
    """
    R = poses[..., :3, :3].index_select(1, labels)
    t = poses[..., :3, 3].index_select(1, labels)
    return torch.einsum("bmij,mj->bmi", R, points.to(poses.dtype)) + t


def joint_predictions(
    poses: torch.Tensor, joints: torch.Tensor, pairs: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each joint as predicted by its proximal and by its distal segment.

    Args:
        poses: (B, S, 4, 4) segment poses.
        joints: (J, 3) rest joint locations.
        pairs: (J, 2) (proximal, distal) segment indices; default ``JOINT_PAIRS``.

    Returns:
        proximal (B, J, 3) and distal (B, J, 3) predictions.
    """
    pairs = _pairs_tensor(pairs, poses.device)
    q = joints.to(poses.dtype)
    a_p = torch.einsum("bjik,jk->bji", poses[:, pairs[:, 0], :3, :3], q) + poses[:, pairs[:, 0], :3, 3]
    a_c = torch.einsum("bjik,jk->bji", poses[:, pairs[:, 1], :3, :3], q) + poses[:, pairs[:, 1], :3, 3]
    return a_p, a_c


def _gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[b, idx[b, p]]`` for x (B, N, C) and idx (B, P), via :func:`torch.gather` (fast on CPU)."""
    return torch.gather(x, 1, idx[..., None].expand(*idx.shape, x.shape[-1]))


def _posed_centroids(poses: torch.Tensor, centroids: torch.Tensor) -> torch.Tensor:
    return torch.einsum("bsij,sj->bsi", poses[..., :3, :3], centroids.to(poses.dtype)) + poses[..., :3, 3]


def apply_increment(poses: torch.Tensor, delta: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """Compose a left-multiplied increment rotating about ``centers``.

    Args:
        poses: (B, S, 4, 4) current poses.
        delta: (B, S, 6) increments (rotation vector, translation).
        centers: (B, S, 3) rotation centres (world).

    Returns:
        (B, S, 4, 4) ``[E, c - E c + dt] @ poses`` with ``E = exp(dr)``.
    """
    E = roma.rotvec_to_rotmat(delta[..., :3].to(poses.dtype))
    c = centers.to(poses.dtype)
    inc_t = c - torch.einsum("bsij,bsj->bsi", E, c) + delta[..., 3:].to(poses.dtype)
    R = E @ poses[..., :3, :3]
    t = torch.einsum("bsij,bsj->bsi", E, poses[..., :3, 3]) + inc_t
    out = torch.zeros_like(poses)
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1
    return out


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([z, -w, y, w, z, -x, -y, x, z], dim=-1).reshape(*v.shape[:-1], 3, 3)


def _joint_weights(w_G: float, joint_weights: torch.Tensor | None, J: int, like: torch.Tensor) -> torch.Tensor:
    if joint_weights is None:
        return torch.full((J,), float(w_G), dtype=like.dtype, device=like.device)
    jw = torch.as_tensor(joint_weights, dtype=like.dtype, device=like.device)
    if jw.shape != (J,):
        raise ShapeError(f"joint_weights: expected shape ({J},), got {tuple(jw.shape)}")
    return float(w_G) * jw


# --------------------------------------------------------------------------------------------
# Residuals, dense Jacobian (references) and block normal equations (the solver's path)
# --------------------------------------------------------------------------------------------


def residuals(
    delta: torch.Tensor,
    poses: torch.Tensor,
    points: torch.Tensor,
    labels: torch.Tensor,
    corr: Correspondences,
    joints: torch.Tensor,
    pairs: torch.Tensor | None = None,
    w_H: float = 1.0,
    joint_weights: torch.Tensor | None = None,
    centroids: torch.Tensor | None = None,
) -> torch.Tensor:
    """Weighted point-to-point and joint residuals after the increment ``delta``.

    ``F = sum(residuals**2)``; the analytic Jacobian at ``delta = 0`` is :func:`jacobian`.

    Args:
        delta: (B, S, 6) increments (see the module's convention).
        poses: (B, S, 4, 4) current poses.
        points: (M, 3) rest model points.
        labels: (M,) segment of each point.
        corr: correspondences with src (B, P), tgt (B, P, 3), weight (B, P).
        joints: (J, 3) rest joints.
        pairs: (J, 2) joint segment pairs; default ``JOINT_PAIRS``.
        w_H: point weight.
        joint_weights: (J,) effective joint weights (``w_G * w_G[j]``); default ones.
        centroids: (S, 3) rest centroids; default :func:`segment_centroids`.

    Returns:
        (B, 3P + 3J) residuals, point residuals first (pair-major, xyz minor).
    """
    S = poses.shape[1]
    if centroids is None:
        centroids = segment_centroids(points, labels, S)
    pairs = _pairs_tensor(pairs, poses.device)
    J = pairs.shape[0]
    jw = _joint_weights(1.0, joint_weights, J, poses)
    centers = _posed_centroids(poses, centroids)
    new = apply_increment(poses, delta, centers)
    B = poses.shape[0]
    posed = transform_points(new, points, labels)
    y = _gather_rows(posed, corr.src)
    rp = (y - corr.tgt.to(poses.dtype)) * (w_H * corr.weight.to(poses.dtype))[..., None].sqrt()
    a_p, a_c = joint_predictions(new, joints, pairs)
    rj = (a_p - a_c) * jw.sqrt()[None, :, None]
    return torch.cat([rp.reshape(B, -1), rj.reshape(B, -1)], dim=1)


def jacobian(
    poses: torch.Tensor,
    points: torch.Tensor,
    labels: torch.Tensor,
    corr: Correspondences,
    joints: torch.Tensor,
    pairs: torch.Tensor | None = None,
    w_H: float = 1.0,
    joint_weights: torch.Tensor | None = None,
    centroids: torch.Tensor | None = None,
) -> torch.Tensor:
    """Dense analytic Jacobian of :func:`residuals` at ``delta = 0`` (reference / baseline).

    Args: as :func:`residuals` (without ``delta``).

    Returns:
        (B, 3P + 3J, 6S) Jacobian.
    """
    B, S = poses.shape[:2]
    if centroids is None:
        centroids = segment_centroids(points, labels, S)
    pairs = _pairs_tensor(pairs, poses.device)
    J = pairs.shape[0]
    jw = _joint_weights(1.0, joint_weights, J, poses)
    centers = _posed_centroids(poses, centroids)
    posed = transform_points(poses, points, labels)
    bidx = torch.arange(B, device=poses.device)[:, None]
    y = _gather_rows(posed, corr.src)
    seg = labels.index_select(0, corr.src.reshape(-1)).reshape(corr.src.shape)  # (B, P)
    P = y.shape[1]
    d = y - _gather_rows(centers, seg)
    sw = (w_H * corr.weight.to(poses.dtype)).sqrt()[..., None, None]
    eye = torch.eye(3, dtype=poses.dtype, device=poses.device).expand(B, P, 3, 3)
    blk = torch.cat([-_skew(d), eye], dim=-1) * sw  # (B, P, 3, 6)
    Jp = torch.zeros(B, P, 3, S, 6, dtype=poses.dtype, device=poses.device)
    Jp.scatter_(3, seg[:, :, None, None, None].expand(B, P, 3, 1, 6), blk[:, :, :, None, :])
    a_p, a_c = joint_predictions(poses, joints, pairs)
    u_p = a_p - centers[:, pairs[:, 0]]
    u_c = a_c - centers[:, pairs[:, 1]]
    eyej = torch.eye(3, dtype=poses.dtype, device=poses.device).expand(B, J, 3, 3)
    sj = jw.sqrt()[None, :, None, None]
    Jj = torch.zeros(B, J, S, 3, 6, dtype=poses.dtype, device=poses.device)
    jr = torch.arange(J, device=poses.device)
    Jj[:, jr, pairs[:, 0]] += torch.cat([-_skew(u_p), eyej], -1) * sj
    Jj[:, jr, pairs[:, 1]] -= torch.cat([-_skew(u_c), eyej], -1) * sj
    Jj = Jj.transpose(2, 3)  # (B, J, 3, S, 6)
    return torch.cat([Jp.reshape(B, 3 * P, 6 * S), Jj.reshape(B, 3 * J, 6 * S)], dim=1)


def normal_equations(
    poses: torch.Tensor,
    points: torch.Tensor,
    labels: torch.Tensor,
    corr: Correspondences,
    joints: torch.Tensor,
    pairs: torch.Tensor | None = None,
    w_H: float = 1.0,
    joint_weights: torch.Tensor | None = None,
    centroids: torch.Tensor | None = None,
    posed: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss–Newton system ``J^T J``, gradient ``J^T r`` and cost ``r^T r``, block-assembled.

    Equal to ``jacobian(...)`` / ``residuals(0, ...)`` products but without the dense Jacobian:
    each pair adds to one 6 x 6 diagonal block via per-segment sums, each joint to two diagonal
    and two off-diagonal blocks. Everything is accumulated in float64.

    Args: as :func:`jacobian`, plus ``posed`` (B, M, 3), the posed model points if already
        computed.

    Returns:
        JtJ (B, 6S, 6S), Jtr (B, 6S) and cost (B,), all float64.
    """
    B, S = poses.shape[:2]
    f64 = torch.float64
    dev = poses.device
    if centroids is None:
        centroids = segment_centroids(points, labels, S)
    pairs = _pairs_tensor(pairs, dev)
    J = pairs.shape[0]
    P64 = poses.to(f64)
    jw = _joint_weights(1.0, joint_weights, J, P64)
    centers = _posed_centroids(P64, centroids)
    if posed is None:
        posed = transform_points(P64, points, labels)
    y = _gather_rows(posed.to(f64), corr.src)  # (B, P, 3)
    seg = labels.index_select(0, corr.src.reshape(-1)).reshape(corr.src.shape)
    d = y - _gather_rows(centers, seg)
    e = y - corr.tgt.to(f64)
    w = (w_H * corr.weight.to(f64))[..., None]
    feats = torch.cat(
        [
            w,
            w * d,
            (w[..., None] * d[..., :, None] * d[..., None, :]).reshape(*d.shape[:-1], 9),
            w * e,
            w * torch.cross(d, e, dim=-1),
            w * (e * e).sum(-1, keepdim=True),
        ],
        dim=-1,
    )  # (B, P, 20)
    # Per-segment sums as a one-hot batched product: index_add_/scatter_add_ with few, sorted
    # destination rows serialise on the CPU's threads (10-100x slower).
    onehot = torch.zeros(B, S, seg.shape[1], dtype=f64, device=dev).scatter_(1, seg[:, None, :], 1.0)
    stats = torch.bmm(onehot, feats)  # (B, S, 20)
    W, Sd, Sdd = stats[..., 0], stats[..., 1:4], stats[..., 4:13].reshape(B, S, 3, 3)
    Se, Sde, See = stats[..., 13:16], stats[..., 16:19], stats[..., 19]
    eye = torch.eye(3, dtype=f64, device=dev)
    tr = Sdd.diagonal(dim1=-2, dim2=-1).sum(-1)
    Hrr = tr[..., None, None] * eye - Sdd
    Hrt = _skew(Sd)
    Htt = W[..., None, None] * eye
    Hs = torch.cat([torch.cat([Hrr, Hrt], -1), torch.cat([Hrt.transpose(-1, -2), Htt], -1)], -2)
    blocks = torch.zeros(B, S, S, 6, 6, dtype=f64, device=dev)
    sr = torch.arange(S, device=dev)
    blocks[:, sr, sr] = Hs
    g = torch.cat([Sde, Se], -1)  # (B, S, 6)
    cost = See.sum(-1)
    if J:
        a_p, a_c = joint_predictions(P64, joints, pairs)
        u_p = a_p - centers[:, pairs[:, 0]]
        u_c = a_c - centers[:, pairs[:, 1]]
        eyej = eye.expand(B, J, 3, 3)
        Jp = torch.cat([-_skew(u_p), eyej], -1)  # (B, J, 3, 6)
        Jc = -torch.cat([-_skew(u_c), eyej], -1)
        r = a_p - a_c
        wj = jw[None, :, None, None]
        p, c = pairs[:, 0], pairs[:, 1]
        Bi = torch.arange(B, device=dev)[:, None].expand(B, J)
        pe, ce = p[None].expand(B, J), c[None].expand(B, J)
        blocks.index_put_((Bi, pe, pe), wj * Jp.transpose(-1, -2) @ Jp, accumulate=True)
        blocks.index_put_((Bi, ce, ce), wj * Jc.transpose(-1, -2) @ Jc, accumulate=True)
        blocks.index_put_((Bi, pe, ce), wj * Jp.transpose(-1, -2) @ Jc, accumulate=True)
        blocks.index_put_((Bi, ce, pe), wj * Jc.transpose(-1, -2) @ Jp, accumulate=True)
        g.index_put_((Bi, pe), (wj[..., 0] * torch.einsum("bjki,bjk->bji", Jp, r)), accumulate=True)
        g.index_put_((Bi, ce), (wj[..., 0] * torch.einsum("bjki,bjk->bji", Jc, r)), accumulate=True)
        cost = cost + (jw[None] * (r * r).sum(-1)).sum(-1)
    JtJ = blocks.permute(0, 1, 3, 2, 4).reshape(B, 6 * S, 6 * S)
    return JtJ, g.reshape(B, 6 * S), cost


def _objective(poses, points, labels, corr, joints, pairs, w_H, jw) -> tuple[torch.Tensor, torch.Tensor]:
    """Cost F (B,) and point sum of squares (B,) of fixed pairs at ``poses`` (float64)."""
    B = poses.shape[0]
    posed = transform_points(poses, points, labels)
    y = _gather_rows(posed, corr.src)
    e2 = ((y - corr.tgt.to(poses.dtype)) ** 2).sum(-1) * corr.weight.to(poses.dtype)
    a_p, a_c = joint_predictions(poses, joints, pairs)
    g2 = ((a_p - a_c) ** 2).sum(-1)
    pts = e2.sum(-1)
    return w_H * pts + (jw[None] * g2).sum(-1), pts


# --------------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------------


def _locality_order(points: torch.Tensor, labels: torch.Tensor, cell: float = 0.03) -> torch.Tensor:
    """A permutation (M,) sorting points by segment, then by a 3 cm grid cell (x, y, z)."""
    if points.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=points.device)
    c = torch.floor((points - points.min(0).values) / cell).long()
    g = int(c.max()) + 1
    key = ((labels * g + c[:, 0]) * g + c[:, 1]) * g + c[:, 2]
    return torch.argsort(key, stable=True)


class _NNCache:
    """Model->hull neighbours kept between ICP iterations (exact; see ``ICPOptions.cache_nn``).

    After a two-nearest query at position ``y0`` with distances ``d1 <= d2``, a point now at
    ``y`` with ``|y - y0| = m`` is at most ``d1 + m`` from the old neighbour and at least
    ``d2 - m`` from every other hull point, so the neighbour cannot change while
    ``2 m < d2 - d1``. Only the other points are queried again.
    """

    def __init__(self) -> None:
        self.pos: torch.Tensor | None = None
        self.idx: torch.Tensor | None = None
        self.gap: torch.Tensor | None = None
        self.queries = 0  # points queried, for benchmarks

    def lookup(self, nn, q: torch.Tensor, hull: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, M, _ = q.shape
        if self.pos is None:
            need = torch.ones(B, M, dtype=torch.bool, device=q.device)
            self.pos = q.clone()
            self.idx = torch.full((B, M), -1, dtype=torch.long, device=q.device)
            self.gap = torch.zeros(B, M, dtype=q.dtype, device=q.device)
        else:
            need = 2 * (q - self.pos).norm(dim=-1) >= self.gap
        counts = need.sum(1)
        m = int(counts.max()) if M else 0
        if m > 0:
            self.queries += int(counts.sum())
            # Compact the points to re-query to the front of each row (stable order).
            sel = torch.argsort((~need).to(torch.int8), dim=1, stable=True)[:, :m]
            d2, i2 = nn.query2(_gather_rows(q, sel), counts)
            real = torch.arange(m, device=q.device)[None] < counts[:, None]
            # Padded slots write to a spare column M that is dropped.
            tgt = torch.where(real, sel, torch.full_like(sel, M))
            pos = torch.cat([self.pos, self.pos[:, :1]], 1)
            idx = torch.cat([self.idx, self.idx[:, :1]], 1)
            gap = torch.cat([self.gap, self.gap[:, :1]], 1)
            pos.scatter_(1, tgt[..., None].expand(-1, -1, 3), _gather_rows(q, sel))
            idx.scatter_(1, tgt, i2[..., 0])
            g = d2[..., 1] - d2[..., 0]
            gap.scatter_(1, tgt, torch.where(torch.isnan(g), torch.zeros_like(g), g))
            self.pos, self.idx, self.gap = pos[:, :M], idx[:, :M], gap[:, :M]
        near = _gather_rows(hull.to(q.dtype), self.idx.clamp(min=0))
        dist = torch.where(self.idx >= 0, (near - q).norm(dim=-1), torch.full_like(q[..., 0], math.inf))
        return dist, self.idx


def _check_model(points, labels, joints, model_normals, num_segments):
    check_shape(points, ["M", "3"], "points")
    check_shape(labels, ["M"], "labels")
    check_shape(joints, ["J", "3"], "joints")
    if labels.shape[0] != points.shape[0]:
        raise ShapeError(f"labels: expected ({points.shape[0]},) to match points, got {tuple(labels.shape)}")
    if labels.dtype != torch.long:
        raise ShapeError(f"labels: expected dtype torch.long, got {labels.dtype}")
    if labels.numel() and (labels.min() < 0 or labels.max() >= num_segments):
        raise ShapeError(f"labels: expected values in [0, {num_segments}), got [{int(labels.min())}, {int(labels.max())}]")
    if model_normals is not None:
        check_shape(model_normals, ["M", "3"], "model_normals")
        if model_normals.shape[0] != points.shape[0]:
            raise ShapeError(f"model_normals: expected {tuple(points.shape)}, got {tuple(model_normals.shape)}")


def solve_pose(
    points: torch.Tensor,
    labels: torch.Tensor,
    joints: torch.Tensor,
    hull: torch.Tensor,
    lengths: torch.Tensor | None = None,
    init_poses: torch.Tensor | None = None,
    *,
    model_normals: torch.Tensor | None = None,
    hull_normals: torch.Tensor | None = None,
    joint_weights: torch.Tensor | None = None,
    pairs: Sequence[Sequence[int]] | torch.Tensor | None = None,
    options: ICPOptions | None = None,
    nn: NearestNeighbor | None = None,
) -> PoseSolution:
    """Fit the articulated model to B hull point sets (batched soft-joint articulated ICP).

    Args:
        points: (M, 3) model points in the rest pose.
        labels: (M,) long segment index of each model point, in [0, S).
        joints: (J, 3) rest joint locations.
        hull: (B, N, 3) padded hull points.
        lengths: (B,) number of real hull points per sample; None means all N.
        init_poses: (B, S, 4, 4) starting poses; default identity (the rest pose).
        model_normals: (M, 3) rest model normals (for normal rejection), optional.
        hull_normals: (B, N, 3) hull normals, optional.
        joint_weights: (J,) per-joint weights multiplying ``options.w_G``; default ones.
        pairs: (J, 2) (proximal, distal) segment of each joint; default ``JOINT_PAIRS``.
        options: :class:`ICPOptions`.
        nn: a backend already built on ``hull`` / ``lengths`` (skips the build); default a new
            ``options.nn`` backend.

    Returns:
        :class:`PoseSolution`; poses in ``points.dtype`` on ``hull.device``.
    """
    opt = options or ICPOptions()
    check_shape(hull, ["B", "N", "3"], "hull")
    B = hull.shape[0]
    dev = hull.device
    S = NUM_SEGMENTS if init_poses is None else init_poses.shape[1]
    f64 = torch.float64
    out_dtype = points.dtype
    points, labels, joints = points.to(dev), labels.to(dev), joints.to(dev)
    _check_model(points, labels, joints, model_normals, S)
    pairs_t = _pairs_tensor(pairs, dev)
    if pairs_t.shape[0] != joints.shape[0]:
        raise ShapeError(f"joints: expected ({pairs_t.shape[0]}, 3) for {pairs_t.shape[0]} joint pairs, got {tuple(joints.shape)}")
    if init_poses is None:
        poses = torch.eye(4, dtype=f64, device=dev).expand(B, S, 4, 4).clone()
    else:
        check_shape(init_poses, ["B", "S", "4", "4"], "init_poses")
        if init_poses.shape[0] != B:
            raise ShapeError(f"init_poses: expected batch {B} to match hull, got {init_poses.shape[0]}")
        if not torch.isfinite(init_poses).all():
            bad = (~torch.isfinite(init_poses)).flatten(1).any(1).nonzero().flatten().tolist()
            raise ValueError(f"init_poses: non-finite values in samples {bad}")
        poses = init_poses.to(device=dev, dtype=f64).clone()
    if hull_normals is not None:
        check_shape(hull_normals, ["B", "N", "3"], "hull_normals")
    # Internal order: by segment, then along a coarse spatial grid, so that successive queries
    # are near each other (cache-friendlier k-d tree queries); no output depends on this order.
    order = _locality_order(points, labels)
    points, labels = points[order], labels[order]
    if model_normals is not None:
        model_normals = model_normals.to(dev)[order]
    P64 = points.to(f64)
    J = joints.shape[0]
    jw = _joint_weights(opt.w_G, joint_weights, J, P64)
    centroids = segment_centroids(P64, labels, S)
    mn = None if model_normals is None else model_normals.to(device=dev, dtype=f64)
    min_cos = None if opt.max_normal_angle is None else math.cos(opt.max_normal_angle)
    if nn is None:
        kw = {"voxel_size": opt.voxel_size} if opt.nn == "voxel" else {}
        nn = make_nn(opt.nn, **kw).build(hull, lengths)
    cache = _NNCache() if (opt.cache_nn and hasattr(nn, "query2")) else None

    def correspond(p):
        posed = transform_points(p, P64, labels)
        normals = None if mn is None else torch.einsum("bmij,mj->bmi", p[..., :3, :3].index_select(1, labels), mn)
        q = posed.to(hull.dtype)
        m2h = None if cache is None else cache.lookup(nn, q, hull)
        corr = find_correspondences(
            q, hull, nn, lengths, normals, hull_normals,
            opt.max_distance, min_cos, opt.symmetric, m2h=m2h,
        )
        return posed, Correspondences(corr.src, corr.tgt.to(f64), corr.weight.to(f64), corr.dist)

    lam = torch.full((B,), float(opt.damping), dtype=f64, device=dev)
    converged = torch.zeros(B, dtype=torch.bool, device=dev)
    diverged = torch.zeros(B, dtype=torch.bool, device=dev)
    iterations = torch.zeros(B, dtype=torch.long, device=dev)
    # Best iterate by cost per kept pair (comparable when rejection changes the pair count).
    best_score = torch.full((B,), math.inf, dtype=f64, device=dev)
    best_poses = poses.clone()
    start_score = None
    eye = torch.eye(6 * S, dtype=f64, device=dev)

    def track_best(p, cost, corr):
        nonlocal best_score, best_poses, start_score
        score = cost / corr.weight.sum(-1).clamp(min=1)
        score = torch.where(torch.isfinite(score), score, torch.full_like(score, math.inf))
        if start_score is None:
            start_score = score.clone()
        better = score < best_score
        best_score = torch.where(better, score, best_score)
        best_poses = torch.where(better[:, None, None, None], p, best_poses)
        return score

    for _ in range(opt.max_iterations):
        posed, corr = correspond(poses)
        JtJ, g, cost = normal_equations(poses, P64, labels, corr, joints, pairs_t, opt.w_H, jw, centroids, posed)
        finite = torch.isfinite(cost) & torch.isfinite(g).all(-1) & torch.isfinite(JtJ).flatten(1).all(-1)
        diverged |= ~finite
        track_best(poses, cost, corr)
        active = ~converged & ~diverged
        if not active.any():
            break
        JtJ = torch.where(finite[:, None, None], JtJ, eye)
        g = torch.where(finite[:, None], g, torch.zeros_like(g))
        diag = JtJ.diagonal(dim1=-2, dim2=-1)
        floor = 1e-9 * diag.mean(-1, keepdim=True).clamp(min=1e-12)
        centers = _posed_centroids(poses, centroids)
        done = ~active
        step = torch.zeros(B, dtype=f64, device=dev)
        new_cost = cost.clone()
        for _trial in range(opt.max_trials):
            A = JtJ + torch.diag_embed(lam[:, None] * (diag + floor))
            L, info = torch.linalg.cholesky_ex(A)
            ok_chol = info == 0
            L = torch.where(ok_chol[:, None, None], L, eye)
            delta = -torch.cholesky_solve(g[..., None], L)[..., 0]
            delta = torch.where(ok_chol[:, None], delta, torch.zeros_like(delta))
            cand = apply_increment(poses, delta.reshape(B, S, 6), centers)
            c_new, _ = _objective(cand, P64, labels, corr, joints, pairs_t, opt.w_H, jw)
            ok = ok_chol & torch.isfinite(c_new) & torch.isfinite(cand).flatten(1).all(-1)
            ok = ok & (c_new <= cost)
            accept = ok & ~done
            reject = ~ok & ~done
            poses = torch.where(accept[:, None, None, None], cand, poses)
            step = torch.where(accept, delta.abs().amax(-1), step)
            new_cost = torch.where(accept, c_new, new_cost)
            lam = torch.where(accept, (lam / 10).clamp(min=1e-12), lam)
            lam = torch.where(reject, lam * 10, lam)
            done = done | accept
            if bool(done.all()):
                break
        iterations = iterations + active.long()
        stuck = active & ~done  # no damping gave a decrease: a minimum for these pairs
        small = active & done & ((step < opt.xtol) | ((cost - new_cost) <= opt.ftol * cost.abs()))
        converged = converged | stuck | small
        lam = torch.where(stuck, torch.full_like(lam, opt.damping), lam)
    # Final evaluation with fresh correspondences.
    posed, corr = correspond(poses)
    cost, pts = _objective(poses, P64, labels, corr, joints, pairs_t, opt.w_H, jw)
    score = track_best(poses, cost, corr)
    diverged |= ~torch.isfinite(cost)
    # A solve whose final cost per pair rose markedly above its start went astray.
    diverged |= score > 1.5 * start_score + 1e-30
    if bool(diverged.any()):
        poses = torch.where(diverged[:, None, None, None], best_poses, poses)
        posed, corr = correspond(poses)
        cost, pts = _objective(poses, P64, labels, corr, joints, pairs_t, opt.w_H, jw)
    n_pairs = corr.weight.sum(-1)
    rms = torch.where(n_pairs > 0, (pts / n_pairs.clamp(min=1)).clamp(min=0).sqrt(), torch.full_like(pts, math.inf))
    a_p, a_c = joint_predictions(poses, joints, pairs_t)
    mismatch = (a_p - a_c).norm(dim=-1)
    return PoseSolution(
        poses=poses.to(out_dtype),
        converged=converged & ~diverged,
        iterations=iterations,
        rms=rms.to(out_dtype),
        joint_mismatch=mismatch.to(out_dtype),
        cost=cost.to(out_dtype),
        num_pairs=n_pairs.round().long(),
        diverged=diverged,
    )


# --------------------------------------------------------------------------------------------
# Post-processing: a consistent kinematic chain
# --------------------------------------------------------------------------------------------


def consistent_chain(
    poses: torch.Tensor,
    points: torch.Tensor,
    labels: torch.Tensor,
    joints: torch.Tensor,
    pairs: Sequence[Sequence[int]] | torch.Tensor | None = None,
    joint_weight: float = 100.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Make soft-joint poses a consistent kinematic chain.

    The joint centre is the midpoint of the two segments' predictions (paper, 3.4). Each
    segment's orientation is then re-fitted by one weighted Procrustes
    (:func:`roma.rigid_points_registration`) that maps its rest points to their soft-joint
    positions (total weight 1) and its rest joints to the midpoints (weight ``joint_weight``
    each): the segment points at its joint centres while its twist stays the one the points gave.
    Finally the translations are chained from the root (pelvis) down the tree so that each
    segment's proximal joint lies exactly where its parent predicts it: the chain's joint
    mismatch is zero, and its joints lie close to (not exactly on) the midpoints when the rigid
    model's segment lengths differ from the midpoint distances.

    Args:
        poses: (B, S, 4, 4) soft-joint segment poses.
        points: (M, 3) rest model points.
        labels: (M,) segment of each point.
        joints: (J, 3) rest joints.
        pairs: (J, 2) joint segment pairs; default ``JOINT_PAIRS``.
        joint_weight: weight of each joint relative to all points of a segment together.

    Returns:
        chain poses (B, S, 4, 4) and joint centres (B, J, 3).
    """
    check_shape(poses, ["B", "S", "4", "4"], "poses")
    B, S = poses.shape[:2]
    dev, dt = poses.device, poses.dtype
    pairs_t = _pairs_tensor(pairs, dev)
    points, labels, joints = points.to(dev, dt), labels.to(dev), joints.to(dev, dt)
    a_p, a_c = joint_predictions(poses, joints, pairs_t)
    centres = 0.5 * (a_p + a_c)
    if B == 0:
        return poses.clone(), centres
    # Padded per-segment tables: [points of s | joints of s | a small virtual frame].
    counts = torch.bincount(labels, minlength=S)
    order = torch.argsort(labels, stable=True)
    start = torch.cumsum(counts, 0) - counts
    K = int(counts.max()) if labels.numel() else 0
    rank = torch.arange(labels.numel(), device=dev) - start[labels[order]]
    pt_idx = torch.full((S, max(K, 1)), -1, dtype=torch.long, device=dev)
    pt_idx[labels[order], rank] = order
    seg_joints = [[j for j in range(pairs_t.shape[0]) if int(pairs_t[j, 0]) == s or int(pairs_t[j, 1]) == s] for s in range(S)]
    Jm = max(1, max(len(v) for v in seg_joints))
    jt_idx = torch.full((S, Jm), -1, dtype=torch.long, device=dev)
    for s, v in enumerate(seg_joints):
        if v:
            jt_idx[s, : len(v)] = torch.tensor(v, device=dev)
    cen = segment_centroids(points, labels, S)
    frame = torch.cat([torch.zeros(1, 3, dtype=dt, device=dev), 0.1 * torch.eye(3, dtype=dt, device=dev)])
    virt = cen[:, None, :] + frame[None]  # (S, 4, 3)
    src = torch.cat([points[pt_idx.clamp(min=0)], joints[jt_idx.clamp(min=0)], virt], 1)  # (S, K', 3)
    w_pt = (pt_idx >= 0).to(dt) / counts.clamp(min=1).to(dt)[:, None]
    w_jt = (jt_idx >= 0).to(dt) * joint_weight
    w_vt = torch.full((S, 4), 1e-3, dtype=dt, device=dev)
    wts = torch.cat([w_pt, w_jt, w_vt], 1)
    # Targets: own predictions for points / virtual frame, midpoints for joints.
    R, t = poses[..., :3, :3], poses[..., :3, 3]
    own = torch.einsum("bsij,skj->bski", R, src) + t[:, :, None, :]
    mid = centres[:, jt_idx.clamp(min=0)]  # (B, S, Jm, 3)
    n_pt = pt_idx.shape[1]
    tgt = own.clone()
    tgt[:, :, n_pt:n_pt + Jm] = torch.where((jt_idx >= 0)[None, :, :, None], mid, own[:, :, n_pt:n_pt + Jm])
    Rn, tn = roma.rigid_points_registration(
        src[None].expand(B, -1, -1, -1).reshape(B * S, -1, 3).to(torch.float64),
        tgt.reshape(B * S, -1, 3).to(torch.float64),
        weights=wts[None].expand(B, -1, -1).reshape(B * S, -1).to(torch.float64),
    )
    Rn = Rn.reshape(B, S, 3, 3).to(dt)
    tn = tn.reshape(B, S, 3).to(dt).clone()
    # Chain the translations from the root: each segment's proximal joint sits exactly where its
    # parent puts it, so the two predictions of every joint coincide.
    parent_joint = {int(pairs_t[j, 1]): (int(pairs_t[j, 0]), j) for j in range(pairs_t.shape[0])}
    for s in _tree_order(pairs_t, S):
        if s in parent_joint:
            p, j = parent_joint[s]
            q = joints[j]
            tn[:, s] = Rn[:, p] @ q + tn[:, p] - Rn[:, s] @ q
    out = torch.zeros_like(poses)
    out[..., :3, :3] = Rn
    out[..., :3, 3] = tn
    out[..., 3, 3] = 1
    return out, centres


def _tree_order(pairs: torch.Tensor, S: int) -> list[int]:
    """Segments ordered so that every parent precedes its children (roots first)."""
    children: dict[int, list[int]] = {}
    child_set = set()
    for p, c in pairs.tolist():
        children.setdefault(p, []).append(c)
        child_set.add(c)
    order = [s for s in range(S) if s not in child_set]
    i = 0
    while i < len(order):
        order.extend(children.get(order[i], []))
        i += 1
    return order


# --------------------------------------------------------------------------------------------
# Initial alignment
# --------------------------------------------------------------------------------------------


def centroid_alignment(
    model_center: torch.Tensor, target_center: torch.Tensor, yaw: torch.Tensor, num_segments: int = NUM_SEGMENTS
) -> torch.Tensor:
    """Whole-body poses: turn the rest model by ``yaw`` about the vertical through its centre,
    then move that centre onto ``target_center``.

    Args:
        model_center: (3,) rest model centre (e.g. the mean of its points).
        target_center: (B, 3) centres to align to (e.g. the hull's centre of volume).
        yaw: (B,) rotation about +Z, radians.
        num_segments: S.

    Returns:
        (B, S, 4, 4) poses, equal for every segment.
    """
    check_shape(target_center, ["B", "3"], "target_center")
    dt = target_center.dtype
    yaw = yaw.to(dt)
    rv = torch.stack([torch.zeros_like(yaw), torch.zeros_like(yaw), yaw], -1)
    Rz = roma.rotvec_to_rotmat(rv)
    c = model_center.to(target_center)
    T = torch.zeros(yaw.shape[0], 4, 4, dtype=dt, device=target_center.device)
    T[:, :3, :3] = Rz
    T[:, :3, 3] = target_center - Rz @ c
    T[:, 3, 3] = 1
    return T[:, None].expand(-1, num_segments, 4, 4).clone()


def yaw_hypotheses(num: int, like: torch.Tensor) -> torch.Tensor:
    """``num`` yaw angles evenly spread over a full turn, (num,) radians (dtype/device of ``like``)."""
    return torch.arange(num, dtype=like.dtype, device=like.device) * (2 * math.pi / num)


def heading_from_trajectory(centers: torch.Tensor, valid: torch.Tensor, min_travel: float = 0.1) -> float | None:
    """Heading (radians about +Z, from +X) of the horizontal motion of a centre trajectory.

    Args:
        centers: (T, 3) centre of the hull per frame.
        valid: (T,) bool, frames whose centre is meaningful.
        min_travel: horizontal distance (metres) below which no heading is returned.

    Returns:
        The heading of (last valid centre - first valid centre), or None when the subject moved
        less than ``min_travel``.
    """
    idx = torch.nonzero(valid).flatten()
    if idx.numel() < 2:
        return None
    d = centers[idx[-1], :2] - centers[idx[0], :2]
    if float(d.norm()) < min_travel:
        return None
    return float(torch.atan2(d[1], d[0]))


# --------------------------------------------------------------------------------------------
# Tracker over a sequence
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrackerOptions:
    """Settings of :class:`Tracker`."""

    icp: ICPOptions = field(default_factory=ICPOptions)
    """Options of every per-frame solve."""
    init: str = "centroid"
    """First-frame alignment: ``"centroid"`` (heading from the centre trajectory, falling back to
    hypotheses when the subject hardly moves) or ``"hypotheses"``."""
    num_hypotheses: int = 8
    """Yaw hypotheses solved as one batch for ``init="hypotheses"``."""
    first_frame_iterations: int = 40
    """ICP iterations for the first frame."""
    first_frame_symmetric: bool = True
    """Match in both directions on the first frame (a wider basin from the rough alignment)."""
    first_frame_coarse_iterations: int = 0
    """Iterations of a coarse first-frame stage before the regular solve: joints weighted
    ``first_frame_joint_weight``, symmetric matching, a 0.3 m gate and no normal test (0: off)."""
    first_frame_joint_weight: float = 1e4
    """Joint weight of that coarse stage (nearly hard joints)."""
    constant_velocity: bool = True
    """Start each frame from a constant-velocity prediction of the two previous poses."""
    hard_joints: bool = False
    """Replace ``icp.w_G`` by ``hard_joint_weight`` (practically rigid joints), for comparison."""
    hard_joint_weight: float = 1e6
    """The joint weight of the hard-joint mode."""
    min_points: int = 50
    """Frames with fewer hull points are flagged and keep the previous pose."""
    postprocess: bool = True
    """Return chain-consistent poses (:func:`consistent_chain`) rather than the soft ones."""
    model_forward: tuple[float, float, float] = (1.0, 0.0, 0.0)
    """The model's facing direction in its rest pose (world frame)."""
    min_travel: float = 0.1
    """Centre travel (metres) needed to take the heading from the trajectory."""

    def __post_init__(self) -> None:
        if self.init not in ("centroid", "hypotheses"):
            raise ConfigError(f"tracker.init: expected 'centroid' or 'hypotheses', got {self.init!r}")
        if self.num_hypotheses < 1:
            raise ConfigError(f"tracker.num_hypotheses: expected >= 1, got {self.num_hypotheses}")


class TrackResult(NamedTuple):
    """Output of :meth:`Tracker.track` for T frames.

    Attributes:
        poses: (T, S, 4, 4) segment poses (chain-consistent when post-processing is on).
        soft_poses: (T, S, 4, 4) the soft-joint ICP solutions.
        joint_centers: (T, J, 3) midpoints of the two segments' joint predictions.
        joint_mismatch: (T, J) distance between those two predictions (metres).
        rms: (T,) residual RMS of the fit (metres; ``inf`` for a frame not fitted).
        valid: (T,) bool, the frame was fitted.
        iterations: (T,) long ICP iterations.
        warnings: one line per flagged frame.
    """

    poses: torch.Tensor
    soft_poses: torch.Tensor
    joint_centers: torch.Tensor
    joint_mismatch: torch.Tensor
    rms: torch.Tensor
    valid: torch.Tensor
    iterations: torch.Tensor
    warnings: list[str]


class Tracker:
    """Track a body model through a sequence of hulls (thin loop over :func:`solve_pose`).

    Args:
        points: (M, 3) rest model points.
        labels: (M,) long segment of each point.
        joints: (J, 3) rest joints.
        normals: (M, 3) rest model normals, optional.
        joint_weights: (J,) per-joint weights of G, optional.
        options: :class:`TrackerOptions`.
    """

    def __init__(
        self,
        points: torch.Tensor,
        labels: torch.Tensor,
        joints: torch.Tensor,
        normals: torch.Tensor | None = None,
        joint_weights: torch.Tensor | None = None,
        options: TrackerOptions | None = None,
    ) -> None:
        self.options = options or TrackerOptions()
        _check_model(points, labels, joints, normals, NUM_SEGMENTS)
        self.points, self.labels, self.joints = points, labels, joints
        self.normals, self.joint_weights = normals, joint_weights
        icp = self.options.icp
        if self.options.hard_joints:
            icp = replace(icp, w_G=self.options.hard_joint_weight)
        self.icp = icp

    def _solve(self, hull, lengths, normals, init, iterations, symmetric=None, **changes):
        opt = replace(self.icp, max_iterations=iterations, **changes)
        if symmetric is not None:
            opt = replace(opt, symmetric=symmetric)
        return solve_pose(
            self.points, self.labels, self.joints, hull, lengths, init,
            model_normals=self.normals, hull_normals=normals,
            joint_weights=self.joint_weights, options=opt,
        )

    def track(
        self,
        hull: torch.Tensor,
        lengths: torch.Tensor | None = None,
        hull_normals: torch.Tensor | None = None,
        centers: torch.Tensor | None = None,
    ) -> TrackResult:
        """Fit every frame of a sequence.

        Args:
            hull: (T, N, 3) padded hull points per frame.
            lengths: (T,) real points per frame; None means all N.
            hull_normals: (T, N, 3) hull normals, optional.
            centers: (T, 3) centre of volume per frame (the hull stage's); default the mean of
                the hull points.

        Returns:
            :class:`TrackResult`.
        """
        check_shape(hull, ["T", "N", "3"], "hull")
        o = self.options
        T = hull.shape[0]
        dev = hull.device
        dt = self.points.dtype
        S, J = NUM_SEGMENTS, self.joints.shape[0]
        mask = valid_mask(hull, lengths)
        counts = mask.sum(1)
        usable = counts >= o.min_points
        if centers is None:
            hz = torch.where(mask[..., None], hull, torch.zeros_like(hull))
            centers = hz.sum(1) / counts.clamp(min=1)[:, None].to(hull.dtype)
        else:
            check_shape(centers, ["T", "3"], "centers")
        centers = centers.to(dev, dt)
        usable = usable & torch.isfinite(centers).all(-1)
        model_center = self.points.mean(0).to(dev)
        fwd = torch.as_tensor(o.model_forward, dtype=dt)
        model_heading = math.atan2(float(fwd[1]), float(fwd[0]))

        rest = torch.eye(4, dtype=dt, device=dev).expand(S, 4, 4)
        soft = torch.empty(T, S, 4, 4, dtype=dt, device=dev)
        rms = torch.full((T,), math.inf, dtype=dt, device=dev)
        valid = torch.zeros(T, dtype=torch.bool, device=dev)
        iters = torch.zeros(T, dtype=torch.long, device=dev)
        warnings: list[str] = []
        prev = prev2 = None
        for f in range(T):
            L = None if lengths is None else lengths[f:f + 1]
            Hn = None if hull_normals is None else hull_normals[f:f + 1]
            if not bool(usable[f]):
                warnings.append(
                    f"frame {f}: {int(counts[f])} usable hull points (need {o.min_points}); "
                    + ("previous pose kept" if prev is not None else "rest pose kept")
                )
                soft[f] = prev if prev is not None else rest
                continue
            if prev is None:
                heading = None
                if o.init == "centroid":
                    heading = heading_from_trajectory(centers, usable, o.min_travel)
                    if heading is None:
                        warnings.append(f"frame {f}: centre moved < {o.min_travel} m, heading from {o.num_hypotheses} hypotheses")
                if heading is not None:
                    yaws = torch.tensor([heading - model_heading], dtype=dt, device=dev)
                else:
                    yaws = yaw_hypotheses(o.num_hypotheses, centers)
                K = yaws.shape[0]
                init = centroid_alignment(model_center, centers[f].expand(K, 3), yaws)
                hk = hull[f:f + 1].expand(K, -1, -1)
                lk = None if L is None else L.expand(K)
                nk = None if Hn is None else Hn.expand(K, -1, -1)
                if o.first_frame_coarse_iterations > 0:
                    # coarse stage from the rough alignment: nearly rigid joints, both matching
                    # directions, a wide distance gate and no normal test (a wide basin); the
                    # regular soft-joint solve then starts from it
                    coarse = self._solve(
                        hk, lk, nk, init, o.first_frame_coarse_iterations, True,
                        w_G=max(self.icp.w_G, o.first_frame_joint_weight),
                        max_distance=max(self.icp.max_distance if math.isfinite(self.icp.max_distance) else 0.0, 0.3),
                        max_normal_angle=None,
                    )
                    init = coarse.poses
                sol = self._solve(hk, lk, nk, init, o.first_frame_iterations,
                                  self.icp.symmetric or o.first_frame_symmetric)
                score = torch.where(sol.diverged, torch.full_like(sol.cost, math.inf), sol.cost)
                k = int(torch.argmin(score))
                sol = PoseSolution(*(x[k:k + 1] for x in sol))
            else:
                init = prev[None]
                if o.constant_velocity and prev2 is not None:
                    init = (prev @ torch.linalg.inv(prev2) @ prev)[None]
                sol = self._solve(hull[f:f + 1], L, Hn, init, self.icp.max_iterations)
            if bool(sol.diverged[0]) or not bool(torch.isfinite(sol.poses).all()):
                warnings.append(f"frame {f}: the fit diverged; previous pose kept")
                soft[f] = prev if prev is not None else sol.poses[0]
                prev2 = None
                continue
            soft[f] = sol.poses[0]
            rms[f] = sol.rms[0]
            iters[f] = sol.iterations[0]
            valid[f] = True
            prev2, prev = prev, soft[f].clone()
        chain, centres = consistent_chain(soft, self.points, self.labels, self.joints)
        a_p, a_c = joint_predictions(soft, self.joints)
        return TrackResult(
            poses=chain if o.postprocess else soft,
            soft_poses=soft,
            joint_centers=centres,
            joint_mismatch=(a_p - a_c).norm(dim=-1),
            rms=rms,
            valid=valid,
            iterations=iters,
            warnings=warnings,
        )


# --------------------------------------------------------------------------------------------
# A procedural articulated body (for tests, benchmarks and demos)
# --------------------------------------------------------------------------------------------


class ProceduralBody(NamedTuple):
    """A body model made of one ellipsoid per segment.

    Attributes:
        points: (M, 3) rest surface points (standing at the origin, facing +X, Z up).
        labels: (M,) long segment of each point.
        normals: (M, 3) outward unit normals.
        joints: (J, 3) rest joint locations.
    """

    points: torch.Tensor
    labels: torch.Tensor
    normals: torch.Tensor
    joints: torch.Tensor


# Rest joints of a 1.75 m subject in an A-pose (metres; x forward, y the subject's left, z up).
_REST_JOINTS = {
    "lumbar": (0.0, 0.0, 1.05),
    "neck": (0.0, 0.0, 1.45),
    "left_shoulder": (0.0, 0.18, 1.42),
    "left_elbow": (0.0, 0.38, 1.22),
    "left_wrist": (0.0, 0.56, 1.04),
    "right_shoulder": (0.0, -0.18, 1.42),
    "right_elbow": (0.0, -0.38, 1.22),
    "right_wrist": (0.0, -0.56, 1.04),
    "left_hip": (0.0, 0.09, 0.92),
    "left_knee": (0.0, 0.10, 0.50),
    "left_ankle": (0.0, 0.10, 0.09),
    "right_hip": (0.0, -0.09, 0.92),
    "right_knee": (0.0, -0.10, 0.50),
    "right_ankle": (0.0, -0.10, 0.09),
}
# Per segment: (start, end, (forward half-width, side half-width)); the ellipsoid spans start-end.
_SEGMENT_SHAPES = {
    "pelvis": ((0.0, 0.0, 0.86), (0.0, 0.0, 1.07), (0.11, 0.17)),
    "trunk": ((0.0, 0.0, 1.02), (0.0, 0.0, 1.47), (0.12, 0.19)),
    "head": ((0.0, 0.0, 1.45), (0.0, 0.0, 1.74), (0.10, 0.085)),
    "left_upper_arm": ("left_shoulder", "left_elbow", (0.06, 0.035)),
    "left_forearm": ("left_elbow", "left_wrist", (0.05, 0.025)),
    "left_hand": ("left_wrist", (0.0, 0.63, 0.97), (0.02, 0.045)),
    "right_upper_arm": ("right_shoulder", "right_elbow", (0.06, 0.035)),
    "right_forearm": ("right_elbow", "right_wrist", (0.05, 0.025)),
    "right_hand": ("right_wrist", (0.0, -0.63, 0.97), (0.02, 0.045)),
    "left_thigh": ("left_hip", "left_knee", (0.09, 0.06)),
    "left_shank": ("left_knee", "left_ankle", (0.065, 0.04)),
    "left_foot": ((-0.04, 0.10, 0.06), (0.20, 0.10, 0.02), (0.035, 0.05)),
    "right_thigh": ("right_hip", "right_knee", (0.09, 0.06)),
    "right_shank": ("right_knee", "right_ankle", (0.065, 0.04)),
    "right_foot": ((-0.04, -0.10, 0.06), (0.20, -0.10, 0.02), (0.035, 0.05)),
}


def procedural_body(
    num_points: int = 3000,
    seed: int = 0,
    scale: float = 1.0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> ProceduralBody:
    """A 15-segment ellipsoid body with plausible joints, for tests and benchmarks.

    Each segment is an ellipsoid whose long axis runs between its two ends and whose cross
    section is elliptical (no rotational symmetry about the long axis). Points are spread over
    the segments in proportion to their approximate areas; points inside another segment's
    ellipsoid are dropped, so the sample is close to the union's outer surface (M is slightly
    below ``num_points``).

    Args:
        num_points: points drawn before the hidden ones are dropped.
        seed: random seed (different seeds give different samples of the same surface).
        scale: uniform scale about the origin (the floor point under the pelvis).
        dtype, device: of the returned tensors.

    Returns:
        :class:`ProceduralBody`.
    """
    from torchmocap.names import JOINTS, SEGMENTS

    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    jts = torch.tensor([_REST_JOINTS[j] for j in JOINTS], dtype=f64)

    def pt(v):
        return torch.tensor(_REST_JOINTS[v] if isinstance(v, str) else v, dtype=f64)

    frames = []
    for s in SEGMENTS:
        a, b, (wf, ws) = _SEGMENT_SHAPES[s]
        a, b = pt(a), pt(b)
        axis = b - a
        half = 0.5 * float(axis.norm())
        u = axis / axis.norm()
        ref = torch.tensor([1.0, 0.0, 0.0], dtype=f64)
        if abs(float(u @ ref)) > 0.9:
            ref = torch.tensor([0.0, 0.0, 1.0], dtype=f64)
        fdir = ref - (ref @ u) * u
        fdir = fdir / fdir.norm()
        sdir = torch.linalg.cross(u, fdir)
        Rloc = torch.stack([fdir, sdir, u], 1)  # columns: forward, side, long axis
        semi = torch.tensor([wf, ws, half], dtype=f64)
        frames.append((0.5 * (a + b), Rloc, semi))
    areas = torch.tensor([float(4 * math.pi * ((sm[0] * sm[1]) ** 1.6 + (sm[0] * sm[2]) ** 1.6 + (sm[1] * sm[2]) ** 1.6) / 3) ** (1 / 1.6) for _, _, sm in frames])
    n_seg = torch.round(areas / areas.sum() * num_points).long().clamp(min=20)
    P, N, Lb = [], [], []
    for s, (c, Rl, sm) in enumerate(frames):
        v = torch.randn(int(n_seg[s]), 3, generator=gen, dtype=f64)
        v = v / v.norm(dim=1, keepdim=True)
        loc = v * sm
        nrm = loc / sm**2
        nrm = nrm / nrm.norm(dim=1, keepdim=True)
        P.append(loc @ Rl.T + c)
        N.append(nrm @ Rl.T)
        Lb.append(torch.full((loc.shape[0],), s, dtype=torch.long))
    P, N, Lb = torch.cat(P), torch.cat(N), torch.cat(Lb)
    keep = torch.ones(P.shape[0], dtype=torch.bool)
    for s, (c, Rl, sm) in enumerate(frames):
        inside = ((((P - c) @ Rl) / sm) ** 2).sum(1) < 0.98
        keep &= ~(inside & (Lb != s))
    P, N, Lb = P[keep] * scale, N[keep], Lb[keep]
    return ProceduralBody(
        points=P.to(device=device, dtype=dtype),
        labels=Lb.to(device),
        normals=N.to(device=device, dtype=dtype),
        joints=(jts * scale).to(device=device, dtype=dtype),
    )


def forward_kinematics(
    local_rotations: torch.Tensor,
    root_translation: torch.Tensor,
    joints: torch.Tensor,
    root_pivot: torch.Tensor | None = None,
) -> torch.Tensor:
    """Segment poses of an articulated chain whose segments turn about their rest joints.

    Every segment s rotates by ``local_rotations[:, s]`` about its joint with the parent
    (expressed in the parent's rest frame); the root turns about ``root_pivot`` and is then
    translated. Predictions of each joint by its two segments agree exactly.

    Args:
        local_rotations: (B, S, 3, 3) rotation of each segment relative to its parent.
        root_translation: (B, 3) translation of the root after its rotation.
        joints: (J, 3) rest joints, ordered as ``names.JOINTS``.
        root_pivot: (3,) point the root turns about; default the first joint (lumbar).

    Returns:
        (B, S, 4, 4) world-from-rest poses.
    """
    from torchmocap.names import SEGMENT_JOINT

    check_shape(local_rotations, ["B", "S", "3", "3"], "local_rotations")
    B, S = local_rotations.shape[:2]
    dt, dev = local_rotations.dtype, local_rotations.device
    joints = joints.to(dev, dt)
    piv = joints[0] if root_pivot is None else root_pivot.to(dev, dt)
    eye = torch.eye(4, dtype=dt, device=dev)
    poses: list[torch.Tensor] = [None] * S  # type: ignore[list-item]
    for s in range(S):
        R = local_rotations[:, s]
        q = piv if SEGMENT_PARENT[s] < 0 else joints[SEGMENT_JOINT[s]]
        loc = eye.expand(B, 4, 4).clone()
        loc[:, :3, :3] = R
        loc[:, :3, 3] = q - R @ q
        if SEGMENT_PARENT[s] < 0:
            loc[:, :3, 3] += root_translation.to(dt)
            poses[s] = loc
        else:
            poses[s] = poses[SEGMENT_PARENT[s]] @ loc
    return torch.stack(poses, 1)


# --------------------------------------------------------------------------------------------
# Functional joint centres
# --------------------------------------------------------------------------------------------


def functional_joints(
    poses: torch.Tensor,
    joints: torch.Tensor,
    valid: torch.Tensor | None = None,
    prior_weight: float = 0.3,
    pairs: Sequence[Sequence[int]] | torch.Tensor | None = None,
) -> torch.Tensor:
    """Joint centres that best explain a tracked sequence (symmetrical centre of rotation, SCoRE).

    For each joint, the points ``c_p`` (in the proximal segment's rest coordinates) and ``c_d``
    (in the distal's) minimise ``Σ_t |T_p(t) c_p − T_d(t) c_d|²`` over the valid frames, plus
    ``prior_weight² · T · (|c_p − q|² + |c_d − q|²)`` towards the model's joint ``q``, which fixes
    the directions the motion does not determine (the axis of a hinge, a joint that hardly
    moves). The new joint is their midpoint. With soft joints the tracked segments follow the
    data, so their relative motion reveals where the subject's joints really are (Ehrig et al.,
    J. Biomech. 2006), a kinematic chain that no repository model has exactly.

    Args:
        poses: (T, S, 4, 4) tracked world-from-rest segment poses (the soft ones).
        joints: (J, 3) the model's rest joints q.
        valid: (T,) bool frames to use (default all).
        prior_weight: the regularisation weight above (dimensionless).
        pairs: (J, 2) proximal/distal segments (default ``names.JOINT_PAIRS``).

    Returns:
        (J, 3) refined rest joints, in the dtype of ``joints``.
    """
    check_shape(poses, ["T", "S", "4", "4"], "poses")
    pr = _pairs_tensor(pairs, poses.device)
    P = poses.to(torch.float64)
    if valid is not None:
        P = P[valid.to(P.device)]
    T = P.shape[0]
    q = joints.to(torch.float64)
    if T < 2:
        return joints.clone()
    Rp, tp = P[:, pr[:, 0], :3, :3], P[:, pr[:, 0], :3, 3]  # (T, J, 3, 3), (T, J, 3)
    Rd, td = P[:, pr[:, 1], :3, :3], P[:, pr[:, 1], :3, 3]
    A = torch.cat([Rp, -Rd], -1).permute(1, 0, 2, 3).reshape(pr.shape[0], 3 * T, 6)  # (J, 3T, 6)
    b = (td - tp).permute(1, 0, 2).reshape(pr.shape[0], 3 * T)
    lam2 = prior_weight ** 2 * T
    eye6 = torch.eye(6, dtype=torch.float64, device=P.device)
    AtA = A.transpose(1, 2) @ A + lam2 * eye6
    Atb = (A.transpose(1, 2) @ b.unsqueeze(-1)).squeeze(-1) + lam2 * torch.cat([q, q], -1)
    c = torch.linalg.solve(AtA, Atb)  # (J, 6)
    out = 0.5 * (c[:, :3] + c[:, 3:])
    return out.to(joints.dtype)
