"""Articulated ICP with soft-joint constraints (paper, section 3.4), batched Gauss–Newton.

Each of the S = 15 segments carries one rigid transform, its pose ``T_s`` (world-from-rest,
(4, 4)). A model point ``x_i`` of segment ``l[i]`` is placed at ``R_l x_i + t_l``. The fit
minimises, per sample,

    F = w_H * sum_i w_i ||R_l[i] x_i + t_l[i] - z_c(i)||^2
        + sum_j w_G * w_G[j] ||R_p q_j + t_p - R_c q_j - t_c||^2,

where ``z_c(i)`` is the hull point matched to ``x_i`` (:mod:`torchmocap.track.correspond`),
``q_j`` the rest location of joint j, and (p, c) its proximal and distal segments
(:data:`torchmocap.names.JOINT_PAIRS`).

Three optional terms go beyond the paper, each for what a visual hull leaves open:

- anchors (``solve_pose(anchors=, anchor_weights=)``): ``sum_j a_j (||R_p q_j + t_p - y_j||^2
  + ||R_c q_j + t_c - y_j||^2)`` pulls both predictions of joint j towards an observed position
  ``y_j``, e.g. triangulated 2D landmarks (:mod:`torchmocap.track.init_pose`);
- an orientation prior (``prior_poses=, prior_weight=``) towards predicted poses, which holds
  the twist of limbs between frames;
- soft hinges (``hinges=``, :mod:`torchmocap.track.priors`), which keep a knee turning about its
  flexion axis.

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
from the three nearest hull points, ``ICPOptions.cache_nn``); late iterations re-query about
3 % of the points.

Inside :func:`solve_pose` everything that stays fixed during a solve (index tensors, the
feature-to-block map, the joint Jacobian layout) is built once (``_Model``), and all posed
quantities (points, their offsets from the segment centroids, centroids, joint predictions,
lever arms, normals) come from one matrix product per evaluated pose; the posed points of an
accepted step are reused by the next iteration.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Sequence

import roma
import torch

from torchmocap.track.correspond import (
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
    "anchor_terms",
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
    "procedural_ellipsoids",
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
    the refined lookup stays close to exact at 2 cm, see :mod:`torchmocap.track.correspond`)."""
    max_distance: float = math.inf
    """Pairs farther apart than this (metres) are rejected."""
    max_normal_angle: float | None = None
    """Pairs whose normals differ by more than this angle (radians) are rejected; None: off."""
    symmetric: bool = False
    """Also match each hull point to its nearest model point."""
    damping: float = 1e-4
    """Initial Levenberg–Marquardt damping factor (relative to the diagonal)."""
    hull_pair_weight: float = 1.0
    """With ``symmetric``: weight of each hull -> model pair (e.g. the stride of a thinned hull,
    so that the pairs pull as hard as the whole hull's)."""
    max_trials: int = 8
    """Damping increases tried per iteration before the step is given up."""
    xtol: float = 1e-6
    """Converged when the largest step component (rad or m) falls below this."""
    ftol: float = 1e-10
    """... or when the relative decrease of F falls below this."""
    ray_weight: float = 1.0
    """With ``rays`` given to :func:`solve_pose`: weight of each contour-ray pair
    (:func:`torchmocap.contours.ray_correspondences`), in units of one point pair."""
    ray_min_cos: float = 0.5
    """A ray's model point must have its normal within ``acos`` of this of the ray's outward
    direction."""
    cache_nn: bool = True
    """Re-query a model point's neighbour only when it may have changed: with exact backends
    (kdtree, brute) the three nearest hull points are kept; the nearer of the first two
    provably stays the nearest while it is nearer than the third one's distance less the
    distance moved. Same results, fewer queries."""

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
    p = points.to(poses.dtype)
    A = poses[..., :3, :].index_select(1, labels)  # (B, M, 3, 4): [R | t] of each point's segment
    # column by column (elementwise): much faster than a batched product of 3 x 3 matrices
    return A[..., 0] * p[:, 0:1] + A[..., 1] * p[:, 1:2] + A[..., 2] * p[:, 2:3] + A[..., 3]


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


def _rotvec_to_rotmat(rv: torch.Tensor, epsilon: float = 1e-6) -> torch.Tensor:
    """:func:`roma.rotvec_to_rotmat` (Rodrigues; first order below ``epsilon``) in fewer ops,
    with the same arithmetic (bit-identical)."""
    theta = torch.linalg.vector_norm(rv, dim=-1, keepdim=True)  # (..., 1)
    k = rv / theta.clamp(min=epsilon)
    s, omc = torch.sin(theta), 1 - torch.cos(theta)
    kkc = (k[..., :, None] * k[..., None, :]) * omc[..., None]  # (..., 3, 3)
    dg = kkc.diagonal(dim1=-2, dim2=-1)  # (xxc, yyc, zzc)
    a, b = _DIAG_AB.to(rv.device).unbind(0)
    diag = (1 - dg.index_select(-1, a)) - dg.index_select(-1, b)  # 1 - yyc - zzc, 1 - xxc - zzc, 1 - xxc - yyc
    R = kkc + _skew(k * s)
    R.diagonal(dim1=-2, dim2=-1).copy_(diag)
    small = theta[..., None] < epsilon
    if bool(small.any()):
        first = _skew(rv) + torch.eye(3, dtype=rv.dtype, device=rv.device)
        R = torch.where(small, first, R)
    return R


_DIAG_AB = torch.tensor([[1, 0, 0], [2, 2, 1]])
_SKEW_IDX = torch.tensor([6, 5, 1, 2, 6, 3, 4, 0, 6])  # into (x, y, z, -x, -y, -z, 0)


