"""The articulated ICP solve: batched Gauss–Newton / Levenberg–Marquardt over residual terms.

:func:`solve_pose` fits the model to B hull point sets at once. Every iteration pairs the posed
model points with the hull (and with the silhouette contour rays), sums the normal equations of
the residual terms (:mod:`torchmocap.track.terms`) and takes one damped step, solved in float64
with a Cholesky factorisation; a step is kept only when it lowers the cost for the current pairs.

With an exact backend (k-d tree, brute force) the model->hull neighbours are cached between
iterations and only re-queried for points that may have changed neighbour (a provable bound
from the three nearest hull points, ``track.solve.cache_nn``); late iterations re-query about
3 % of the points.

Everything that stays fixed during a solve (index tensors, the feature-to-block map, the joint
Jacobian layout) is built once (:class:`~torchmocap.track.geometry.PosedModel` and each term's
``setup``), and all posed quantities come from one matrix product per evaluated pose; the posed
points of an accepted step are reused by the next iteration.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import torch

from ..errors import ShapeError, check_shape
from ..names import NUM_SEGMENTS
from .correspond import (
    Correspondences,
    NearestNeighbor,
    NNCache,
    find_correspondences,
    locality_order,
    make_nn,
    ray_correspondences,
    ray_groups,
)
from .geometry import PosedModel, apply_increment, joint_weight_vector, pairs_tensor, segment_centroids
from .options import SolveOptions, TermOptions
from .terms import AnchorTerm, Evaluation, HingeTerm, JointTerm, LimitTerm, PointTerm, PriorTerm, Term

__all__ = ["PoseSolution", "solve_pose", "build_nn", "check_model"]


class PoseSolution(NamedTuple):
    """Result of :func:`solve_pose` (B samples).

    Attributes:
        poses: (B, S, 4, 4) world-from-rest segment transforms.
        converged: (B,) bool, before ``iterations`` the step fell below ``xtol``, the relative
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


def check_model(points, labels, joints, model_normals, num_segments):
    """Check a model's points (M, 3), labels (M,) long in [0, S), joints (J, 3) and normals (M, 3)."""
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


