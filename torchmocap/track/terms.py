"""The residual terms of the articulated ICP cost (paper, section 3.4, and what goes beyond it).

Per sample, the solver (:func:`torchmocap.track.solver.solve_pose`) minimises the sum of the
terms it is given::

    F = w_H * sum_i w_i ||y_i - z_c(i)||^2                         PointTerm (H; and the contour rays)
        + sum_j w_G * w_G[j] ||R_p q_j + t_p - R_c q_j - t_c||^2   JointTerm (G, the soft joints)
        + sum_j a_j (||R_p q_j + t_p - o_j||^2 + ||R_c q_j + t_c - o_j||^2)   AnchorTerm
        + w_T * sum_s |log(R_s R_s,prior^T)|^2                     PriorTerm (temporal prior)
        + sum_k w_k ||R_p a_k - R_c a_k||^2                        HingeTerm (soft hinges)
        + sum_l w_l max(0, c_l - (R_p a_l) . (R_d b_l))^2          LimitTerm (one-sided limits)

where ``y_i`` is model point i posed rigidly with its segment or, skinned, by linear blend
skinning over its two heaviest segments; ``z_c(i)`` its matched hull point
(:mod:`torchmocap.track.correspond`), or the foot of the perpendicular on a silhouette contour
ray that the point grazes (those pairs join the point term, weighted
``track.terms.silhouette_weight``); ``q_j`` the rest location of joint j and (p, c) its proximal
and distal segments (:data:`torchmocap.names.JOINT_PAIRS`); ``o_j`` an observed joint position
(triangulated 2D landmarks, :mod:`torchmocap.track.init_pose`).

Each term owns its :meth:`Term.setup` (the rest vectors it needs posed, registered with
:meth:`~torchmocap.track.geometry.PosedModel.add`, and its index tensors), its :meth:`Term.cost`
and its :meth:`Term.normal_eq` (its share of the Gauss–Newton system ``J^T J``, ``J^T r`` and the
cost, added to what the terms before it gave). A new term is one class here, and one line where
:func:`~torchmocap.track.solver.solve_pose` lists its terms.

The normal equations are never built from a dense (3M x 90) Jacobian: every point pair touches
the 6 parameters of one segment (two when skinned), so its contribution reduces to per-segment
sums (``sum w``, ``sum w d``, ``sum w d d^T``, ``sum w e``, ``sum w d x e``, with ``d = y - c`` and
``e = y - z``) gathered with a one-hot batched product; every joint couples two segments (6 x 6
off-diagonal blocks). Everything is accumulated in float64. :func:`residuals` and
:func:`jacobian` give the point and joint terms densely, as references for tests.

Soft hinges: a knee turns mostly about one axis (flexion), but the surface of a thigh and a
shank, nearly cylinders, says little about their twist: the hinge term is zero for any rotation
about ``a`` and grows as ``4 sin^2(phi / 2)`` with the angle ``phi`` by which the axis is turned
away. With the increments of :func:`~torchmocap.track.geometry.apply_increment`,
``d(R a) = -[R a]_x dr``. Limits: with ``a`` the proximal segment's anterior axis (times the
joint's flexion sign) and ``b`` the distal segment's long axis, ``(R_p a) . (R_d b)`` is the sine
of the flexion angle, so a knee or elbow bent the wrong way (past ``asin(c)``) costs.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import roma
import torch

from ..errors import check_shape
from .correspond import Correspondences
from .geometry import (
    PosedModel,
    apply_increment,
    gather_rows,
    joint_predictions,
    joint_weight_vector,
    pairs_tensor,
    posed_centroids,
    segment_centroids,
    skew,
    transform_points,
)

__all__ = [
    "Evaluation",
    "Term",
    "PointTerm",
    "JointTerm",
    "AnchorTerm",
    "PriorTerm",
    "HingeTerm",
    "LimitTerm",
    "residuals",
    "jacobian",
    "normal_equations",
    "anchor_terms",
    "hinge_cost",
    "hinge_terms",
    "hinge_angles",
    "limit_cost",
    "limit_terms",
    "model_hinges",
    "model_limits",
]


class Evaluation(NamedTuple):
    """One evaluation point of the solve: poses (B, S, 4, 4) float64, :meth:`PosedModel.pose`
    at them (B, 3, C), and the correspondences (weights float64) with their targets transposed
    (B, 3, P). ``corr`` and ``tgt_t`` are None for terms evaluated without pairs."""

    poses: torch.Tensor
    Y: torch.Tensor
    corr: Correspondences | None = None
    tgt_t: torch.Tensor | None = None
    in_order: bool | None = None
    """The pairs are the model points in order (``corr.src`` is ``arange(M)``); None: when P = M."""


NormalEq = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
"""``J^T J`` (B, 6S, 6S), ``J^T r`` (B, 6S) and the cost (B,), float64."""


def _add(acc: NormalEq, part: NormalEq) -> NormalEq:
    return acc[0] + part[0], acc[1] + part[1], acc[2] + part[2]


class Term:
    """A residual term of the cost (see the module). Subclasses implement the three methods."""

    def setup(self, m: PosedModel) -> None:
        """Register the rest vectors to pose and build index tensors (before ``m.build()``)."""

    def cost(self, ev: Evaluation) -> torch.Tensor:
        """The term's cost (B,) at ``ev``."""
        raise NotImplementedError

    def normal_eq(self, ev: Evaluation, acc: NormalEq) -> NormalEq:
        """``acc`` plus the term's ``J^T J``, ``J^T r`` and cost at ``ev``."""
        raise NotImplementedError