def apply_increment(poses: torch.Tensor, delta: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """Compose a left-multiplied increment rotating about ``centers``.

    Args:
        poses: (B, S, 4, 4) current poses.
        delta: (B, S, 6) increments (rotation vector, translation).
        centers: (B, S, 3) rotation centres (world).

    Returns:
        (B, S, 4, 4) ``[E, c - E c + dt] @ poses`` with ``E = exp(dr)``.
    """
    dt = poses.dtype
    E = _rotvec_to_rotmat(delta[..., :3].to(dt))
    c = centers.to(dt)
    top = E @ torch.cat([poses[..., :3, :], c[..., None]], -1)  # [E R | E t | E c]
    inc_t = (c - top[..., 4]) + delta[..., 3:].to(dt)
    t = top[..., 3] + inc_t
    bottom = torch.zeros(4, dtype=dt, device=poses.device)
    bottom[3] = 1
    return torch.cat([torch.cat([top[..., :3], t[..., None]], -1), bottom.expand(*poses.shape[:-2], 1, 4)], -2)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) cross-product matrices of v (..., 3)."""
    vv = torch.cat([v, -v, torch.zeros_like(v[..., :1])], -1)
    return vv.index_select(-1, _SKEW_IDX.to(v.device)).reshape(*v.shape[:-1], 3, 3)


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


@functools.lru_cache(maxsize=None)
def _constants():
    """Fixed tensors of :func:`_normal_eq` (CPU, float64): feature indices fi, fk (22,), the map
    L (43, 22) of per-segment feature sums to (6 x 6 block, gradient, cost), and the map of a
    lever arm u to ``[-skew(u), I]``: Ku (3, 18) and Ki (18,). Ordinary tensors even when first
    called in inference mode (they are cached)."""
    with torch.inference_mode(False):
        return _build_constants()


def _build_constants():
    f64 = torch.float64
    # Pair features (rows of X = [1, d, e]): products X[fi] * (w X)[fk]
    pairs_f = [(0, 0)] + [(0, 1 + k) for k in range(3)] + [(0, 4 + k) for k in range(3)]
    pairs_f += [(1 + i, 1 + k) for i in range(3) for k in range(i, 3)]  # d d^T (upper)
    cr = [(1, 2), (2, 1), (2, 0), (0, 2), (0, 1), (1, 0)]  # (d x e)_x = dy ez - dz ey, ...
    pairs_f += [(1 + a, 4 + b) for a, b in cr]
    pairs_f += [(4 + k, 4 + k) for k in range(3)]
    col = {p: n for n, p in enumerate(pairs_f)}
    fi = torch.tensor([a for a, _ in pairs_f])
    fk = torch.tensor([b for _, b in pairs_f])

    def dd(i, k):
        return col[(1 + min(i, k), 1 + max(i, k))]

    skew = ((0, 1, 2, -1), (0, 2, 1, 1), (1, 0, 2, 1), (1, 2, 0, -1), (2, 0, 1, -1), (2, 1, 0, 1))  # skew(v)[i, k] = sgn v[.]
    L = torch.zeros(43, len(pairs_f), dtype=f64)
    Hv = L[:36].view(6, 6, -1)
    for i in range(3):
        for k in range(3):
            if i == k:  # Hrr = tr(Sdd) I - Sdd
                for n in range(3):
                    if n != i:
                        Hv[i, i, dd(n, n)] += 1
            else:
                Hv[i, k, dd(i, k)] -= 1
        Hv[3 + i, 3 + i, 0] = 1  # Htt = W I
    for (i, k, v, sgn) in skew:
        Hv[i, 3 + k, 1 + v] = sgn  # Hrt = skew(Sd)
        Hv[3 + k, i, 1 + v] = sgn  # its transpose
    for k in range(3):
        L[36 + k, col[(1 + cr[2 * k][0], 4 + cr[2 * k][1])]] = 1  # d x e
        L[36 + k, col[(1 + cr[2 * k + 1][0], 4 + cr[2 * k + 1][1])]] = -1
        L[39 + k, col[(0, 4 + k)]] = 1  # e
        L[42, col[(4 + k, 4 + k)]] = 1  # e.e
    K = torch.zeros(3, 3, 6, dtype=f64)
    for (i, k, v, sgn) in skew:
        K[v, i, k] = -sgn
    Ki = torch.cat([torch.zeros(3, 3, dtype=f64), torch.eye(3, dtype=f64)], 1).reshape(18)
    return fi, fk, L, K.reshape(3, 18), Ki


class _Model:
    """What stays fixed during one solve: the model, the joint pairs and index / selection tensors.

    Every posed quantity of the solver is ``[R_s | t_s] (v, h)`` for a rest vector ``v`` of one
    segment s (``h = 1`` for a point, 0 for a direction): posed points, their offsets from the
    posed centroids ``R (x - c)``, the centroids, the joint predictions and their lever arms,
    optionally the normals. :meth:`pose` evaluates them all with one (3, 4S) x (4S, C) product.

    Args:
        points: (M, 3) rest points (float64).
        labels: (M,) segment of each point.
        joints: (J, 3) rest joints.
        pairs: (J, 2) joint segment pairs.
        jw: (J,) effective joint weights (float64).
        centroids: (S, 3) rest centroids.
        S: number of segments.
        normals: (M, 3) rest model normals (float64), optional.
        hinges: soft hinges ``(pairs (K, 2), axes (K, 3), weights (K,))`` (float64), optional:
            both segments' images of each axis are posed with the rest (directions, ``h = 0``).
        limits: joint limits ``(pairs (L, 2), proximal axes (L, 3), distal axes (L, 3), bounds
            (L,), weights (L,))`` (float64), optional: the axes are posed as directions.
        blend: skinned points ``(second segments (M,) long, weights (M,) float64)``, optional:
            point m is posed as ``(1 - w_m) T_{labels[m]} x_m + w_m T_{second[m]} x_m`` (linear
            blend skinning over two segments), and so is its normal; ``w_m = 0`` is a rigid point.
            The offsets ``R_b (x - c_b)`` of the second segment are posed as well (the Jacobian).
    """

    def __init__(self, points, labels, joints, pairs, jw, centroids, S, normals=None, hinges=None, limits=None,
                 blend=None):
        f64 = torch.float64
        dev = points.device
        M = self.M = points.shape[0]
        self.labels, self.S = labels, S
        self.pairs, self.jw = pairs, jw
        c = centroids.to(f64)
        J = self.J = pairs.shape[0]
        self.pc = torch.cat([pairs[:, 0], pairs[:, 1]])  # (2J,) proximal then distal segments
        q2 = torch.cat([joints, joints]).to(f64)  # (2J, 3)
        sr = torch.arange(S, device=dev)
        parts = [  # (rest vectors, homogeneous coordinate, segments)
            (points, 1.0, labels),
            (points - c.index_select(0, labels), 0.0, labels),
            (c, 1.0, sr),
            (q2, 1.0, self.pc),
            (q2 - c.index_select(0, self.pc), 0.0, self.pc),
        ]
        if normals is not None:
            parts.append((normals, 0.0, labels))
        self.K = 0
        if hinges is not None:
            h_pairs, h_axes, h_w = hinges
            self.K = h_pairs.shape[0]
            self.hpc = torch.cat([h_pairs[:, 0], h_pairs[:, 1]])  # (2K,)
            parts.append((torch.cat([h_axes, h_axes]).to(f64), 0.0, self.hpc))
            kr = torch.arange(self.K, device=dev)
            self.hrow = torch.cat([kr * S + h_pairs[:, 0], kr * S + h_pairs[:, 1]])
            self.hsign = torch.cat([torch.ones(self.K, dtype=f64, device=dev),
                                    -torch.ones(self.K, dtype=f64, device=dev)])[:, None]
            self.hw = h_w.to(f64).repeat_interleave(3)  # (3K,)
        self.NL = 0
        if limits is not None:
            l_pairs, l_vp, l_vd, l_b, l_w = limits
            self.NL = l_pairs.shape[0]
            self.lpairs, self.lb, self.lw = l_pairs, l_b.to(f64), l_w.to(f64)
            parts.append((torch.cat([l_vp, l_vd]).to(f64), 0.0, torch.cat([l_pairs[:, 0], l_pairs[:, 1]])))
        self.blend = blend is not None
        if self.blend:
            b_seg, b_w = blend[0].to(dev).long(), blend[1].to(dev, f64)
            parts.append((points - c.index_select(0, b_seg), 0.0, b_seg))  # the second offsets
        C = sum(v.shape[0] for v, _, _ in parts)
        vh = torch.cat([torch.cat([v, torch.full_like(v[:, :1], h)], 1) for v, h, _ in parts])  # (C, 4)
        seg = torch.cat([s for _, _, s in parts])
        G = torch.zeros(S, 4, C, dtype=f64, device=dev)
        G[seg, :, torch.arange(C, device=dev)] = vh
        if self.blend:
            # the posed points (and normals) blend their two segments' transforms: the columns of
            # the first segment are scaled by 1 - w, the second segment's rows get w
            cols = [torch.arange(M, device=dev)]
            if normals is not None:
                cols.append(sum(v.shape[0] for v, _, _ in parts[:5]) + torch.arange(M, device=dev))
            for col in cols:
                G[labels, :, col] *= (1.0 - b_w)[:, None]
                G.index_put_((b_seg[:, None].expand(-1, 4), torch.arange(4, device=dev)[None].expand(M, -1),
                              col[:, None].expand(-1, 4)), vh[col] * b_w[:, None], accumulate=True)
            self.a_w, self.b_w = 1.0 - b_w, b_w
            # pairs of segments that share points: one group per (first, second), K = rigid points
            mixed = b_w > 0
            key = torch.where(mixed, labels * S + b_seg, torch.full_like(labels, S * S))
            uk, gid = torch.unique(key, return_inverse=True)
            real = uk < S * S
            self.b_groups = int(real.sum())
            self.b_gid = gid  # (M,) group of each point; b_groups for the rigid ones
            ka, kb = uk[real] // S, uk[real] % S
            eyeS = torch.eye(S, dtype=f64, device=dev)
            self.b_Ea, self.b_Eb = eyeS[ka], eyeS[kb]  # (K, S) one-hot
            # group -> second segment, the rigid group's row zero (its w = 0 adds nothing)
            self.b_Gb = torch.cat([self.b_Eb, torch.zeros(1, S, dtype=f64, device=dev)])  # (K + 1, S)
        self.G = G.view(4 * S, C)
        o = [0]
        for v, _, _ in parts:
            o.append(o[-1] + v.shape[0])
        self.s_posed, self.s_d, self.s_cen, self.s_pred, self.s_u = (slice(o[i], o[i + 1]) for i in range(5))
        self.s_normals = slice(o[5], o[6]) if normals is not None else None
        k = 5 + (normals is not None)
        self.s_hinge = slice(o[k], o[k + 1]) if hinges is not None else None
        k += hinges is not None
        self.s_limit = slice(o[k], o[k + 1]) if limits is not None else None
        k += limits is not None
        self.s_d2 = slice(o[k], o[k + 1]) if self.blend else None
        self.onehotT = torch.zeros(M, S, dtype=f64, device=dev).scatter_(1, labels[:, None], 1.0)
        self.ones = torch.ones(1, 1, M, dtype=f64, device=dev)
        fi, fk, L, Ku, Ki = _constants()
        self.fi, self.fk, self.L = fi.to(dev), fk.to(dev), L.to(dev)
        self.Ku, self.Ki = Ku.to(dev), Ki.to(dev)
        self.eyeS = torch.eye(S, dtype=f64, device=dev)[:, None, :, None]  # (S, 1, S, 1)
        jr = torch.arange(J, device=dev)
        # rows of the dense (J * S) x 18 joint Jacobian table touched by each of the 2J predictions
        self.jrow = torch.cat([jr * S + pairs[:, 0], jr * S + pairs[:, 1]])
        self.arow = torch.arange(2 * J, device=dev) * S + self.pc  # anchors: one row block per prediction
        self.sign = torch.cat([torch.ones(J, dtype=f64, device=dev), -torch.ones(J, dtype=f64, device=dev)])[:, None]
        self.wrow = jw.repeat_interleave(3)  # (3J,)

    def pose(self, poses: torch.Tensor) -> torch.Tensor:
        """(B, 3, C) all posed vectors at ``poses`` (B, S, 4, 4) float64 (see the class)."""
        B, S = poses.shape[:2]
        A = poses[..., :3, :].permute(0, 2, 1, 3).reshape(B, 3, 4 * S)
        return A @ self.G

    def centers(self, Y):
        return Y[:, :, self.s_cen].transpose(1, 2)

    def predictions(self, Y):
        return Y[:, :, self.s_pred].transpose(1, 2)

    def joint_jacobian(self, u: torch.Tensor, rows: torch.Tensor, sign: torch.Tensor | None,
                       translation: bool = True) -> torch.Tensor:
        """Dense Jacobian of 2K posed vectors with lever arms ``u`` (B, 2K, 3), proximal then distal.

        With ``sign`` (2K, 1): the K differences ``proximal - distal`` (joint residuals, hinge
        residuals), (B, 3K, 6S); without: one residual per vector (anchors), (B, 6K, 6S).
        ``translation=False`` for directions (hinge axes), which the translations do not move.
        """
        B, K = u.shape[:2]
        blk = u @ self.Ku  # (B, K, 18): [-skew(u), 0]
        if translation:
            blk = blk + self.Ki  # [-skew(u), I]
        if sign is not None:
            blk = blk * sign
        n = (K if sign is None else K // 2) * self.S  # table rows: S per residual block
        Jd = torch.zeros(B, n, 18, dtype=u.dtype, device=u.device).index_copy_(1, rows, blk)
        return Jd.reshape(B, n // self.S, self.S, 3, 6).transpose(2, 3).reshape(B, 3 * (n // self.S), 6 * self.S)


def _pair_rows(m: _Model, Y, src, in_order):
    """Posed points y (B, 3, P) and offsets d (B, 3, P) of the pairs' model points."""
    if in_order:
        return Y[:, :, m.s_posed], Y[:, :, m.s_d]
    idx = src[:, None, :].expand(-1, 3, -1)
    return torch.gather(Y[:, :, m.s_posed], 2, idx), torch.gather(Y[:, :, m.s_d], 2, idx)