def build_nn(opt: SolveOptions, hull: torch.Tensor, lengths: torch.Tensor | None) -> NearestNeighbor:
    """The nearest-neighbour backend of ``opt.backend`` built on ``hull`` (B, N, 3)."""
    kw = {"voxel_size": opt.nn_voxel_size} if opt.backend == "voxel" else {}
    return make_nn(opt.backend, **kw).build(hull, lengths)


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
    options: SolveOptions | None = None,
    terms: TermOptions | None = None,
    nn: NearestNeighbor | None = None,
    anchors: torch.Tensor | None = None,
    anchor_weights: torch.Tensor | None = None,
    prior_poses: torch.Tensor | None = None,
    prior_weight: float = 0.0,
    hinges: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    limits: tuple[torch.Tensor, ...] | None = None,
    rays=None,
    blend: tuple[torch.Tensor, torch.Tensor] | None = None,
    hull_pair_weight: float = 1.0,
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
        joint_weights: (J,) per-joint weights multiplying the joint weight; default ones.
        pairs: (J, 2) (proximal, distal) segment of each joint; default ``JOINT_PAIRS``.
        options: :class:`~torchmocap.track.options.SolveOptions` (default: the run's defaults).
        terms: :class:`~torchmocap.track.options.TermOptions`: ``w_point``, the joint weight
            (``w_joint``, or ``hard_joint_weight`` with ``hard_joints``), ``silhouette_weight``
            and ``ray_min_cos`` are used here (the hinges and limits come as tensors, below).
        nn: a backend already built on ``hull`` / ``lengths`` (skips the build); default a new
            ``options.backend`` backend.
        anchors: (B, J, 3) observed joint positions (e.g. triangulated landmarks), optional:
            adds the anchor term (:class:`~torchmocap.track.terms.AnchorTerm`).
        anchor_weights: (B, J) weights of the anchors (0: not observed); required with
            ``anchors``.
        prior_poses: (B, S, 4, 4) predicted poses (e.g. from the previous frames), optional:
            adds the temporal prior on each segment's orientation
            (:class:`~torchmocap.track.terms.PriorTerm`), which holds what the points leave free
            (a limb's twist about its long axis).
        prior_weight: its weight (per rad², in units of one point pair's squared metres).
        hinges: soft hinges ``(pairs (K, 2) long, axes (K, 3) rest coordinates, weights (K,))``,
            optional (:class:`~torchmocap.track.terms.HingeTerm`; e.g. the knees, which the
            surface lets twist).
        limits: one-sided joint limits ``(pairs (L, 2) long, proximal axes a (L, 3), distal
            axes b (L, 3), bounds c (L,), weights w (L,))``, axes in rest coordinates, optional
            (:class:`~torchmocap.track.terms.LimitTerm`; e.g. a knee that must not over-extend).
        rays: :class:`torchmocap.contours.ContourRays` with batch B, optional (needs
            ``model_normals``): every ray is paired with the posed model point that grazes it
            (:func:`torchmocap.track.correspond.ray_correspondences`, gated at
            ``options.max_distance``), weighted ``terms.silhouette_weight``; these pairs join the
            point term.
        blend: skinned model points ``(second segments (M,) long, weights w (M,))``, optional:
            point m moves as ``(1 - w_m) T_{labels[m]} x_m + w_m T_{second[m]} x_m``, linear
            blend skinning over its two heaviest segments (``w = 0``: rigid), and pulls on both
            segments (the Gauss–Newton system gets the blocks that couple them).
        hull_pair_weight: with ``options.symmetric``: weight of each hull -> model pair (e.g. the
            stride of a thinned hull, so that the pairs pull as hard as the whole hull's).

    Returns:
        :class:`PoseSolution`; poses in ``points.dtype`` on ``hull.device``.
    """
    # The solver's tensors are intermediate values that nothing differentiates: inference mode
    # skips the autograd bookkeeping of its ~2000 small ops per frame (about 10 % faster on the
    # CPU). The returned tensors are cloned out of it (ordinary tensors).
    args = dict(locals())
    with torch.inference_mode():
        sol = _Solve(**args).run()
    return PoseSolution(*(x.clone() for x in sol))


class _Solve:
    """One :func:`solve_pose` (its body, run in inference mode): the checks and casts, the model
    and its terms (``__init__``), the correspondence search, the objective and the damped
    Gauss–Newton loop."""

    def __init__(self, points, labels, joints, hull, lengths, init_poses, *, model_normals, hull_normals,
                 joint_weights, pairs, options, terms, nn, anchors, anchor_weights, prior_poses, prior_weight,
                 hinges, limits, rays, blend, hull_pair_weight):
        self.opt = opt = options or SolveOptions()
        to = terms or TermOptions()
        check_shape(hull, ["B", "N", "3"], "hull")
        self.hull, self.lengths, self.hull_normals = hull, lengths, hull_normals
        self.B = B = hull.shape[0]
        self.dev = dev = hull.device
        self.S = S = NUM_SEGMENTS if init_poses is None else init_poses.shape[1]
        f64 = torch.float64
        self.out_dtype = points.dtype
        points, labels, joints = points.to(dev), labels.to(dev), joints.to(dev)
        check_model(points, labels, joints, model_normals, S)
        pairs_t = pairs_tensor(pairs, dev)
        if pairs_t.shape[0] != joints.shape[0]:
            raise ShapeError(f"joints: expected ({pairs_t.shape[0]}, 3) for {pairs_t.shape[0]} joint pairs, got {tuple(joints.shape)}")
        self.poses = self._start(init_poses)
        if hull_normals is not None:
            check_shape(hull_normals, ["B", "N", "3"], "hull_normals")
        # Internal order: by segment, then along a coarse spatial grid, so that successive queries
        # are near each other (cache-friendlier k-d tree queries); no output depends on this order.
        order = locality_order(points, labels)
        points, labels = points[order], labels[order]
        if blend is not None:
            check_shape(blend[0], [str(order.shape[0])], "blend second segments")
            check_shape(blend[1], [str(order.shape[0])], "blend weights")
            blend = (blend[0].to(dev)[order], blend[1].to(device=dev, dtype=f64)[order])
        if model_normals is not None:
            model_normals = model_normals.to(dev)[order]
        P64 = points.to(f64)
        self.J = J = joints.shape[0]
        jw = joint_weight_vector(to.joint_weight, joint_weights, J, P64)
        centroids = segment_centroids(P64, labels, S)
        self.mn = None if model_normals is None else model_normals.to(device=dev, dtype=f64)
        self.min_cos = opt.min_normal_cos
        self.nn = build_nn(opt, hull, lengths) if nn is None else nn
        self.cache = NNCache() if (opt.cache_nn and hasattr(self.nn, "queryk")) else None
        self.hull_pair_weight = hull_pair_weight
        self.ray_weight, self.ray_min_cos = to.silhouette_weight, to.ray_min_cos
        self.rays = rays if rays is not None and self.ray_weight > 0 else None
        if self.rays is not None:
            if self.mn is None:
                raise ShapeError("rays: need model_normals (a ray pairs with a model point whose normal faces across it)")
            check_shape(rays.dirs, [str(B), "R", "3"], "rays.dirs")
            self.groups = ray_groups(rays, f64)  # the same for every correspondence search
        self.m = m = PosedModel(P64, labels, joints, pairs_t, centroids, S, self.mn, blend)
        self.M = P64.shape[0]
        self.point, self.joint = PointTerm(to.w_point), JointTerm(jw)
        self.terms: list[Term] = [self.point, self.joint] + self._extra_terms(
            anchors, anchor_weights, prior_poses, prior_weight, hinges, limits)
        for t in self.terms:
            t.setup(m)
        m.build()

    def _start(self, init_poses):
        """(B, S, 4, 4) float64 start poses (identity without ``init_poses``)."""
        B, S, dev = self.B, self.S, self.dev
        if init_poses is None:
            return torch.eye(4, dtype=torch.float64, device=dev).expand(B, S, 4, 4).clone()
        check_shape(init_poses, ["B", "S", "4", "4"], "init_poses")
        if init_poses.shape[0] != B:
            raise ShapeError(f"init_poses: expected batch {B} to match hull, got {init_poses.shape[0]}")
        if not torch.isfinite(init_poses).all():
            bad = (~torch.isfinite(init_poses)).flatten(1).any(1).nonzero().flatten().tolist()
            raise ValueError(f"init_poses: non-finite values in samples {bad}")
        return init_poses.to(device=dev, dtype=torch.float64).clone()

    def _extra_terms(self, anchors, anchor_weights, prior_poses, prior_weight, hinges, limits) -> list[Term]:
        """The optional terms, checked and cast to float64, in the order the cost sums them."""
        B, S, J, dev, f64 = self.B, self.S, self.J, self.dev, torch.float64
        out: list[Term] = []
        if anchors is not None:
            check_shape(anchors, [str(B), str(J), "3"], "anchors")
            if anchor_weights is None:
                raise ShapeError("anchor_weights: required with anchors")
            check_shape(anchor_weights, [str(B), str(J)], "anchor_weights")
            anchors = anchors.to(device=dev, dtype=f64)
            anchor_weights = anchor_weights.to(device=dev, dtype=f64)
            if not (torch.isfinite(anchors).all() and torch.isfinite(anchor_weights).all() and (anchor_weights >= 0).all()):
                raise ValueError("anchors / anchor_weights: expected finite positions and finite weights >= 0")
            out.append(AnchorTerm(anchors, anchor_weights))
        if prior_poses is not None and prior_weight > 0:
            check_shape(prior_poses, [str(B), str(S), "4", "4"], "prior_poses")
            out.append(PriorTerm(prior_poses[..., :3, :3].to(device=dev, dtype=f64), prior_weight))
        if hinges is not None:
            h_pairs, h_axes, h_w = hinges
            check_shape(h_pairs, ["K", "2"], "hinges pairs")
            check_shape(h_axes, [str(h_pairs.shape[0]), "3"], "hinges axes")
            check_shape(h_w, [str(h_pairs.shape[0])], "hinges weights")
            out.append(HingeTerm(h_pairs.to(dev).long(), h_axes.to(device=dev, dtype=f64), h_w.to(device=dev, dtype=f64)))
        if limits is not None:
            l_pairs = limits[0]
            check_shape(l_pairs, ["L", "2"], "limits pairs")
            nl = str(l_pairs.shape[0])
            check_shape(limits[1], [nl, "3"], "limits proximal axes")
            check_shape(limits[2], [nl, "3"], "limits distal axes")
            check_shape(limits[3], [nl], "limits bounds")
            check_shape(limits[4], [nl], "limits weights")
            out.append(LimitTerm(l_pairs.to(dev).long(), *(x.to(device=dev, dtype=f64) for x in limits[1:])))
        return out

    # ---------------------------------------------------------------- pairs and cost
    def correspond(self, p, Y=None):
        """Posed vectors (B, 3, C), correspondences (float64) and their targets (B, 3, P) at ``p``."""
        m, opt, f64, M = self.m, self.opt, torch.float64, self.M
        if Y is None:
            Y = m.pose(p)
        hull = self.hull
        normals = None if self.mn is None else Y[:, :, m.s_normals].transpose(1, 2)
        q = Y[:, :, m.s_posed].transpose(1, 2).to(hull.dtype, memory_format=torch.contiguous_format)
        if not q.is_contiguous():
            q = q.contiguous()
        m2h = None if self.cache is None else self.cache.lookup(self.nn, q, hull)
        corr = find_correspondences(
            q, hull, self.nn, self.lengths, normals, self.hull_normals,
            opt.max_distance, self.min_cos, opt.symmetric, m2h=m2h,
        )
        w = corr.weight.to(f64)
        if opt.symmetric and self.hull_pair_weight != 1.0:
            w = torch.cat([w[:, :M], w[:, M:] * self.hull_pair_weight], 1)
        corr = Correspondences(corr.src, corr.tgt.to(f64), w, corr.dist)
        if self.rays is not None:
            rc = ray_correspondences(Y[:, :, m.s_posed].transpose(1, 2), normals, self.rays,
                                     opt.max_distance, self.ray_min_cos, groups=self.groups)
            corr = Correspondences(torch.cat([corr.src, rc.src], 1), torch.cat([corr.tgt, rc.tgt.to(f64)], 1),
                                   torch.cat([corr.weight, rc.weight.to(f64) * self.ray_weight], 1),
                                   torch.cat([corr.dist, rc.dist.to(corr.dist.dtype)], 1))
        return Y, corr, corr.tgt.transpose(1, 2)

    def objective(self, p, corr, tgt_t, Y=None):
        """F (B,), point sum of squares (B,) and :meth:`PosedModel.pose` (B, 3, C) at poses ``p``."""
        if Y is None:
            Y = self.m.pose(p)
        ev = Evaluation(p, Y, corr, tgt_t)
        pts = self.point.sum_of_squares(ev)
        c = self.point.w * pts
        for t in self.terms[1:]:
            c = c + t.cost(ev)
        return c, pts, Y

    def system(self, p, Y, corr, tgt_t):
        """The Gauss–Newton system: every term's ``J^T J``, ``J^T r`` and cost, summed."""
        ev = Evaluation(p, Y, corr, tgt_t)
        acc = None
        for t in self.terms:
            acc = t.normal_eq(ev, acc)
        return acc

    def track_best(self, p, cost, corr):
        """Keep the best iterate by cost per kept pair (comparable when rejection changes the pair
        count); returns that score (B,)."""
        score = cost / corr.weight.sum(-1).clamp(min=1)
        score = torch.where(torch.isfinite(score), score, torch.full_like(score, math.inf))
        if self.start_score is None:
            self.start_score = score.clone()
        better = score < self.best_score
        if bool(better.all()):
            self.best_score, self.best_poses = score, p
        else:
            self.best_score = torch.where(better, score, self.best_score)
            self.best_poses = torch.where(better[:, None, None, None], p, self.best_poses)
        return score

    # ---------------------------------------------------------------- the loop
    def run(self) -> PoseSolution:
        B, dev, f64, opt = self.B, self.dev, torch.float64, self.opt
        self.lam = torch.full((B,), float(opt.damping), dtype=f64, device=dev)
        self.converged = torch.zeros(B, dtype=torch.bool, device=dev)
        self.diverged = torch.zeros(B, dtype=torch.bool, device=dev)
        self.iterations = torch.zeros(B, dtype=torch.long, device=dev)
        self.best_score = torch.full((B,), math.inf, dtype=f64, device=dev)
        self.best_poses = self.poses.clone()
        self.start_score = None
        self.eye = torch.eye(6 * self.S, dtype=f64, device=dev)
        Y = None  # posed vectors at ``poses`` when known
        for _ in range(opt.iterations):
            Y, active = self._iteration(Y)
            if not active:
                break
        return self._finish(Y)

    def _iteration(self, Y):
        """One correspondence search and one damped step; returns the posed vectors at the new
        poses and whether any sample was still active."""
        B, S, dev, f64, opt = self.B, self.S, self.dev, torch.float64, self.opt
        poses = self.poses
        Y, corr, tgt_t = self.correspond(poses, Y)
        JtJ, g, cost = self.system(poses, Y, corr, tgt_t)
        finite = torch.isfinite(cost) & torch.isfinite(g).all(-1) & torch.isfinite(JtJ).flatten(1).all(-1)
        self.diverged |= ~finite
        self.track_best(poses, cost, corr)
        active = ~self.converged & ~self.diverged
        if not active.any():
            return Y, False
        if not bool(finite.all()):
            JtJ = torch.where(finite[:, None, None], JtJ, self.eye)
            g = torch.where(finite[:, None], g, torch.zeros_like(g))
        diag = JtJ.diagonal(dim1=-2, dim2=-1)
        floor = 1e-9 * diag.mean(-1, keepdim=True).clamp(min=1e-12)
        dfl = diag + floor
        centers = self.m.centers(Y)
        done = ~active
        step = torch.zeros(B, dtype=f64, device=dev)
        new_cost = cost.clone()
        lam = self.lam
        for _trial in range(opt.max_trials):
            A = JtJ.clone()
            A.diagonal(dim1=-2, dim2=-1).add_(lam[:, None] * dfl)
            L, info = torch.linalg.cholesky_ex(A)
            ok_chol = info == 0
            all_chol = bool(ok_chol.all())
            if not all_chol:
                L = torch.where(ok_chol[:, None, None], L, self.eye)
            delta = -torch.cholesky_solve(g[..., None], L)[..., 0]
            if not all_chol:
                delta = torch.where(ok_chol[:, None], delta, torch.zeros_like(delta))
            cand = apply_increment(poses, delta.reshape(B, S, 6), centers)
            c_new, _, Y_new = self.objective(cand, corr, tgt_t)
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
        self.iterations = self.iterations + active.long()
        stuck = active & ~done  # no damping gave a decrease: a minimum for these pairs
        small = active & done & ((step < opt.xtol) | ((cost - new_cost) <= opt.ftol * cost.abs()))
        self.converged = self.converged | stuck | small
        self.lam = torch.where(stuck, torch.full_like(lam, opt.damping), lam)
        self.poses = poses
        return Y, True

    def _finish(self, Y) -> PoseSolution:
        """Final evaluation with fresh correspondences (and the best iterate for diverged samples)."""
        poses, J = self.poses, self.J
        Y, corr, tgt_t = self.correspond(poses, Y)
        cost, pts, _ = self.objective(poses, corr, tgt_t, Y)
        score = self.track_best(poses, cost, corr)
        diverged = self.diverged | ~torch.isfinite(cost)
        # A solve whose final cost per pair rose markedly above its start went astray.
        diverged |= score > 1.5 * self.start_score + 1e-30
        if bool(diverged.any()):
            poses = torch.where(diverged[:, None, None, None], self.best_poses, poses)
            Y, corr, tgt_t = self.correspond(poses)
            cost, pts, Y = self.objective(poses, corr, tgt_t)
        n_pairs = corr.weight.sum(-1)
        rms = torch.where(n_pairs > 0, (pts / n_pairs.clamp(min=1)).clamp(min=0).sqrt(), torch.full_like(pts, math.inf))
        pred = self.m.predictions(Y)
        mismatch = (pred[:, :J] - pred[:, J:]).norm(dim=-1)
        out = self.out_dtype
        return PoseSolution(
            poses=poses.to(out),
            converged=self.converged & ~diverged,
            iterations=self.iterations,
            rms=rms.to(out),
            joint_mismatch=mismatch.to(out),
            cost=cost.to(out),
            num_pairs=n_pairs.round().long(),
            diverged=diverged,
        )