# --------------------------------------------------------------------------------------------
# The point term (with skinning) and the soft joints
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _feature_constants():
    """Fixed tensors of the point term (CPU, float64): feature indices fi, fk (22,) and the map
    L (43, 22) of per-segment feature sums to (6 x 6 block, gradient, cost). Ordinary tensors
    even when first called in inference mode (they are cached)."""
    with torch.inference_mode(False):
        return _build_feature_constants()


def _build_feature_constants():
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

    skew_idx = ((0, 1, 2, -1), (0, 2, 1, 1), (1, 0, 2, 1), (1, 2, 0, -1), (2, 0, 1, -1), (2, 1, 0, 1))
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
    for (i, k, v, sgn) in skew_idx:
        Hv[i, 3 + k, 1 + v] = sgn  # Hrt = skew(Sd)
        Hv[3 + k, i, 1 + v] = sgn  # its transpose
    for k in range(3):
        L[36 + k, col[(1 + cr[2 * k][0], 4 + cr[2 * k][1])]] = 1  # d x e
        L[36 + k, col[(1 + cr[2 * k + 1][0], 4 + cr[2 * k + 1][1])]] = -1
        L[39 + k, col[(0, 4 + k)]] = 1  # e
        L[42, col[(4 + k, 4 + k)]] = 1  # e.e
    return fi, fk, L


