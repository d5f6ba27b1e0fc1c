"""Posing the articulated model: segment transforms, increments and the posed model of a solve.

Each of the S = 15 segments carries one rigid transform, its pose ``T_s`` (world-from-rest,
(4, 4)). A model point ``x_i`` of segment ``l[i]`` is placed at ``R_l x_i + t_l``.

Convention:
    Increments are left-multiplied and rotate about each segment's current centroid ``c_s``
    (the posed centroid of its rest points): a posed point ``y`` moves to
    ``exp(dr) (y - c_s) + c_s + dt``, i.e. ``T_s <- [exp(dr), c_s - exp(dr) c_s + dt] @ T_s``.
    The parameter vector of one sample is ``(dr_0, dt_0, ..., dr_14, dt_14)`` (90 entries);
    ``delta`` tensors have shape (B, S, 6) with the rotation vector (radians) first. Rotating
    about the centroid rather than the world origin keeps the normal equations well scaled
    wherever the subject stands.

:class:`PosedModel` holds what stays fixed during one solve. All posed quantities (points, their
offsets from the segment centroids, centroids, joint predictions, lever arms, normals, and the
rest vectors that residual terms register) come from one matrix product per evaluated pose.
"""
from __future__ import annotations

import functools
from typing import Sequence

import roma
import torch

from ..errors import ShapeError
from ..names import JOINT_PAIRS, NUM_SEGMENTS

__all__ = [
    "PosedModel",
    "apply_increment",
    "joint_predictions",
    "segment_centroids",
    "transform_points",
]


def pairs_tensor(pairs: Sequence[Sequence[int]] | torch.Tensor | None, device) -> torch.Tensor:
    """(J, 2) long (proximal, distal) segment pairs; default ``JOINT_PAIRS``."""
    if pairs is None:
        pairs = JOINT_PAIRS
    return torch.as_tensor(pairs, dtype=torch.long, device=device).reshape(-1, 2)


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
    pairs = pairs_tensor(pairs, poses.device)
    q = joints.to(poses.dtype)
    a_p = torch.einsum("bjik,jk->bji", poses[:, pairs[:, 0], :3, :3], q) + poses[:, pairs[:, 0], :3, 3]
    a_c = torch.einsum("bjik,jk->bji", poses[:, pairs[:, 1], :3, :3], q) + poses[:, pairs[:, 1], :3, 3]
    return a_p, a_c


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[b, idx[b, p]]`` for x (B, N, C) and idx (B, P), via :func:`torch.gather` (fast on CPU)."""
    return torch.gather(x, 1, idx[..., None].expand(*idx.shape, x.shape[-1]))


def posed_centroids(poses: torch.Tensor, centroids: torch.Tensor) -> torch.Tensor:
    """(B, S, 3) the rest centroids (S, 3) placed by ``poses`` (B, S, 4, 4)."""
    return torch.einsum("bsij,sj->bsi", poses[..., :3, :3], centroids.to(poses.dtype)) + poses[..., :3, 3]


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
    E = roma.rotvec_to_rotmat(delta[..., :3].to(dt))
    c = centers.to(dt)
    top = E @ torch.cat([poses[..., :3, :], c[..., None]], -1)  # [E R | E t | E c]
    inc_t = (c - top[..., 4]) + delta[..., 3:].to(dt)
    t = top[..., 3] + inc_t
    bottom = torch.zeros(4, dtype=dt, device=poses.device)
    bottom[3] = 1
    return torch.cat([torch.cat([top[..., :3], t[..., None]], -1), bottom.expand(*poses.shape[:-2], 1, 4)], -2)


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) cross-product matrices of v (..., 3)."""
    vv = torch.cat([v, -v, torch.zeros_like(v[..., :1])], -1)
    return vv.index_select(-1, _SKEW_IDX.to(v.device)).reshape(*v.shape[:-1], 3, 3)