def _normal_eq(m: _Model, Y, corr: Correspondences, tgt_t, w_H: float, in_order: bool):
    """:func:`normal_equations` from precomputed parts (all float64).

    Args:
        m: the solve's :class:`_Model`.
        Y: (B, 3, C) :meth:`_Model.pose` at the current poses.
        corr: correspondences (weight float64).
        tgt_t: (B, 3, P) their targets, transposed (float64).
        w_H: point weight.
        in_order: the pairs are the model points in order (``corr.src`` is ``arange(M)``).
    """
    B, S = Y.shape[0], m.S
    f64 = torch.float64
    y, d = _pair_rows(m, Y, corr.src, in_order)
    P = y.shape[2]
    if in_order:
        ones, OHt = m.ones.expand(B, 1, P), m.onehotT
    else:
        seg = m.labels.index_select(0, corr.src.reshape(-1)).reshape(B, P, 1)
        ones = torch.ones(B, 1, P, dtype=f64, device=Y.device)
        OHt = torch.zeros(B, P, S, dtype=f64, device=Y.device).scatter_(2, seg, 1.0)
    e = y - tgt_t
    pw = corr.weight if w_H == 1 else w_H * corr.weight  # (B, P)
    if m.blend:
        src = corr.src
        wa = m.a_w.index_select(0, src.reshape(-1)).reshape(B, 1, P)
        ones, d0, d = wa, d, d * wa  # the first segment's Jacobian is (1 - w) [-skew(d), I]
    X = torch.cat([ones, d, e], 1)  # (B, 7, P): 1, d, e
    Xw = X * pw[:, None, :]
    F = X.index_select(1, m.fi) * Xw.index_select(1, m.fk)  # (B, 22, P)
    out = m.L @ (F @ OHt)  # (B, 43, S)
    JtJ = (out[:, :36].transpose(1, 2).reshape(B, S, 6, 1, 6) * m.eyeS).reshape(B, 6 * S, 6 * S)
    g = out[:, 36:42].transpose(1, 2).reshape(B, 6 * S)
    cost = out[:, 42].sum(-1)
    if m.blend:
        H2, g2 = _blend_eq(m, Y, corr.src, e, pw, wa, d0)
        JtJ, g = JtJ + H2, g + g2
    J = m.J
    if J:
        pred = m.predictions(Y)
        Jd = m.joint_jacobian(Y[:, :, m.s_u].transpose(1, 2), m.jrow, m.sign)  # (B, 3J, 6S)
        r = (pred[:, :J] - pred[:, J:]).reshape(B, 3 * J, 1)
        JdW = (Jd * m.wrow[:, None]).transpose(1, 2)
        JtJ = torch.baddbmm(JtJ, JdW, Jd)
        g = torch.baddbmm(g[..., None], JdW, r)[..., 0]
        cost = cost + (m.wrow * r[..., 0] * r[..., 0]).sum(-1)
    return JtJ, g, cost