class PointTerm(Term):
    """H: model points to their targets (hull points, contour-ray feet), skinned when the model
    blends (``PosedModel(blend=)``). Always the first term of a solve.

    Args:
        w_point: the weight w_H of every pair.
    """

    def __init__(self, w_point: float = 1.0) -> None:
        self.w = w_point

    def setup(self, m: PosedModel) -> None:
        f64, dev, M, S = torch.float64, m.device, m.M, m.S
        self.m = m
        self.onehotT = torch.zeros(M, S, dtype=f64, device=dev).scatter_(1, m.labels[:, None], 1.0)
        self.ones = torch.ones(1, 1, M, dtype=f64, device=dev)
        fi, fk, L = _feature_constants()
        self.fi, self.fk, self.L = fi.to(dev), fk.to(dev), L.to(dev)
        self.eyeS = torch.eye(S, dtype=f64, device=dev)[:, None, :, None]  # (S, 1, S, 1)
        if m.blend:
            labels, b_seg, b_w = m.labels, m.b_seg, m.b_w
            self.a_w = 1.0 - b_w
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

    def rows(self, Y, src, in_order):
        """Posed points y (B, 3, P) and offsets d (B, 3, P) of the pairs' model points."""
        m = self.m
        if in_order:
            return Y[:, :, m.s_posed], Y[:, :, m.s_d]
        idx = src[:, None, :].expand(-1, 3, -1)
        return torch.gather(Y[:, :, m.s_posed], 2, idx), torch.gather(Y[:, :, m.s_d], 2, idx)

    def sum_of_squares(self, ev: Evaluation) -> torch.Tensor:
        """(B,) the pairs' weighted squared distances (without w_H)."""
        corr = ev.corr
        y, _ = self.rows(ev.Y, corr.src, corr.src.shape[1] == self.m.M)
        e = y - ev.tgt_t
        return ((e * e) * corr.weight[:, None, :]).sum((1, 2))

    def cost(self, ev: Evaluation) -> torch.Tensor:
        return self.w * self.sum_of_squares(ev)

    def normal_eq(self, ev: Evaluation, acc: NormalEq | None = None) -> NormalEq:
        """The point term's system (the first term: ``acc`` is None)."""
        m, Y, corr = self.m, ev.Y, ev.corr
        B, S = Y.shape[0], m.S
        f64 = torch.float64
        in_order = corr.src.shape[1] == m.M if ev.in_order is None else ev.in_order
        y, d = self.rows(Y, corr.src, in_order)
        P = y.shape[2]
        if in_order:
            ones, OHt = self.ones.expand(B, 1, P), self.onehotT
        else:
            seg = m.labels.index_select(0, corr.src.reshape(-1)).reshape(B, P, 1)
            ones = torch.ones(B, 1, P, dtype=f64, device=Y.device)
            OHt = torch.zeros(B, P, S, dtype=f64, device=Y.device).scatter_(2, seg, 1.0)
        e = y - ev.tgt_t
        pw = corr.weight if self.w == 1 else self.w * corr.weight  # (B, P)
        if m.blend:
            wa = self.a_w.index_select(0, corr.src.reshape(-1)).reshape(B, 1, P)
            ones, d0, d = wa, d, d * wa  # the first segment's Jacobian is (1 - w) [-skew(d), I]
        X = torch.cat([ones, d, e], 1)  # (B, 7, P): 1, d, e
        Xw = X * pw[:, None, :]
        F = X.index_select(1, self.fi) * Xw.index_select(1, self.fk)  # (B, 22, P)
        out = self.L @ (F @ OHt)  # (B, 43, S)
        JtJ = (out[:, :36].transpose(1, 2).reshape(B, S, 6, 1, 6) * self.eyeS).reshape(B, 6 * S, 6 * S)
        g = out[:, 36:42].transpose(1, 2).reshape(B, 6 * S)
        cost = out[:, 42].sum(-1)
        if m.blend:
            H2, g2 = self._blend_eq(Y, corr.src, e, pw, wa, d0)
            JtJ, g = JtJ + H2, g + g2
        return JtJ, g, cost

    def _blend_eq(self, Y, src, e, pw, wa, da):
        """What the skinned points add: the second segment's diagonal blocks and gradient, and the
        blocks that couple the two segments.

        A point posed ``(1 - w) y_a + w y_b`` has the Jacobian ``(1 - w) J_a`` and ``w J_b`` with
        ``J_s = [-skew(d_s), I]`` (d_s: its offset from segment s's posed centroid), so it adds
        ``w² J_b^T J_b`` and ``w J_b^T e`` to segment b and ``(1 - w) w J_a^T J_b`` to the (a, b)
        block.

        Args:
            src: (B, P) model point of each pair; e: (B, 3, P) residuals; pw: (B, P) pair weights;
            wa: (B, 1, P) the first segment's weight 1 - w; da: (B, 3, P) the first segment's offsets.

        Returns:
            JtJ (B, 6S, 6S) and gradient (B, 6S) contributions.
        """
        m = self.m
        B, S, P = e.shape[0], m.S, e.shape[2]
        f64 = e.dtype
        flat = src.reshape(-1)
        K = self.b_groups
        wb = m.b_w.index_select(0, flat).reshape(B, 1, P)
        idx = src[:, None, :].expand(-1, 3, -1)
        db = torch.gather(Y[:, :, m.s_d2], 2, idx)  # (B, 3, P)
        Xb = torch.cat([wb, db * wb, e], 1)
        F = Xb.index_select(1, self.fi) * (Xb * pw[:, None, :]).index_select(1, self.fk)  # (B, 22, P)
        w = pw[:, None, :] * wa * wb  # (B, 1, P): (1 - w) w
        wda = w * da
        feats = torch.cat([F, w, wda, w * db, (wda[:, :, None, :] * db[:, None, :, :]).reshape(B, 9, P)], 1)
        # one pass over the pairs: sums per (first, second) group; the second segment's sums follow
        gid = self.b_gid.index_select(0, flat).reshape(B, P, 1)
        OHg = torch.zeros(B, P, K + 1, dtype=f64, device=e.device).scatter_(2, gid, 1.0)
        sums = feats @ OHg  # (B, 22 + 16, K + 1)
        out = self.L @ (sums[:, :22] @ self.b_Gb)
        H = (out[:, :36].transpose(1, 2).reshape(B, S, 6, 1, 6) * self.eyeS).reshape(B, 6 * S, 6 * S)
        g = out[:, 36:42].transpose(1, 2).reshape(B, 6 * S)
        if K:
            sums = sums[:, 22:, :K].transpose(1, 2)  # (B, K, 16)
            sw, sa, sb = sums[..., 0], sums[..., 1:4], sums[..., 4:7]
            sab = sums[..., 7:16].reshape(B, K, 3, 3)  # sum w d_a d_b^T
            eye3 = torch.eye(3, dtype=f64, device=e.device)
            blk = torch.zeros(B, K, 6, 6, dtype=f64, device=e.device)
            tr = sab.diagonal(dim1=-2, dim2=-1).sum(-1)
            blk[..., :3, :3] = tr[..., None, None] * eye3 - sab.transpose(-1, -2)  # sum w ((d_a.d_b) I - d_b d_a^T)
            blk[..., :3, 3:] = skew(sa)
            blk[..., 3:, :3] = -skew(sb)
            blk[..., 3:, 3:] = sw[..., None, None] * eye3
            Cr = torch.einsum("ka,bkij,kc->baicj", self.b_Ea, blk, self.b_Eb).reshape(B, 6 * S, 6 * S)
            H = H + Cr + Cr.transpose(1, 2)
        return H, g