def joint_weight_vector(w_joint: float, joint_weights: torch.Tensor | None, J: int, like: torch.Tensor) -> torch.Tensor:
    """(J,) effective joint weights ``w_joint * joint_weights`` (default ones)."""
    if joint_weights is None:
        return torch.full((J,), float(w_joint), dtype=like.dtype, device=like.device)
    jw = torch.as_tensor(joint_weights, dtype=like.dtype, device=like.device)
    if jw.shape != (J,):
        raise ShapeError(f"joint_weights: expected shape ({J},), got {tuple(jw.shape)}")
    return float(w_joint) * jw


@functools.lru_cache(maxsize=None)
def _lever_constants():
    """The map of a lever arm u to ``[-skew(u), I]``: Ku (3, 18) and Ki (18,) (CPU, float64;
    ordinary tensors even when first called in inference mode, since they are cached)."""
    with torch.inference_mode(False):
        f64 = torch.float64
        skew_idx = ((0, 1, 2, -1), (0, 2, 1, 1), (1, 0, 2, 1), (1, 2, 0, -1), (2, 0, 1, -1), (2, 1, 0, 1))
        K = torch.zeros(3, 3, 6, dtype=f64)
        for (i, k, v, sgn) in skew_idx:
            K[v, i, k] = -sgn
        Ki = torch.cat([torch.zeros(3, 3, dtype=f64), torch.eye(3, dtype=f64)], 1).reshape(18)
        return K.reshape(3, 18), Ki