def _blend_eq(m: _Model, Y, src, e, pw, wa, da):
    """What the skinned points (:class:`_Model` ``blend``) add to :func:`_normal_eq`: the second
    segment's diagonal blocks and gradient, and the blocks that couple the two segments.

    A point posed ``(1 - w) y_a + w y_b`` has the Jacobian ``(1 - w) J_a`` and ``w J_b`` with
    ``J_s = [-skew(d_s), I]`` (d_s: its offset from segment s's posed centroid), so it adds
    ``w² J_b^T J_b`` and ``w J_b^T e`` to segment b and ``(1 - w) w J_a^T J_b`` to the (a, b) block.

    Args:
        src: (B, P) model point of each pair; e: (B, 3, P) residuals; pw: (B, P) pair weights;
        wa: (B, 1, P) the first segment's weight 1 - w; da: (B, 3, P) the first segment's offsets.

    Returns:
        JtJ (B, 6S, 6S) and gradient (B, 6S) contributions.
    """
    B, S, P = e.shape[0], m.S, e.shape[2]
    f64 = e.dtype
    flat = src.reshape(-1)
    K = m.b_groups
    wb = m.b_w.index_select(0, flat).reshape(B, 1, P)
    idx = src[:, None, :].expand(-1, 3, -1)
    db = torch.gather(Y[:, :, m.s_d2], 2, idx)  # (B, 3, P)
    Xb = torch.cat([wb, db * wb, e], 1)
    F = Xb.index_select(1, m.fi) * (Xb * pw[:, None, :]).index_select(1, m.fk)  # (B, 22, P)
    w = pw[:, None, :] * wa * wb  # (B, 1, P): (1 - w) w
    wda = w * da
    feats = torch.cat([F, w, wda, w * db, (wda[:, :, None, :] * db[:, None, :, :]).reshape(B, 9, P)], 1)
    # one pass over the pairs: sums per (first, second) group; the second segment's sums follow
    gid = m.b_gid.index_select(0, flat).reshape(B, P, 1)
    OHg = torch.zeros(B, P, K + 1, dtype=f64, device=e.device).scatter_(2, gid, 1.0)
    sums = feats @ OHg  # (B, 22 + 16, K + 1)
    out = m.L @ (sums[:, :22] @ m.b_Gb)
    H = (out[:, :36].transpose(1, 2).reshape(B, S, 6, 1, 6) * m.eyeS).reshape(B, 6 * S, 6 * S)
    g = out[:, 36:42].transpose(1, 2).reshape(B, 6 * S)
    if K:
        sums = sums[:, 22:, :K].transpose(1, 2)  # (B, K, 16)
        sw, sa, sb = sums[..., 0], sums[..., 1:4], sums[..., 4:7]
        sab = sums[..., 7:16].reshape(B, K, 3, 3)  # sum w d_a d_b^T
        eye3 = torch.eye(3, dtype=f64, device=e.device)
        blk = torch.zeros(B, K, 6, 6, dtype=f64, device=e.device)
        tr = sab.diagonal(dim1=-2, dim2=-1).sum(-1)
        blk[..., :3, :3] = tr[..., None, None] * eye3 - sab.transpose(-1, -2)  # sum w ((d_a.d_b) I - d_b d_a^T)
        blk[..., :3, 3:] = _skew(sa)
        blk[..., 3:, :3] = -_skew(sb)
        blk[..., 3:, 3:] = sw[..., None, None] * eye3
        Cr = torch.einsum("ka,bkij,kc->baicj", m.b_Ea, blk, m.b_Eb).reshape(B, 6 * S, 6 * S)
        H = H + Cr + Cr.transpose(1, 2)
    return H, g


def _anchor_eq(m: _Model, Y, anchors, anchor_weights):
    """:func:`anchor_terms` from precomputed parts (float64)."""
    B = Y.shape[0]
    J = m.J
    pred = m.predictions(Y)
    Ja = m.joint_jacobian(Y[:, :, m.s_u].transpose(1, 2), m.arow, None)  # (B, 6J, 6S)
    r = (pred - torch.cat([anchors, anchors], 1)).reshape(B, 6 * J, 1)
    w = torch.cat([anchor_weights, anchor_weights], 1).repeat_interleave(3, dim=1)  # (B, 6J)
    JaW = (Ja * w[..., None]).transpose(1, 2)
    return JaW @ Ja, (JaW @ r)[..., 0], (w * r[..., 0] * r[..., 0]).sum(-1)


def _hinge_eq(m: _Model, Y):
    """The soft hinges' ``J^T J``, ``J^T r`` and cost from precomputed parts (float64)."""
    B, K = Y.shape[0], m.K
    u = Y[:, :, m.s_hinge].transpose(1, 2)  # (B, 2K, 3)
    r = (u[:, :K] - u[:, K:]).reshape(B, 3 * K, 1)
    Jh = m.joint_jacobian(u, m.hrow, m.hsign, translation=False)  # (B, 3K, 6S)
    JhW = (Jh * m.hw[:, None]).transpose(1, 2)
    return JhW @ Jh, (JhW @ r)[..., 0], (m.hw * r[..., 0] * r[..., 0]).sum(-1)


def _hinge_cost(m: _Model, Y):
    """The soft hinges' cost (B,) at the posed vectors ``Y``."""
    u = Y[:, :, m.s_hinge]
    r = u[:, :, :m.K] - u[:, :, m.K:]  # (B, 3, K)
    return (m.hw.view(m.K, 3).T * r * r).sum((1, 2))


def _limit_parts(m: _Model, Y):
    """Posed limit axes ``u_p``, ``u_d`` (B, L, 3) and the residuals ``max(0, b - u_p . u_d)`` (B, L)."""
    u = Y[:, :, m.s_limit].transpose(1, 2)
    up, ud = u[:, :m.NL], u[:, m.NL:]
    return up, ud, (m.lb - (up * ud).sum(-1)).clamp(min=0)


def _limit_eq(m: _Model, Y):
    """The joint limits' ``J^T J``, ``J^T r`` and cost (float64). With the increments of
    :func:`apply_increment`, ``d(u_p . u_d) = dr_p . (u_p x u_d) + dr_d . (u_d x u_p)``."""
    B, L, S = Y.shape[0], m.NL, m.S
    up, ud, r = _limit_parts(m, Y)
    x = torch.linalg.cross(up, ud) * (r > 0).to(r.dtype)[..., None]  # (B, L, 3); 0 where inactive
    Jl = torch.zeros(B, L, S, 6, dtype=r.dtype, device=r.device)
    rows = torch.arange(L, device=r.device)
    Jl[:, rows, m.lpairs[:, 0], :3] = -x
    Jl[:, rows, m.lpairs[:, 1], :3] = x
    Jl = Jl.reshape(B, L, 6 * S)
    JlW = (Jl * m.lw[:, None]).transpose(1, 2)
    return JlW @ Jl, (JlW @ r[..., None])[..., 0], (m.lw * r * r).sum(-1)


def _limit_cost(m: _Model, Y):
    """The joint limits' cost (B,) at the posed vectors ``Y``."""
    r = _limit_parts(m, Y)[2]
    return (m.lw * r * r).sum(-1)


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
    blend: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss–Newton system ``J^T J``, gradient ``J^T r`` and cost ``r^T r``, block-assembled.

    Equal to ``jacobian(...)`` / ``residuals(0, ...)`` products but without the dense Jacobian:
    each pair adds to one 6 x 6 diagonal block via per-segment sums, each joint to two diagonal
    and two off-diagonal blocks. Everything is accumulated in float64.

    Args: as :func:`jacobian`, plus ``posed`` (B, M, 3), the posed model points if already
        computed, and ``blend`` (skinned points, as :func:`solve_pose`).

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
    m = _Model(points.to(f64), labels, joints, pairs, jw, centroids, S, blend=blend)
    Y = m.pose(P64)
    if posed is not None:
        Y = Y.clone()
        Y[:, :, m.s_posed] = posed.to(f64).transpose(1, 2)
    P = corr.src.shape[1]
    in_order = P == m.M and torch.equal(corr.src, torch.arange(P, device=dev).expand(B, P))
    c = Correspondences(corr.src, corr.tgt.to(f64), corr.weight.to(f64), corr.dist)
    return _normal_eq(m, Y, c, c.tgt.transpose(1, 2), w_H, in_order)