class JointTerm(Term):
    """G: the soft joints, each joint's two segment predictions pulled together.

    Args:
        jw: (J,) effective joint weights ``w_G * w_G[j]`` (float64).
    """

    def __init__(self, jw: torch.Tensor) -> None:
        self.jw = jw

    def setup(self, m: PosedModel) -> None:
        f64, dev, J, S, pairs = torch.float64, m.device, m.J, m.S, m.pairs
        self.m = m
        jr = torch.arange(J, device=dev)
        # rows of the dense (J * S) x 18 joint Jacobian table touched by each of the 2J predictions
        self.jrow = torch.cat([jr * S + pairs[:, 0], jr * S + pairs[:, 1]])
        self.sign = torch.cat([torch.ones(J, dtype=f64, device=dev), -torch.ones(J, dtype=f64, device=dev)])[:, None]
        self.wrow = self.jw.repeat_interleave(3)  # (3J,)

    def mismatch(self, Y) -> torch.Tensor:
        """(B, J, 3) proximal minus distal prediction of each joint."""
        pred, J = self.m.predictions(Y), self.m.J
        return pred[:, :J] - pred[:, J:]

    def cost(self, ev: Evaluation) -> torch.Tensor:
        r = self.mismatch(ev.Y)
        return (self.jw * (r * r).sum(-1)).sum(-1)

    def normal_eq(self, ev: Evaluation, acc: NormalEq) -> NormalEq:
        m, Y = self.m, ev.Y
        J, B = m.J, Y.shape[0]
        if not J:
            return acc
        JtJ, g, cost = acc
        pred = m.predictions(Y)
        Jd = m.joint_jacobian(Y[:, :, m.s_u].transpose(1, 2), self.jrow, self.sign)  # (B, 3J, 6S)
        r = (pred[:, :J] - pred[:, J:]).reshape(B, 3 * J, 1)
        JdW = (Jd * self.wrow[:, None]).transpose(1, 2)
        JtJ = torch.baddbmm(JtJ, JdW, Jd)
        g = torch.baddbmm(g[..., None], JdW, r)[..., 0]
        cost = cost + (self.wrow * r[..., 0] * r[..., 0]).sum(-1)
        return JtJ, g, cost


class AnchorTerm(Term):
    """Observed joint positions: both predictions of joint j pulled towards ``anchors[:, j]``.

    Args:
        anchors: (B, J, 3) observed joint positions (float64).
        weights: (B, J) their weights a_j >= 0 (0: not observed; float64).
    """

    def __init__(self, anchors: torch.Tensor, weights: torch.Tensor) -> None:
        self.anchors, self.weights = anchors, weights
        self.y2 = torch.cat([anchors, anchors], 1)  # (B, 2J, 3)
        self.w2 = torch.cat([weights, weights], 1)
        self.w6 = self.w2.repeat_interleave(3, dim=1)  # (B, 6J): one weight per residual row

    def setup(self, m: PosedModel) -> None:
        self.m = m
        self.arow = torch.arange(2 * m.J, device=m.device) * m.S + m.pc  # one row block per prediction

    def cost(self, ev: Evaluation) -> torch.Tensor:
        ra = self.m.predictions(ev.Y) - self.y2
        return (self.w2 * (ra * ra).sum(-1)).sum(-1)

    def normal_eq(self, ev: Evaluation, acc: NormalEq) -> NormalEq:
        m, Y = self.m, ev.Y
        B, J = Y.shape[0], m.J
        pred = m.predictions(Y)
        Ja = m.joint_jacobian(Y[:, :, m.s_u].transpose(1, 2), self.arow, None)  # (B, 6J, 6S)
        r = (pred - self.y2).reshape(B, 6 * J, 1)
        w = self.w6
        JaW = (Ja * w[..., None]).transpose(1, 2)
        return _add(acc, (JaW @ Ja, (JaW @ r)[..., 0], (w * r[..., 0] * r[..., 0]).sum(-1)))


class PriorTerm(Term):
    """A temporal prior on each segment's orientation: ``weight * sum_s |log(R_s R_s,prior^T)|^2``
    (radians squared). Gauss–Newton uses the first-order Jacobian (identity) of that residual;
    every step is still checked on the exact cost.

    Args:
        prior_R: (B, S, 3, 3) predicted rotations (float64).
        weight: per rad², in units of one point pair's squared metres.
    """

    def __init__(self, prior_R: torch.Tensor, weight: float) -> None:
        self.prior_R, self.weight = prior_R, weight

    def setup(self, m: PosedModel) -> None:
        S = m.S
        diag = torch.zeros(6 * S, dtype=torch.float64, device=m.device)
        diag.view(S, 6)[:, :3] = self.weight
        self.diag = torch.diag(diag)

    def residual(self, poses: torch.Tensor) -> torch.Tensor:
        """(B, S, 3) rotation vectors from the prior to ``poses``."""
        return roma.rotmat_to_rotvec(poses[..., :3, :3] @ self.prior_R.transpose(-1, -2))

    def cost(self, ev: Evaluation) -> torch.Tensor:
        return self.weight * (self.residual(ev.poses) ** 2).sum((-1, -2))

    def normal_eq(self, ev: Evaluation, acc: NormalEq) -> NormalEq:
        JtJ, g, cost = acc
        B, S = ev.poses.shape[:2]
        rr = self.residual(ev.poses)
        JtJ = JtJ + self.diag
        g = g + torch.cat([self.weight * rr, torch.zeros_like(rr)], -1).reshape(B, 6 * S)
        cost = cost + self.weight * (rr ** 2).sum((-1, -2))
        return JtJ, g, cost