class PosedModel:
    """What stays fixed during one solve: the model, its joints, and the rest vectors to pose.

    Every posed quantity of the solver is ``[R_s | t_s] (v, h)`` for a rest vector ``v`` of one
    segment s (``h = 1`` for a point, 0 for a direction): posed points, their offsets from the
    posed centroids ``R (x - c)``, the centroids, the joint predictions and their lever arms,
    optionally the normals, then whatever the residual terms :meth:`add` (e.g. hinge axes).
    :meth:`build` lays them out once; :meth:`pose` then evaluates them all with one
    (3, 4S) x (4S, C) product.

    Args:
        points: (M, 3) rest points (float64).
        labels: (M,) segment of each point.
        joints: (J, 3) rest joints.
        pairs: (J, 2) joint segment pairs.
        centroids: (S, 3) rest centroids.
        S: number of segments.
        normals: (M, 3) rest model normals (float64), optional.
        blend: skinned points ``(second segments (M,) long, weights (M,) float64)``, optional:
            point m is posed as ``(1 - w_m) T_{labels[m]} x_m + w_m T_{second[m]} x_m`` (linear
            blend skinning over two segments), and so is its normal; ``w_m = 0`` is a rigid point.
            The offsets ``R_b (x - c_b)`` of the second segment are posed as well (the Jacobian).
    """

    def __init__(self, points, labels, joints, pairs, centroids, S, normals=None, blend=None):
        f64 = torch.float64
        dev = self.device = points.device
        self.M = points.shape[0]
        self.labels, self.S = labels, S
        self.pairs = pairs
        self.points = points
        self.c = c = centroids.to(f64)
        self.J = pairs.shape[0]
        self.pc = torch.cat([pairs[:, 0], pairs[:, 1]])  # (2J,) proximal then distal segments
        q2 = torch.cat([joints, joints]).to(f64)  # (2J, 3)
        sr = torch.arange(S, device=dev)
        self._parts: list[tuple[torch.Tensor, float, torch.Tensor]] = []
        self.G = None
        self.s_posed = self.add(points, 1.0, labels)
        self.s_d = self.add(points - c.index_select(0, labels), 0.0, labels)
        self.s_cen = self.add(c, 1.0, sr)
        self.s_pred = self.add(q2, 1.0, self.pc)
        self.s_u = self.add(q2 - c.index_select(0, self.pc), 0.0, self.pc)
        self.s_normals = None if normals is None else self.add(normals, 0.0, labels)
        self.blend = blend is not None
        if self.blend:
            self.b_seg, self.b_w = blend[0].to(dev).long(), blend[1].to(dev, f64)
        self.s_d2 = None

    def add(self, vectors: torch.Tensor, h: float, segments: torch.Tensor) -> slice:
        """Register rest vectors (K, 3) of ``segments`` (K,) to be posed (``h``: 1 for points, 0
        for directions); returns their columns in :meth:`pose`'s output. Only before :meth:`build`."""
        if self.G is not None:
            raise RuntimeError("PosedModel.add: the model is already built")
        start = sum(v.shape[0] for v, _, _ in self._parts)
        self._parts.append((vectors, h, segments))
        return slice(start, start + vectors.shape[0])

    def build(self) -> "PosedModel":
        """Lay out the registered vectors in the (4S, C) posing matrix (and the blend's)."""
        f64 = torch.float64
        dev, S, M, labels = self.device, self.S, self.M, self.labels
        if self.blend:  # the second segments' offsets come last
            self.s_d2 = self.add(self.points - self.c.index_select(0, self.b_seg), 0.0, self.b_seg)
        parts = self._parts
        C = sum(v.shape[0] for v, _, _ in parts)
        vh = torch.cat([torch.cat([v, torch.full_like(v[:, :1], h)], 1) for v, h, _ in parts])  # (C, 4)
        seg = torch.cat([s for _, _, s in parts])
        G = torch.zeros(S, 4, C, dtype=f64, device=dev)
        G[seg, :, torch.arange(C, device=dev)] = vh
        if self.blend:
            # the posed points (and normals) blend their two segments' transforms: the columns of
            # the first segment are scaled by 1 - w, the second segment's rows get w
            b_seg, b_w = self.b_seg, self.b_w
            cols = [torch.arange(M, device=dev)]
            if self.s_normals is not None:
                cols.append(self.s_normals.start + torch.arange(M, device=dev))
            for col in cols:
                G[labels, :, col] *= (1.0 - b_w)[:, None]
                G.index_put_((b_seg[:, None].expand(-1, 4), torch.arange(4, device=dev)[None].expand(M, -1),
                              col[:, None].expand(-1, 4)), vh[col] * b_w[:, None], accumulate=True)
        self.G = G.view(4 * S, C)
        Ku, Ki = _lever_constants()
        self.Ku, self.Ki = Ku.to(dev), Ki.to(dev)
        return self

    def pose(self, poses: torch.Tensor) -> torch.Tensor:
        """(B, 3, C) all posed vectors at ``poses`` (B, S, 4, 4) float64 (see the class)."""
        B, S = poses.shape[:2]
        A = poses[..., :3, :].permute(0, 2, 1, 3).reshape(B, 3, 4 * S)
        return A @ self.G

    def centers(self, Y):
        """(B, S, 3) posed segment centroids from :meth:`pose`'s output."""
        return Y[:, :, self.s_cen].transpose(1, 2)

    def predictions(self, Y):
        """(B, 2J, 3) joint predictions, proximal then distal, from :meth:`pose`'s output."""
        return Y[:, :, self.s_pred].transpose(1, 2)

    def joint_jacobian(self, u: torch.Tensor, rows: torch.Tensor, sign: torch.Tensor | None,
                       translation: bool = True) -> torch.Tensor:
        """Dense Jacobian of 2K posed vectors with lever arms ``u`` (B, 2K, 3), proximal then distal.

        With ``sign`` (2K, 1): the K differences ``proximal - distal`` (joint residuals, hinge
        residuals), (B, 3K, 6S); without: one residual per vector (anchors), (B, 6K, 6S).
        ``rows`` (2K,) are the rows of the (K * S, 18) table that each vector touches (residual
        block times S plus segment). ``translation=False`` for directions (hinge axes), which the
        translations do not move.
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

    @classmethod
    def bare(cls, S: int, device) -> "PosedModel":
        """A model without points or joints (for a term evaluated alone), S segments."""
        f64 = torch.float64
        none = torch.zeros(0, 3, dtype=f64, device=device)
        return cls(none, torch.zeros(0, dtype=torch.long, device=device), none,
                   torch.zeros(0, 2, dtype=torch.long, device=device), torch.zeros(S, 3, dtype=f64, device=device), S)