def anchor_terms(
    poses: torch.Tensor,
    joints: torch.Tensor,
    pairs: torch.Tensor,
    centroids: torch.Tensor,
    anchors: torch.Tensor,
    anchor_weights: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss–Newton contributions of the anchor term (observed joint positions).

    ``A = sum_j a_j (||R_p q_j + t_p - y_j||^2 + ||R_c q_j + t_c - y_j||^2)``: both segments'
    predictions of joint j are pulled towards an observed position ``y_j`` (e.g. triangulated
    2D landmarks), with weight ``a_j`` (0: no observation). In the parameterisation of
    :func:`apply_increment`.

    Args:
        poses: (B, S, 4, 4) current poses.
        joints: (J, 3) rest joints q.
        pairs: (J, 2) (proximal, distal) segments.
        centroids: (S, 3) rest centroids.
        anchors: (B, J, 3) observed joint positions y.
        anchor_weights: (B, J) weights a (>= 0).

    Returns:
        JtJ (B, 6S, 6S), Jtr (B, 6S) and cost (B,), float64.
    """
    S = poses.shape[1]
    f64 = torch.float64
    dev = poses.device
    none = torch.zeros(0, 3, dtype=f64, device=dev)
    jw = torch.ones(pairs.shape[0], dtype=f64, device=dev)
    m = _Model(none, torch.zeros(0, dtype=torch.long, device=dev), joints, pairs, jw, centroids, S)
    return _anchor_eq(m, m.pose(poses.to(f64)), anchors.to(f64), anchor_weights.to(f64))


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

    After a three-nearest query at position ``y0`` (neighbours ``n1``, ``n2``, third distance
    ``d3``), every hull point but ``n1`` and ``n2`` is at least ``d3 - m`` from a point now at
    ``y`` with ``|y - y0| = m``. So ``n1`` stays the nearest while ``|y - n1| < |y - n2|`` and
    ``|y - n1| < d3 - m``, and ``n2`` has become the nearest while ``|y - n2| < |y - n1|`` and
    ``|y - n2| < d3 - m`` (both less a rounding margin). Only the other points are queried again.
    """

    def __init__(self) -> None:
        self.pos: torch.Tensor | None = None  # (B, M, 3) positions of the last queries
        self.nb: torch.Tensor | None = None  # (B, 2, M) the two nearest hull points there (-1: none)
        self.third: torch.Tensor | None = None  # (B, M) d3 there (inf: no third point; nan: no neighbour)
        self.queries = 0  # points queried, for benchmarks

    def lookup(self, nn, q: torch.Tensor, hull: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, M, _ = q.shape
        N = hull.shape[1]
        h = hull.to(q.dtype).reshape(-1, 3)
        if self.pos is None:
            self.ones3 = torch.ones(3, dtype=q.dtype, device=q.device)

        def norm(v):  # row norms of (..., 3); a product is faster than a reduction over 3
            return ((v * v) @ self.ones3).sqrt()

        if self.pos is None:
            self.pos = q.clone()
            self.nb = torch.full((B, 2, M), -1, dtype=torch.long, device=q.device)
            self.third = torch.full((B, M), math.nan, dtype=q.dtype, device=q.device)
            self.base = (torch.arange(B, device=q.device) * N)[:, None, None]
            dist = torch.full((B, M), math.inf, dtype=q.dtype, device=q.device)
            need = torch.ones(B, M, dtype=torch.bool, device=q.device)
        else:
            near = h.index_select(0, (self.nb.clamp(min=0) + self.base).reshape(-1)).reshape(B, 2, M, 3)
            d12 = norm(near - q[:, None])  # (B, 2, M)
            if self.missing:
                d12 = torch.where(self.nb >= 0, d12, math.inf)
            a, b = d12[:, 0], d12[:, 1]
            lo, hi = torch.minimum(a, b), torch.maximum(a, b)  # nan propagates (and then compares false)
            # rounding of the distances
            tol = 16 * torch.finfo(q.dtype).eps * ((float(q.abs().amax()) if q.numel() else 0.0) + 1)
            bound = self.third - norm(q - self.pos) - tol
            # the nearer of n1, n2 is the nearest hull point (n2: the pair swaps)
            ok = (hi - lo > tol) & (lo < bound)  # nan / inf compare false
            swap = ok & (b < a)
            if bool(swap.any()):
                self.nb = torch.where(swap[:, None], self.nb.flip(1), self.nb)
            dist = lo
            need = ~ok
        flat = need.reshape(-1).nonzero()[:, 0]  # (K,) row-major: grouped by sample
        K = flat.shape[0]
        if K == 0:
            return dist, self.nb[:, 0]
        self.queries += K
        qf = q.reshape(-1, 3).index_select(0, flat)
        if hasattr(nn, "queryk_packed"):
            d3, i3 = nn.queryk_packed(qf, need.sum(1), 3)  # (K, 3)
        else:  # padded: the points to re-query compacted to the front of each row (stable order)
            counts = need.sum(1)
            m = int(counts.max())
            sel = torch.argsort((~need).to(torch.int8), dim=1, stable=True)[:, :m]
            d3, i3 = nn.queryk(_gather_rows(q, sel), counts, 3)
            real = torch.arange(m, device=q.device)[None] < counts[:, None]
            d3, i3 = d3[real], i3[real]  # (K, 3), row-major like ``flat``
        found = i3[:, 0] >= 0
        bm = torch.div(flat, M, rounding_mode="floor")
        self.pos.view(-1, 3).index_copy_(0, flat, qf)
        nb = self.nb.view(B, 2 * M)  # n1 of the sample's points, then n2
        nb.index_put_((bm, flat - bm * M), i3[:, 0])
        nb.index_put_((bm, flat - bm * M + M), i3[:, 1])
        self.missing = bool((self.nb < 0).any())
        self.third.view(-1).index_copy_(0, flat, torch.where(found, d3[:, 2].to(q.dtype), math.nan))
        near = h.index_select(0, i3[:, 0].clamp(min=0) + bm * N)
        dist = dist.contiguous()
        dist.view(-1).index_copy_(0, flat, torch.where(found, norm(near - qf), math.inf))
        return dist, self.nb[:, 0]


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
    anchors: torch.Tensor | None = None,
    anchor_weights: torch.Tensor | None = None,
    prior_poses: torch.Tensor | None = None,
    prior_weight: float = 0.0,
    hinges: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    limits: tuple[torch.Tensor, ...] | None = None,
    rays=None,
    blend: tuple[torch.Tensor, torch.Tensor] | None = None,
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
        anchors: (B, J, 3) observed joint positions (e.g. triangulated landmarks), optional:
            adds the anchor term of :func:`anchor_terms` to F.
        anchor_weights: (B, J) weights of the anchors (0: not observed); required with
            ``anchors``.
        prior_poses: (B, S, 4, 4) predicted poses (e.g. from the previous frames), optional:
            adds ``prior_weight * sum_s |log(R_s R_s,prior^T)|^2`` (radians squared) to F, a
            temporal prior on each segment's orientation that holds what the points leave
            free (a limb's twist about its long axis). Gauss–Newton uses the first-order
            Jacobian (identity) of that residual; every step is still checked on the exact F.
        prior_weight: its weight (per rad², in units of one point pair's squared metres).
        hinges: soft hinges ``(pairs (K, 2) long, axes (K, 3) rest coordinates, weights (K,))``,
            optional: adds :func:`torchmocap.track.priors.hinge_cost` to F (e.g. the knees, which the
            surface lets twist).
        limits: one-sided joint limits ``(pairs (L, 2) long, proximal axes a (L, 3), distal
            axes b (L, 3), bounds c (L,), weights w (L,))``, axes in rest coordinates, optional:
            adds ``sum_l w_l max(0, c_l - (R_p a_l) . (R_d b_l))^2`` to F
            (:func:`torchmocap.track.priors.limit_cost`; e.g. a knee that must not over-extend).
        rays: :class:`torchmocap.contours.ContourRays` with batch B, optional (needs
            ``model_normals``): every ray is paired with the posed model point that grazes it
            (:func:`torchmocap.contours.ray_correspondences`, gated at ``options.max_distance``),
            weighted ``options.ray_weight``; these pairs join the point term.
        blend: skinned model points ``(second segments (M,) long, weights w (M,))``, optional:
            point m moves as ``(1 - w_m) T_{labels[m]} x_m + w_m T_{second[m]} x_m``, linear
            blend skinning over its two heaviest segments (``w = 0``: rigid), and pulls on both
            segments (the Gauss–Newton system gets the blocks that couple them). The skin near a
            joint then follows both of its segments, as a skinned body's does.

    Returns:
        :class:`PoseSolution`; poses in ``points.dtype`` on ``hull.device``.
    """
    # The solver's tensors are intermediate values that nothing differentiates: inference mode
    # skips the autograd bookkeeping of its ~2000 small ops per frame (about 10 % faster on the
    # CPU). The returned tensors are cloned out of it (ordinary tensors).
    args = dict(locals())
    with torch.inference_mode():
        sol = _solve_pose(**args)
    return PoseSolution(*(x.clone() for x in sol))


def _build_nn(opt: ICPOptions, hull: torch.Tensor, lengths: torch.Tensor | None):
    """The nearest-neighbour backend of ``opt.nn`` built on ``hull`` (B, N, 3)."""
    kw = {"voxel_size": opt.voxel_size} if opt.nn == "voxel" else {}
    return make_nn(opt.nn, **kw).build(hull, lengths)


def _solve_pose(points, labels, joints, hull, lengths, init_poses, *, model_normals, hull_normals, joint_weights,
                pairs, options, nn, anchors, anchor_weights, prior_poses, prior_weight, hinges,
                limits, rays, blend) -> PoseSolution:
    """:func:`solve_pose` (its body, run in inference mode)."""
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
    if blend is not None:
        check_shape(blend[0], [str(order.shape[0])], "blend second segments")
        check_shape(blend[1], [str(order.shape[0])], "blend weights")
        blend = (blend[0].to(dev)[order], blend[1].to(device=dev, dtype=f64)[order])
    if model_normals is not None:
        model_normals = model_normals.to(dev)[order]
    P64 = points.to(f64)
    J = joints.shape[0]
    jw = _joint_weights(opt.w_G, joint_weights, J, P64)
    centroids = segment_centroids(P64, labels, S)
    mn = None if model_normals is None else model_normals.to(device=dev, dtype=f64)
    min_cos = None if opt.max_normal_angle is None else math.cos(opt.max_normal_angle)
    if nn is None:
        nn = _build_nn(opt, hull, lengths)
    cache = _NNCache() if (opt.cache_nn and hasattr(nn, "queryk")) else None
    if anchors is not None:
        check_shape(anchors, [str(B), str(J), "3"], "anchors")
        if anchor_weights is None:
            raise ShapeError("anchor_weights: required with anchors")
        check_shape(anchor_weights, [str(B), str(J)], "anchor_weights")
        anchors = anchors.to(device=dev, dtype=f64)
        anchor_weights = anchor_weights.to(device=dev, dtype=f64)
        if not (torch.isfinite(anchors).all() and torch.isfinite(anchor_weights).all() and (anchor_weights >= 0).all()):
            raise ValueError("anchors / anchor_weights: expected finite positions and finite weights >= 0")

    use_prior = prior_poses is not None and prior_weight > 0
    if use_prior:
        check_shape(prior_poses, [str(B), str(S), "4", "4"], "prior_poses")
        prior_R = prior_poses[..., :3, :3].to(device=dev, dtype=f64)

    if hinges is not None:
        h_pairs, h_axes, h_w = hinges
        check_shape(h_pairs, ["K", "2"], "hinges pairs")
        check_shape(h_axes, [str(h_pairs.shape[0]), "3"], "hinges axes")
        check_shape(h_w, [str(h_pairs.shape[0])], "hinges weights")
        hinges = (h_pairs.to(dev).long(), h_axes.to(device=dev, dtype=f64), h_w.to(device=dev, dtype=f64))
    if limits is not None:
        l_pairs = limits[0]
        check_shape(l_pairs, ["L", "2"], "limits pairs")
        nl = str(l_pairs.shape[0])
        check_shape(limits[1], [nl, "3"], "limits proximal axes")
        check_shape(limits[2], [nl, "3"], "limits distal axes")
        check_shape(limits[3], [nl], "limits bounds")
        check_shape(limits[4], [nl], "limits weights")
        limits = (l_pairs.to(dev).long(), *(x.to(device=dev, dtype=f64) for x in limits[1:]))

    use_rays = rays is not None and opt.ray_weight > 0
    if use_rays:
        from ..contours import ray_correspondences, ray_groups

        if mn is None:
            raise ShapeError("rays: need model_normals (a ray pairs with a model point whose normal faces across it)")
        check_shape(rays.dirs, [str(B), "R", "3"], "rays.dirs")
        groups = ray_groups(rays, f64)  # the same for every correspondence search

    def prior_residual(p):
        return roma.rotmat_to_rotvec(p[..., :3, :3] @ prior_R.transpose(-1, -2))  # (B, S, 3)

    m = _Model(P64, labels, joints, pairs_t, jw, centroids, S, mn, hinges, limits, blend)
    M = P64.shape[0]
    y2 = None if anchors is None else torch.cat([anchors, anchors], 1)  # (B, 2J, 3)
    w2 = None if anchors is None else torch.cat([anchor_weights, anchor_weights], 1)

    def objective(p, corr, tgt_t, Y=None):
        """F (B,), point sum of squares (B,) and :meth:`_Model.pose` (B, 3, C) at poses ``p``."""
        if Y is None:
            Y = m.pose(p)
        y, _ = _pair_rows(m, Y, corr.src, corr.src.shape[1] == M)
        e = y - tgt_t
        pts = ((e * e) * corr.weight[:, None, :]).sum((1, 2))
        pred = m.predictions(Y)
        r = pred[:, :J] - pred[:, J:]
        c = opt.w_H * pts + (jw * (r * r).sum(-1)).sum(-1)
        if anchors is not None:
            ra = pred - y2
            c = c + (w2 * (ra * ra).sum(-1)).sum(-1)
        if use_prior:
            c = c + prior_weight * (prior_residual(p) ** 2).sum((-1, -2))
        if m.K:
            c = c + _hinge_cost(m, Y)
        if m.NL:
            c = c + _limit_cost(m, Y)
        return c, pts, Y

    def correspond(p, Y=None):
        if Y is None:
            Y = m.pose(p)
        normals = None if mn is None else Y[:, :, m.s_normals].transpose(1, 2)
        q = Y[:, :, m.s_posed].transpose(1, 2).to(hull.dtype, memory_format=torch.contiguous_format)
        if not q.is_contiguous():
            q = q.contiguous()
        m2h = None if cache is None else cache.lookup(nn, q, hull)
        corr = find_correspondences(
            q, hull, nn, lengths, normals, hull_normals,
            opt.max_distance, min_cos, opt.symmetric, m2h=m2h,
        )
        w = corr.weight.to(f64)
        if opt.symmetric and opt.hull_pair_weight != 1.0:
            w = torch.cat([w[:, :M], w[:, M:] * opt.hull_pair_weight], 1)
        corr = Correspondences(corr.src, corr.tgt.to(f64), w, corr.dist)
        if use_rays:
            rc = ray_correspondences(Y[:, :, m.s_posed].transpose(1, 2), normals, rays,
                                     opt.max_distance, opt.ray_min_cos, groups=groups)
            corr = Correspondences(torch.cat([corr.src, rc.src], 1), torch.cat([corr.tgt, rc.tgt.to(f64)], 1),
                                   torch.cat([corr.weight, rc.weight.to(f64) * opt.ray_weight], 1),
                                   torch.cat([corr.dist, rc.dist.to(corr.dist.dtype)], 1))
        return Y, corr, corr.tgt.transpose(1, 2)

    lam = torch.full((B,), float(opt.damping), dtype=f64, device=dev)
    converged = torch.zeros(B, dtype=torch.bool, device=dev)
    diverged = torch.zeros(B, dtype=torch.bool, device=dev)
    iterations = torch.zeros(B, dtype=torch.long, device=dev)
    # Best iterate by cost per kept pair (comparable when rejection changes the pair count).
    best_score = torch.full((B,), math.inf, dtype=f64, device=dev)
    best_poses = poses.clone()
    start_score = None
    eye = torch.eye(6 * S, dtype=f64, device=dev)
    if use_prior:
        prior_diag = torch.zeros(6 * S, dtype=f64, device=dev)
        prior_diag.view(S, 6)[:, :3] = prior_weight
        prior_diag = torch.diag(prior_diag)

    def track_best(p, cost, corr):
        nonlocal best_score, best_poses, start_score
        score = cost / corr.weight.sum(-1).clamp(min=1)
        score = torch.where(torch.isfinite(score), score, torch.full_like(score, math.inf))
        if start_score is None:
            start_score = score.clone()
        better = score < best_score
        if bool(better.all()):
            best_score, best_poses = score, p
        else:
            best_score = torch.where(better, score, best_score)
            best_poses = torch.where(better[:, None, None, None], p, best_poses)
        return score

    Y = None  # posed vectors at ``poses`` when known
    for _ in range(opt.max_iterations):
        Y, corr, tgt_t = correspond(poses, Y)
        JtJ, g, cost = _normal_eq(m, Y, corr, tgt_t, opt.w_H, corr.src.shape[1] == M)
        if anchors is not None:
            A_h, A_g, A_c = _anchor_eq(m, Y, anchors, anchor_weights)
            JtJ, g, cost = JtJ + A_h, g + A_g, cost + A_c
        if use_prior:
            rr = prior_residual(poses)
            JtJ = JtJ + prior_diag
            g = g + torch.cat([prior_weight * rr, torch.zeros_like(rr)], -1).reshape(B, 6 * S)
            cost = cost + prior_weight * (rr ** 2).sum((-1, -2))
        if m.K:
            H_h, H_g, H_c = _hinge_eq(m, Y)
            JtJ, g, cost = JtJ + H_h, g + H_g, cost + H_c
        if m.NL:
            H_l, G_l, C_l = _limit_eq(m, Y)
            JtJ, g, cost = JtJ + H_l, g + G_l, cost + C_l
        finite = torch.isfinite(cost) & torch.isfinite(g).all(-1) & torch.isfinite(JtJ).flatten(1).all(-1)
        diverged |= ~finite
        track_best(poses, cost, corr)
        active = ~converged & ~diverged
        if not active.any():
            break
        if not bool(finite.all()):
            JtJ = torch.where(finite[:, None, None], JtJ, eye)
            g = torch.where(finite[:, None], g, torch.zeros_like(g))
        diag = JtJ.diagonal(dim1=-2, dim2=-1)
        floor = 1e-9 * diag.mean(-1, keepdim=True).clamp(min=1e-12)
        dfl = diag + floor
        centers = m.centers(Y)
        done = ~active
        step = torch.zeros(B, dtype=f64, device=dev)
        new_cost = cost.clone()
        for _trial in range(opt.max_trials):
            A = JtJ.clone()
            A.diagonal(dim1=-2, dim2=-1).add_(lam[:, None] * dfl)
            L, info = torch.linalg.cholesky_ex(A)
            ok_chol = info == 0
            all_chol = bool(ok_chol.all())
            if not all_chol:
                L = torch.where(ok_chol[:, None, None], L, eye)
            delta = -torch.cholesky_solve(g[..., None], L)[..., 0]
            if not all_chol:
                delta = torch.where(ok_chol[:, None], delta, torch.zeros_like(delta))
            cand = apply_increment(poses, delta.reshape(B, S, 6), centers)
            c_new, _, Y_new = objective(cand, corr, tgt_t)
            # (c_new <= cost also rejects a non-finite F: the cost of an active sample is finite)
            ok = ok_chol & torch.isfinite(cand).flatten(1).all(-1) & (c_new <= cost)
            accept = ok & ~done
            if bool(accept.all()):  # every sample takes this step (the usual case): no selection
                poses, Y, step, new_cost = cand, Y_new, delta.abs().amax(-1), c_new
                lam = (lam / 10).clamp(min=1e-12)
                done = accept
                break
            reject = ~ok & ~done
            poses = torch.where(accept[:, None, None, None], cand, poses)
            Y = torch.where(accept[:, None, None], Y_new, Y)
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
    Y, corr, tgt_t = correspond(poses, Y)
    cost, pts, _ = objective(poses, corr, tgt_t, Y)
    score = track_best(poses, cost, corr)
    diverged |= ~torch.isfinite(cost)
    # A solve whose final cost per pair rose markedly above its start went astray.
    diverged |= score > 1.5 * start_score + 1e-30
    if bool(diverged.any()):
        poses = torch.where(diverged[:, None, None, None], best_poses, poses)
        Y, corr, tgt_t = correspond(poses)
        cost, pts, Y = objective(poses, corr, tgt_t)
    n_pairs = corr.weight.sum(-1)
    rms = torch.where(n_pairs > 0, (pts / n_pairs.clamp(min=1)).clamp(min=0).sqrt(), torch.full_like(pts, math.inf))
    pred = m.predictions(Y)
    mismatch = (pred[:, :J] - pred[:, J:]).norm(dim=-1)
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
    frame_coarse_iterations: int = 0
    """Iterations of the same coarse stage (nearly hard joints, symmetric matching, a wide gate,
    no normal test) before every later frame's regular solve (0: off)."""
    frame_coarse_distance: float = 0.3
    """The gate (metres) of that per-frame coarse stage."""
    frame_coarse_points: int = 0
    """Hull points the per-frame coarse stage uses (evenly strided; 0: all). Its hull->model
    pairs cost one nearest-neighbour query and one Jacobian row per hull point."""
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
    temporal_weight: float = 0.0
    """Weight of a temporal prior on every segment's orientation, towards the frame's start
    pose (the previous pose or its constant-velocity prediction); see ``prior_weight`` of
    :func:`solve_pose` (0: off). It damps the twist of limbs, which the surface leaves free."""
    restart: bool = False
    """With per-frame ``start_poses`` given to :meth:`Tracker.track`: solve every frame from
    both the previous pose and that frame's start pose (one batch of 2) and keep the lower cost,
    so that a frame that fell into a wrong minimum is rescued by the next observation."""
    warm_start: bool = False
    """With per-frame ``start_poses`` given to :meth:`Tracker.track`: start every frame from its
    own start pose and run only the regular solve (no first-frame alignment, no coarse stage,
    no prediction from the previous frames). For a second pass over a sequence that an earlier
    pass has already tracked (the functional joint refinement), where those poses are closer
    than any prediction."""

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


def _thin_hull(hull, lengths, normals, keep: int):
    """Every k-th real point of a one-frame hull (1, N, 3) (and its normals), so that at most
    ``keep`` remain (``keep`` <= 0: unchanged), and the ratio of real points to kept ones."""
    n = hull.shape[1] if lengths is None else int(lengths[0])
    if keep <= 0 or n <= keep:
        return hull, lengths, normals, 1.0
    idx = torch.arange(0, n, math.ceil(n / keep), device=hull.device)
    out_len = torch.full((1,), idx.numel(), dtype=torch.long if lengths is None else lengths.dtype, device=hull.device)
    return hull[:, idx], out_len, None if normals is None else normals[:, idx], n / idx.numel()


def _best_of(sol: PoseSolution) -> PoseSolution:
    """The sample of lowest cost among the non-diverged ones (all diverged: the lowest cost)."""
    if sol.cost.shape[0] == 1:
        return sol
    score = torch.where(sol.diverged, torch.full_like(sol.cost, math.inf), sol.cost)
    if not bool(torch.isfinite(score).any()):
        score = sol.cost
    k = int(torch.argmin(score))
    return PoseSolution(*(x[k:k + 1] for x in sol))


class Tracker:
    """Track a body model through a sequence of hulls (thin loop over :func:`solve_pose`).

    Args:
        points: (M, 3) rest model points.
        labels: (M,) long segment of each point.
        joints: (J, 3) rest joints.
        normals: (M, 3) rest model normals, optional.
        joint_weights: (J,) per-joint weights of G, optional.
        options: :class:`TrackerOptions`.
        hinges: soft hinges for every solve (``hinges`` of :func:`solve_pose`), optional.
        limits: joint limits for every solve (``limits`` of :func:`solve_pose`), optional.
        blend: skinned points for every solve (``blend`` of :func:`solve_pose`), optional.
    """

    def __init__(
        self,
        points: torch.Tensor,
        labels: torch.Tensor,
        joints: torch.Tensor,
        normals: torch.Tensor | None = None,
        joint_weights: torch.Tensor | None = None,
        options: TrackerOptions | None = None,
        hinges: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
        limits: tuple[torch.Tensor, ...] | None = None,
        blend: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> None:
        self.options = options or TrackerOptions()
        self.hinges = hinges
        self.limits = limits
        self.blend = blend
        _check_model(points, labels, joints, normals, NUM_SEGMENTS)
        self.points, self.labels, self.joints = points, labels, joints
        self.normals, self.joint_weights = normals, joint_weights
        icp = self.options.icp
        if self.options.hard_joints:
            icp = replace(icp, w_G=self.options.hard_joint_weight)
        self.icp = icp

    def _solve(self, hull, lengths, normals, init, iterations, symmetric=None, anchors=None,
               prior_poses=None, prior_weight=0.0, nn=None, rays=None, **changes):
        """One :func:`solve_pose` with the tracker's model (and hinges) and changed options; a
        one-frame hull (and its lengths, normals, anchors) is shared by the K starts of ``init``;
        ``nn``: a backend already built on it (:meth:`_hull_nn`), optional."""
        opt = replace(self.icp, max_iterations=iterations, **changes)
        if symmetric is not None:
            opt = replace(opt, symmetric=symmetric)
        K = init.shape[0]
        y, w = (None, None) if anchors is None else (anchors[0].expand(K, -1, -1), anchors[1].expand(K, -1))
        if rays is not None:
            rays = rays.expand(K)
        return solve_pose(
            self.points, self.labels, self.joints, hull.expand(K, -1, -1),
            None if lengths is None else lengths.expand(K), init,
            model_normals=self.normals, hull_normals=None if normals is None else normals.expand(K, -1, -1),
            joint_weights=self.joint_weights, options=opt, anchors=y, anchor_weights=w,
            prior_poses=prior_poses, prior_weight=prior_weight, hinges=self.hinges, limits=self.limits, nn=nn,
            rays=rays, blend=self.blend,
        )

    def _hull_nn(self, hull, lengths, K: int):
        """The nearest-neighbour backend :func:`solve_pose` would build on a one-frame hull shared
        by K starts, built once for several solves of the frame."""
        return _build_nn(self.icp, hull.expand(K, -1, -1), None if lengths is None else lengths.expand(K))

    def _coarse(self, hull, lengths, normals, init, iterations, distance, anchors=None, **changes):
        """The coarse stage from ``init``: joints at least ``first_frame_joint_weight`` (nearly
        rigid), both matching directions, a ``distance`` gate and no normal test (a wide basin);
        returns its poses, the start of the regular soft-joint solve."""
        return self._solve(hull, lengths, normals, init, iterations, True, anchors=anchors,
                           w_G=max(self.icp.w_G, self.options.first_frame_joint_weight),
                           max_distance=distance, max_normal_angle=None, **changes).poses

    def track(
        self,
        hull: torch.Tensor,
        lengths: torch.Tensor | None = None,
        hull_normals: torch.Tensor | None = None,
        centers: torch.Tensor | None = None,
        start_poses: torch.Tensor | None = None,
        anchors: torch.Tensor | None = None,
        anchor_weights: torch.Tensor | None = None,
        rays=None,
    ) -> TrackResult:
        """Fit every frame of a sequence.

        Args:
            hull: (T, N, 3) padded hull points per frame.
            lengths: (T,) real points per frame; None means all N.
            hull_normals: (T, N, 3) hull normals, optional.
            centers: (T, 3) centre of volume per frame (the hull stage's); default the mean of
                the hull points.
            start_poses: (T, S, 4, 4) a start pose per frame from another source (e.g.
                :func:`torchmocap.track.init_pose.start_poses` from 2D landmarks), optional. The first
                frame starts from it instead of the centroid alignment; with
                ``options.restart`` every frame also tries it.
            anchors: (T, J, 3) observed joint positions per frame, optional (the anchor term
                of :func:`solve_pose`).
            anchor_weights: (T, J) their weights (0: not observed); required with ``anchors``.
            rays: :class:`torchmocap.contours.ContourRays` of the T frames' silhouette
                contours, optional: a frame's regular solve (not the coarse stages) also pairs
                its rays with the model points that graze them (``rays`` of
                :func:`solve_pose`; needs ``normals``). On the benchmark's 4-camera clean
                tuning cells the rays in the coarse stages too gave 49.7 mm, without 44.5.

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
        if start_poses is not None:
            check_shape(start_poses, [str(T), str(S), "4", "4"], "start_poses")
            start_poses = start_poses.to(dev, dt)
        if anchors is not None:
            check_shape(anchors, [str(T), str(J), "3"], "anchors")
            if anchor_weights is None:
                raise ShapeError("anchor_weights: required with anchors")
            check_shape(anchor_weights, [str(T), str(J)], "anchor_weights")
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
            A = None if anchors is None else (anchors[f:f + 1].to(dev), anchor_weights[f:f + 1].to(dev))
            H1 = hull[f:f + 1]
            rf = None if rays is None else rays.frame(f)
            if o.warm_start and start_poses is not None:
                sol = self._solve(H1, L, Hn, start_poses[f][None], self.icp.max_iterations, anchors=A, rays=rf)
            elif prev is None:
                if start_poses is not None:
                    init = start_poses[f][None]
                else:
                    heading = None
                    if o.init == "centroid":
                        heading = heading_from_trajectory(centers, usable, o.min_travel)
                        if heading is None:
                            warnings.append(f"frame {f}: centre moved < {o.min_travel} m, heading from {o.num_hypotheses} hypotheses")
                    if heading is not None:
                        yaws = torch.tensor([heading - model_heading], dtype=dt, device=dev)
                    else:
                        yaws = yaw_hypotheses(o.num_hypotheses, centers)
                    init = centroid_alignment(model_center, centers[f].expand(yaws.shape[0], 3), yaws)
                if o.first_frame_coarse_iterations > 0:
                    # coarse stage from the rough alignment: nearly rigid joints, both matching
                    # directions, a wide distance gate and no normal test (a wide basin); the
                    # regular soft-joint solve then starts from it
                    gate = max(self.icp.max_distance if math.isfinite(self.icp.max_distance) else 0.0, 0.3)
                    init = self._coarse(H1, L, Hn, init, o.first_frame_coarse_iterations, gate, anchors=A)
                sol = self._solve(H1, L, Hn, init, o.first_frame_iterations,
                                  self.icp.symmetric or o.first_frame_symmetric, anchors=A, rays=rf)
            else:
                init = prev[None]
                if o.constant_velocity and prev2 is not None:
                    init = (prev @ torch.linalg.inv(prev2) @ prev)[None]
                if o.restart and start_poses is not None:
                    init = torch.cat([init, start_poses[f][None]])
                K = init.shape[0]
                prior = {} if o.temporal_weight <= 0 else {"prior_poses": init[:1].expand(K, -1, -1, -1),
                                                            "prior_weight": o.temporal_weight}
                nn = None
                if o.frame_coarse_iterations > 0:
                    Hc, Lc, Hnc, stride = _thin_hull(H1, L, Hn, o.frame_coarse_points)
                    if Hc is H1:  # the coarse and the regular solve search the same hull
                        nn = self._hull_nn(H1, L, K)
                    init = self._coarse(Hc, Lc, Hnc, init, o.frame_coarse_iterations, o.frame_coarse_distance,
                                        anchors=A, hull_pair_weight=stride, nn=nn)
                sol = self._solve(H1, L, Hn, init, self.icp.max_iterations, anchors=A, nn=nn, rays=rf, **prior)
            sol = _best_of(sol)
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


def procedural_ellipsoids(dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The rest-pose ellipsoids of :func:`procedural_body` (scale 1), one per segment.

    Returns:
        centres (S, 3), rotations (S, 3, 3) (columns: forward, side, long axis) and semi-axes
        (S, 3) along those columns; a point x is inside segment s's ellipsoid when
        ``|((x - c_s) @ R_s) / semi_s| < 1``.
    """
    from torchmocap.names import SEGMENTS

    f64 = torch.float64

    def pt(v):
        return torch.tensor(_REST_JOINTS[v] if isinstance(v, str) else v, dtype=f64)

    cs, Rs, sms = [], [], []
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
        Rs.append(torch.stack([fdir, sdir, u], 1))  # columns: forward, side, long axis
        sms.append(torch.tensor([wf, ws, half], dtype=f64))
        cs.append(0.5 * (a + b))
    return torch.stack(cs).to(dtype), torch.stack(Rs).to(dtype), torch.stack(sms).to(dtype)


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
    from torchmocap.names import JOINTS

    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    jts = torch.tensor([_REST_JOINTS[j] for j in JOINTS], dtype=f64)
    cs, Rs, sms = procedural_ellipsoids()
    frames = list(zip(cs, Rs, sms))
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