class HingeTerm(Term):
    """Soft hinges: both segments of a hinge turn its rest axis alike (see the module).

    Args:
        pairs: (K, 2) long (proximal, distal) segments.
        axes: (K, 3) unit axes in rest coordinates (float64).
        weights: (K,) weights >= 0 (float64).
    """

    def __init__(self, pairs: torch.Tensor, axes: torch.Tensor, weights: torch.Tensor) -> None:
        self.pairs, self.axes, self.weights = pairs, axes, weights

    def setup(self, m: PosedModel) -> None:
        f64, dev, S = torch.float64, m.device, m.S
        self.m = m
        self.K = K = self.pairs.shape[0]
        hpc = torch.cat([self.pairs[:, 0], self.pairs[:, 1]])  # (2K,)
        self.s_axes = m.add(torch.cat([self.axes, self.axes]).to(f64), 0.0, hpc)
        kr = torch.arange(K, device=dev)
        self.hrow = torch.cat([kr * S + self.pairs[:, 0], kr * S + self.pairs[:, 1]])
        self.hsign = torch.cat([torch.ones(K, dtype=f64, device=dev), -torch.ones(K, dtype=f64, device=dev)])[:, None]
        self.hw = self.weights.to(f64).repeat_interleave(3)  # (3K,)

    def cost(self, ev: Evaluation) -> torch.Tensor:
        u = ev.Y[:, :, self.s_axes]
        r = u[:, :, :self.K] - u[:, :, self.K:]  # (B, 3, K)
        return (self.hw.view(self.K, 3).T * r * r).sum((1, 2))

    def normal_eq(self, ev: Evaluation, acc: NormalEq) -> NormalEq:
        Y, K = ev.Y, self.K
        B = Y.shape[0]
        u = Y[:, :, self.s_axes].transpose(1, 2)  # (B, 2K, 3)
        r = (u[:, :K] - u[:, K:]).reshape(B, 3 * K, 1)
        Jh = self.m.joint_jacobian(u, self.hrow, self.hsign, translation=False)  # (B, 3K, 6S)
        JhW = (Jh * self.hw[:, None]).transpose(1, 2)
        return _add(acc, (JhW @ Jh, (JhW @ r)[..., 0], (self.hw * r[..., 0] * r[..., 0]).sum(-1)))


class LimitTerm(Term):
    """One-sided joint limits ``sum_l w_l max(0, c_l - (R_p a_l) . (R_d b_l))^2`` (see the module).

    Args:
        pairs: (L, 2) long (proximal, distal) segments.
        axes_p: (L, 3) axes a in rest coordinates (turned by the proximal segment).
        axes_d: (L, 3) axes b in rest coordinates (turned by the distal segment).
        bounds: (L,) c.
        weights: (L,) w >= 0.
    """

    def __init__(self, pairs, axes_p, axes_d, bounds, weights) -> None:
        f64 = torch.float64
        self.pairs, self.axes_p, self.axes_d = pairs, axes_p, axes_d
        self.bounds, self.weights = bounds.to(f64), weights.to(f64)

    def setup(self, m: PosedModel) -> None:
        self.m = m
        self.L = self.pairs.shape[0]
        self.s_axes = m.add(torch.cat([self.axes_p, self.axes_d]).to(torch.float64), 0.0,
                            torch.cat([self.pairs[:, 0], self.pairs[:, 1]]))

    def parts(self, Y):
        """Posed axes ``u_p``, ``u_d`` (B, L, 3) and the residuals ``max(0, c - u_p . u_d)`` (B, L)."""
        u = Y[:, :, self.s_axes].transpose(1, 2)
        up, ud = u[:, :self.L], u[:, self.L:]
        return up, ud, (self.bounds - (up * ud).sum(-1)).clamp(min=0)

    def cost(self, ev: Evaluation) -> torch.Tensor:
        r = self.parts(ev.Y)[2]
        return (self.weights * r * r).sum(-1)

    def normal_eq(self, ev: Evaluation, acc: NormalEq) -> NormalEq:
        """With the increments of :func:`apply_increment`,
        ``d(u_p . u_d) = dr_p . (u_p x u_d) + dr_d . (u_d x u_p)``."""
        Y = ev.Y
        B, L, S = Y.shape[0], self.L, self.m.S
        up, ud, r = self.parts(Y)
        x = torch.linalg.cross(up, ud) * (r > 0).to(r.dtype)[..., None]  # (B, L, 3); 0 where inactive
        Jl = torch.zeros(B, L, S, 6, dtype=r.dtype, device=r.device)
        rows = torch.arange(L, device=r.device)
        Jl[:, rows, self.pairs[:, 0], :3] = -x
        Jl[:, rows, self.pairs[:, 1], :3] = x
        Jl = Jl.reshape(B, L, 6 * S)
        JlW = (Jl * self.weights[:, None]).transpose(1, 2)
        return _add(acc, (JlW @ Jl, (JlW @ r[..., None])[..., 0], (self.weights * r * r).sum(-1)))


def _dense_setup(poses, points, labels, pairs, joint_weights, centroids):
    """The dense references' pairs (J, 2), J, joint weights (J,) and posed centroids (B, S, 3)."""
    if centroids is None:
        centroids = segment_centroids(points, labels, poses.shape[1])
    pairs = pairs_tensor(pairs, poses.device)
    J = pairs.shape[0]
    return pairs, J, joint_weight_vector(1.0, joint_weights, J, poses), posed_centroids(poses, centroids)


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
    pairs, J, jw, centers = _dense_setup(poses, points, labels, pairs, joint_weights, centroids)
    new = apply_increment(poses, delta, centers)
    B = poses.shape[0]
    posed = transform_points(new, points, labels)
    y = gather_rows(posed, corr.src)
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
    pairs, J, jw, centers = _dense_setup(poses, points, labels, pairs, joint_weights, centroids)
    posed = transform_points(poses, points, labels)
    y = gather_rows(posed, corr.src)
    seg = labels.index_select(0, corr.src.reshape(-1)).reshape(corr.src.shape)  # (B, P)
    P = y.shape[1]
    d = y - gather_rows(centers, seg)
    sw = (w_H * corr.weight.to(poses.dtype)).sqrt()[..., None, None]
    eye = torch.eye(3, dtype=poses.dtype, device=poses.device).expand(B, P, 3, 3)
    blk = torch.cat([-skew(d), eye], dim=-1) * sw  # (B, P, 3, 6)
    Jp = torch.zeros(B, P, 3, S, 6, dtype=poses.dtype, device=poses.device)
    Jp.scatter_(3, seg[:, :, None, None, None].expand(B, P, 3, 1, 6), blk[:, :, :, None, :])
    a_p, a_c = joint_predictions(poses, joints, pairs)
    u_p = a_p - centers[:, pairs[:, 0]]
    u_c = a_c - centers[:, pairs[:, 1]]
    eyej = torch.eye(3, dtype=poses.dtype, device=poses.device).expand(B, J, 3, 3)
    sj = jw.sqrt()[None, :, None, None]
    Jj = torch.zeros(B, J, S, 3, 6, dtype=poses.dtype, device=poses.device)
    jr = torch.arange(J, device=poses.device)
    Jj[:, jr, pairs[:, 0]] += torch.cat([-skew(u_p), eyej], -1) * sj
    Jj[:, jr, pairs[:, 1]] -= torch.cat([-skew(u_c), eyej], -1) * sj
    Jj = Jj.transpose(2, 3)  # (B, J, 3, S, 6)
    return torch.cat([Jp.reshape(B, 3 * P, 6 * S), Jj.reshape(B, 3 * J, 6 * S)], dim=1)


# --------------------------------------------------------------------------------------------
# The terms evaluated alone (public functions, references for tests)
# --------------------------------------------------------------------------------------------


def normal_equations(
    poses: torch.Tensor,
    points: torch.Tensor,
    labels: torch.Tensor,
    corr: Correspondences,
    joints: torch.Tensor,
    pairs: torch.Tensor | None = None,
    w_point: float = 1.0,
    joint_weights: torch.Tensor | None = None,
    centroids: torch.Tensor | None = None,
    posed: torch.Tensor | None = None,
    blend: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> NormalEq:
    """Gauss–Newton system ``J^T J``, gradient ``J^T r`` and cost ``r^T r`` of the point and joint
    terms, block-assembled (the solver's own path).

    Equal to ``jacobian(...)`` / ``residuals(0, ...)`` products but without the dense Jacobian:
    each pair adds to one 6 x 6 diagonal block via per-segment sums, each joint to two diagonal
    and two off-diagonal blocks. Everything is accumulated in float64.

    Args: as :func:`jacobian`, plus ``posed`` (B, M, 3), the posed model points if already
        computed, and ``blend`` (skinned points, as :func:`~torchmocap.track.solver.solve_pose`).

    Returns:
        JtJ (B, 6S, 6S), Jtr (B, 6S) and cost (B,), all float64.
    """
    B, S = poses.shape[:2]
    f64 = torch.float64
    dev = poses.device
    if centroids is None:
        centroids = segment_centroids(points, labels, S)
    pairs = pairs_tensor(pairs, dev)
    J = pairs.shape[0]
    P64 = poses.to(f64)
    jw = joint_weight_vector(1.0, joint_weights, J, P64)
    m = PosedModel(points.to(f64), labels, joints, pairs, centroids, S, blend=blend)
    terms = [PointTerm(w_point), JointTerm(jw)]
    for t in terms:
        t.setup(m)
    m.build()
    Y = m.pose(P64)
    if posed is not None:
        Y = Y.clone()
        Y[:, :, m.s_posed] = posed.to(f64).transpose(1, 2)
    P = corr.src.shape[1]
    in_order = P == m.M and torch.equal(corr.src, torch.arange(P, device=dev).expand(B, P))
    c = Correspondences(corr.src, corr.tgt.to(f64), corr.weight.to(f64), corr.dist)
    e = Evaluation(P64, Y, c, c.tgt.transpose(1, 2), in_order)
    return terms[1].normal_eq(e, terms[0].normal_eq(e))


def anchor_terms(
    poses: torch.Tensor,
    joints: torch.Tensor,
    pairs: torch.Tensor,
    centroids: torch.Tensor,
    anchors: torch.Tensor,
    anchor_weights: torch.Tensor,
) -> NormalEq:
    """Gauss–Newton contributions of the anchor term (observed joint positions).

    ``A = sum_j a_j (||R_p q_j + t_p - y_j||^2 + ||R_c q_j + t_c - y_j||^2)``: both segments'
    predictions of joint j are pulled towards an observed position ``y_j`` (e.g. triangulated
    2D landmarks), with weight ``a_j`` (0: no observation). In the parameterisation of
    :func:`~torchmocap.track.geometry.apply_increment`.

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
    m = PosedModel(none, torch.zeros(0, dtype=torch.long, device=dev), joints, pairs, centroids, S)
    return _alone(poses, AnchorTerm(anchors.to(f64), anchor_weights.to(f64)), m)


def _images(poses: torch.Tensor, pairs: torch.Tensor, axes: torch.Tensor):
    a = axes.to(poses.dtype)
    u_p = torch.einsum("bkij,kj->bki", poses[:, pairs[:, 0], :3, :3], a)
    u_c = torch.einsum("bkij,kj->bki", poses[:, pairs[:, 1], :3, :3], a)
    return u_p, u_c


def hinge_cost(poses: torch.Tensor, pairs: torch.Tensor, axes: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The hinge term K (B,) at ``poses`` (dense reference of :class:`HingeTerm`).

    Args:
        poses: (B, S, 4, 4) world-from-rest segment poses.
        pairs: (K, 2) long (proximal, distal) segment of each hinge.
        axes: (K, 3) unit hinge axes in rest coordinates.
        weights: (K,) weights w_k >= 0.

    Returns:
        (B,) in the dtype of ``poses``.
    """
    u_p, u_c = _images(poses, pairs, axes)
    return (weights.to(poses.dtype) * ((u_p - u_c) ** 2).sum(-1)).sum(-1)


def _alone(poses: torch.Tensor, term: Term, m: PosedModel | None = None) -> NormalEq:
    """``term``'s system at ``poses`` (float64) on ``m``, by default a model without points or joints."""
    f64 = torch.float64
    B, S = poses.shape[:2]
    dev = poses.device
    zero = (torch.zeros(B, 6 * S, 6 * S, dtype=f64, device=dev), torch.zeros(B, 6 * S, dtype=f64, device=dev),
            torch.zeros(B, dtype=f64, device=dev))
    m = PosedModel.bare(S, dev) if m is None else m
    term.setup(m)
    m.build()
    P64 = poses.to(f64)
    return term.normal_eq(Evaluation(P64, m.pose(P64)), zero)


def hinge_terms(poses: torch.Tensor, pairs: torch.Tensor, axes: torch.Tensor,
                weights: torch.Tensor) -> NormalEq:
    """Gauss–Newton contributions of the hinge term: ``J^T J`` (B, 6S, 6S), ``J^T r`` (B, 6S)
    and the cost (B,), float64, in the parameterisation of
    :func:`~torchmocap.track.geometry.apply_increment` (per segment ``(dr, dt)``; the hinge
    touches only the rotations). The solver's own path (:class:`HingeTerm`), on a model without
    points or joints.

    Args: as :func:`hinge_cost`.
    """
    check_shape(poses, ["B", "S", "4", "4"], "poses")
    check_shape(pairs, ["K", "2"], "pairs")
    check_shape(axes, [str(pairs.shape[0]), "3"], "axes")
    f64, dev = torch.float64, poses.device
    return _alone(poses, HingeTerm(pairs.to(dev), axes.to(dev, f64), weights.to(dev, f64)))


def hinge_angles(poses: torch.Tensor, pairs: torch.Tensor, axes: torch.Tensor) -> torch.Tensor:
    """The angle (B, K) radians by which each hinge's axis is turned between its two segments
    (0 for a pure rotation about the axis)."""
    u_p, u_c = _images(poses, pairs, axes)
    cos = (u_p * u_c).sum(-1) / (u_p.norm(dim=-1) * u_c.norm(dim=-1))
    return torch.arccos(cos.clamp(-1.0, 1.0))


def limit_cost(poses: torch.Tensor, pairs: torch.Tensor, axes_p: torch.Tensor, axes_d: torch.Tensor,
               bounds: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The one-sided joint-limit term (B,) at ``poses`` (dense reference of :class:`LimitTerm`)::

        L = sum_l w_l max(0, c_l - (R_p a_l) . (R_d b_l))^2

    With ``a`` the proximal segment's anterior axis and ``b`` the distal segment's long axis, the
    dot product is the sine of the flexion angle (up to the joint's flexion sign), so the term
    is zero above a minimal flexion ``asin(c)`` and grows below it: a knee or an elbow that
    over-extends (:func:`model_limits` builds these from the config).

    Args:
        poses: (B, S, 4, 4) world-from-rest segment poses.
        pairs: (L, 2) long (proximal, distal) segments.
        axes_p: (L, 3) unit axes a in rest coordinates (turned by the proximal segment).
        axes_d: (L, 3) unit axes b in rest coordinates (turned by the distal segment).
        bounds: (L,) c.
        weights: (L,) w >= 0.

    Returns:
        (B,) in the dtype of ``poses``.
    """
    dt = poses.dtype
    up = torch.einsum("blij,lj->bli", poses[:, pairs[:, 0], :3, :3], axes_p.to(dt))
    ud = torch.einsum("blij,lj->bli", poses[:, pairs[:, 1], :3, :3], axes_d.to(dt))
    r = (bounds.to(dt) - (up * ud).sum(-1)).clamp(min=0)
    return (weights.to(dt) * r * r).sum(-1)


def limit_terms(poses: torch.Tensor, pairs: torch.Tensor, axes_p: torch.Tensor, axes_d: torch.Tensor,
                bounds: torch.Tensor, weights: torch.Tensor) -> NormalEq:
    """Gauss–Newton contributions of :func:`limit_cost`: ``J^T J`` (B, 6S, 6S), ``J^T r`` (B, 6S)
    and the cost (B,), float64 (the solver's own path, :class:`LimitTerm`, on a model without
    points or joints). Args: as :func:`limit_cost`."""
    check_shape(poses, ["B", "S", "4", "4"], "poses")
    check_shape(pairs, ["L", "2"], "pairs")
    f64, dev = torch.float64, poses.device
    return _alone(poses, LimitTerm(pairs.to(dev), *(x.to(dev, f64) for x in (axes_p, axes_d, bounds, weights))))


def model_hinges(rest_frames: torch.Tensor, terms) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """The soft hinges of ``track.terms`` (:class:`~torchmocap.track.options.TermOptions`):
    ``knee_hinge_weight``, ``elbow_hinge_weight`` and ``wrist_weight``, None when all are 0.

    A knee or elbow hinge ties the proximal segment's medio-lateral rest axis (column Y of its
    anatomical frame: the flexion axis); a wrist ties two axes of the forearm's frame (X and Y),
    which holds the whole relative rotation of the hand.

    Args:
        rest_frames: (S, 4, 4) the model's anatomical rest frames (their dtype and device are used).
        terms: the term options.

    Returns:
        (proximal, distal) segment pairs (K, 2), their rest axes (K, 3), the weights (K,); or None.
    """
    from ..names import SEGMENT_INDEX as si

    spec = [(terms.knee_hinge_weight, "thigh", "shank", (1,)), (terms.elbow_hinge_weight, "upper_arm", "forearm", (1,)),
            (terms.wrist_weight, "forearm", "hand", (0, 1))]
    rows = [([si[f"{side}_{p}"], si[f"{side}_{d}"]], k, w) for w, p, d, cols in spec if w > 0
            for side in ("left", "right") for k in cols]
    if not rows:
        return None
    dev = rest_frames.device
    pairs = torch.tensor([r for r, _, _ in rows], device=dev)
    cols = torch.tensor([k for _, k, _ in rows], device=dev)
    axes = rest_frames[pairs[:, 0], :3, :][torch.arange(len(rows), device=dev), :, cols]
    return pairs, axes, torch.tensor([float(w) for _, _, w in rows], dtype=rest_frames.dtype, device=dev)


def model_limits(rest_frames: torch.Tensor, terms) -> tuple[torch.Tensor, ...] | None:
    """The one-sided flexion limits of ``track.terms.limit_weight`` at the knees and elbows (None
    when 0): (proximal, distal) pairs (L, 2), the proximal segment's anterior rest axis (column X
    of its anatomical frame) times the joint's flexion sign (``torchmocap.kinematics``), the distal
    segment's long rest axis (column Z), the bounds ``sin(knee_min_flexion_deg)`` /
    ``sin(elbow_min_flexion_deg)``, the weights. The dot product of the two axes is the sine of the
    flexion angle.

    Args:
        rest_frames: (S, 4, 4) the model's anatomical rest frames (their dtype and device are used).
        terms: the term options (:class:`~torchmocap.track.options.TermOptions`).
    """
    from ..kinematics import FLEXION_SIGN
    from ..names import SEGMENT_INDEX as si

    if terms.limit_weight <= 0:
        return None
    spec = [("knee", "thigh", "shank", terms.knee_min_flexion_deg),
            ("elbow", "upper_arm", "forearm", terms.elbow_min_flexion_deg)]
    rows = [(si[f"{side}_{p}"], si[f"{side}_{d}"], FLEXION_SIGN[j], math.sin(math.radians(lo)))
            for j, p, d, lo in spec for side in ("left", "right")]
    dev, dt = rest_frames.device, rest_frames.dtype
    pairs = torch.tensor([[p, d] for p, d, _, _ in rows], device=dev)
    sign = torch.tensor([sg for _, _, sg, _ in rows], dtype=dt, device=dev)
    a = rest_frames[pairs[:, 0], :3, 0] * sign[:, None]
    b = rest_frames[pairs[:, 1], :3, 2]
    bounds = torch.tensor([lo for _, _, _, lo in rows], dtype=dt, device=dev)
    return pairs, a, b, bounds, torch.full_like(bounds, float(terms.limit_weight))
