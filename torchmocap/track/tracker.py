"""Tracking a body model through a hull sequence: first-frame start, per-frame solves, results.

:class:`Tracker` is a thin loop over :func:`~torchmocap.track.solver.solve_pose`. The first frame
starts from a rough alignment: the heading from the hull's centre-of-volume trajectory, or, when
the subject does not travel, a batch of yaw hypotheses solved at once (or from given start poses,
e.g. 2D landmarks); a coarse stage with nearly hard joints widens the basin. Every later frame
starts from a constant-velocity prediction of the two before it, through an optional coarse
stage of its own. The soft poses are then made a consistent chain
(:func:`~torchmocap.track.chain.consistent_chain`).
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import NamedTuple

import roma
import torch

from ..errors import ShapeError, check_shape
from ..names import NUM_SEGMENTS
from .chain import consistent_chain
from .correspond import valid_mask
from .geometry import joint_predictions
from .options import TrackOptions
from .solver import PoseSolution, build_nn, check_model, solve_pose
from .start import angle_between, fit_score, headings, pick_candidates

__all__ = ["Tracker", "TrackResult", "centroid_alignment", "yaw_hypotheses", "heading_from_trajectory"]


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
        start: how the first frame was started (None with ``warm_start`` or ``first_pose``):
            ``frame``, ``candidates`` (source, heading and :func:`~torchmocap.track.start.fit_score`
            of each start after the screening stage, or after the first frame's solve when there
            are at most two), ``kept`` (the ones followed), ``chosen``, ``heading_deg``,
            ``window`` (frames followed), ``margin`` (relative gap of the mean scores; None with
            one candidate kept), ``mean_score_mm2`` and ``decided`` (fit, start pose, trajectory
            or ambiguous).
    """

    poses: torch.Tensor
    soft_poses: torch.Tensor
    joint_centers: torch.Tensor
    joint_mismatch: torch.Tensor
    rms: torch.Tensor
    valid: torch.Tensor
    iterations: torch.Tensor
    warnings: list[str]
    start: dict | None = None


def _thin_hull(hull, lengths, normals, keep: int):
    """Every k-th real point of a one-frame hull (1, N, 3) (and its normals), so that at most
    ``keep`` remain (``keep`` <= 0: unchanged), and the ratio of real points to kept ones."""
    n = hull.shape[1] if lengths is None else int(lengths[0])
    if keep <= 0 or n <= keep:
        return hull, lengths, normals, 1.0
    idx = torch.arange(0, n, math.ceil(n / keep), device=hull.device)
    out_len = torch.full((1,), idx.numel(), dtype=torch.long if lengths is None else lengths.dtype, device=hull.device)
    return hull[:, idx], out_len, None if normals is None else normals[:, idx], n / idx.numel()


def _frame_inputs(f, hull, lengths, hull_normals, anchors, anchor_weights, rays):
    """Frame ``f``'s one-frame hull, lengths, normals, anchors (points, weights) and contour rays."""
    L = None if lengths is None else lengths[f:f + 1]
    Hn = None if hull_normals is None else hull_normals[f:f + 1]
    A = None if anchors is None else (anchors[f:f + 1].to(hull.device), anchor_weights[f:f + 1].to(hull.device))
    return hull[f:f + 1], L, Hn, A, None if rays is None else rays.frame(f)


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
        options: :class:`~torchmocap.track.options.TrackOptions` (``solve``, ``terms``,
            ``first_frame`` and ``frames`` are used here); default the run's defaults.
        hinges: soft hinges for every solve (``hinges`` of :func:`solve_pose`), optional.
        limits: joint limits for every solve (``limits`` of :func:`solve_pose`), optional.
        blend: skinned points for every solve (``blend`` of :func:`solve_pose`), optional.
        model_forward: the model's facing direction in its rest pose (world frame).
    """

    def __init__(
        self,
        points: torch.Tensor,
        labels: torch.Tensor,
        joints: torch.Tensor,
        normals: torch.Tensor | None = None,
        joint_weights: torch.Tensor | None = None,
        options: TrackOptions | None = None,
        hinges: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
        limits: tuple[torch.Tensor, ...] | None = None,
        blend: tuple[torch.Tensor, torch.Tensor] | None = None,
        model_forward: tuple[float, float, float] = (1.0, 0.0, 0.0),
    ) -> None:
        self.options = options or TrackOptions()
        self.hinges = hinges
        self.limits = limits
        self.blend = blend
        self.model_forward = model_forward
        check_model(points, labels, joints, normals, NUM_SEGMENTS)
        self.points, self.labels, self.joints = points, labels, joints
        self.normals, self.joint_weights = normals, joint_weights

    def _solve(self, hull, lengths, normals, init, iterations, symmetric=None, anchors=None,
               prior_poses=None, prior_weight=0.0, nn=None, rays=None, terms=None, hull_pair_weight=1.0,
               **changes):
        """One :func:`solve_pose` with the tracker's model (and hinges), ``iterations`` and the
        solve options ``changes``; a one-frame hull (and its lengths, normals, anchors) is shared by
        the K starts of ``init``; ``nn``: a backend already built on it (:meth:`_hull_nn`), optional;
        ``terms``: other term options (default the tracker's)."""
        opt = replace(self.options.solve, iterations=iterations, **changes)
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
            joint_weights=self.joint_weights, options=opt, terms=terms or self.options.terms,
            anchors=y, anchor_weights=w, prior_poses=prior_poses, prior_weight=prior_weight,
            hinges=self.hinges, limits=self.limits, nn=nn, rays=rays, blend=self.blend,
            hull_pair_weight=hull_pair_weight,
        )

    def _hull_nn(self, hull, lengths, K: int):
        """The nearest-neighbour backend :func:`solve_pose` would build on a one-frame hull shared
        by K starts, built once for several solves of the frame."""
        return build_nn(self.options.solve, hull.expand(K, -1, -1), None if lengths is None else lengths.expand(K))

    def _coarse(self, hull, lengths, normals, init, iterations, distance, anchors=None, **changes):
        """The coarse stage from ``init``: joints at least ``first_frame.coarse_joint_weight``
        (nearly rigid), both matching directions, a ``distance`` gate and no normal test (a wide
        basin); returns its poses, the start of the regular soft-joint solve."""
        t = self.options.terms
        terms = replace(t, w_joint=max(t.joint_weight, self.options.first_frame.coarse_joint_weight), hard_joints=False)
        return self._solve(hull, lengths, normals, init, iterations, True, anchors=anchors, terms=terms,
                           max_distance=distance, max_normal_angle_deg=None, **changes).poses

    def _first_start(self, f, centers, usable, start_poses, warnings):
        """(K, S, 4, 4) the first frame's candidate starts and their sources (K names): the given
        start pose (never trusted alone), the heading of the centre trajectory and
        ``heading_hypotheses`` yaws, as ``first_frame.init`` says
        (:class:`~torchmocap.track.options.FirstFrameOptions`)."""
        ff = self.options.first_frame
        dt, dev = self.points.dtype, centers.device
        fwd = torch.as_tensor(self.model_forward, dtype=dt)
        model_heading = math.atan2(float(fwd[1]), float(fwd[0]))
        yaws, sources = [], []
        if ff.init in ("auto", "centroid"):
            heading = heading_from_trajectory(centers, usable, ff.min_travel)
            if heading is not None:
                yaws.append(heading - model_heading)
                sources.append("trajectory")
            elif ff.init == "centroid":
                warnings.append(f"frame {f}: centre moved < {ff.min_travel} m, heading from {ff.heading_hypotheses} hypotheses")
        if ff.init != "centroid" or not yaws:
            hyp = yaw_hypotheses(ff.heading_hypotheses, centers)
            yaws += hyp.tolist()
            sources += [f"yaw {math.degrees(float(y)):.0f}" for y in hyp]
        init = centroid_alignment(self.points.mean(0).to(dev), centers[f].expand(len(yaws), 3),
                                  torch.tensor(yaws, dtype=dt, device=dev))
        if start_poses is not None:
            if ff.init == "landmarks":  # the landmarks' start, with their anchors in every frame
                return start_poses[f][None], ["start pose"]
            init = torch.cat([start_poses[f][None], init])
            sources = ["start pose"] + sources
        return init, sources

    def _score(self, poses, hull, lengths, f) -> torch.Tensor:
        """(K,) :func:`~torchmocap.track.start.fit_score` of poses (K, S, 4, 4) in frame ``f``."""
        n = hull.shape[1] if lengths is None else int(lengths[f])
        return fit_score(self.points, self.labels, poses, hull[f, :n], self.options.first_frame.score_distance)

    def _start_window(self, f0, hull, lengths, hull_normals, centers, usable, start_poses, anchors, anchor_weights,
                      rays, restart, warnings):
        """The first tracked frames: the candidate starts of frame ``f0`` solved as one batch, the best
        one and the best one facing the other way followed over ``first_frame.window`` frames, the
        lower mean :func:`~torchmocap.track.start.fit_score` kept.

        Returns the kept candidate's solutions of frames ``f0, f0 + 1, ...`` (a list of one-sample
        :class:`PoseSolution`) and the start record (:attr:`TrackResult.start`)."""
        ff = self.options.first_frame
        T = hull.shape[0]

        def frame_inputs(f):
            return _frame_inputs(f, hull, lengths, hull_normals, anchors, anchor_weights, rays)

        init, sources = self._first_start(f0, centers, usable, start_poses, warnings)
        H1, L, Hn, A, rf = frame_inputs(f0)
        if init.shape[0] > 2 and ff.coarse_iterations > 0:
            # screen the candidates with the coarse stage alone, on a thinned hull; the two kept
            # ones then get the first frame's full solve
            Hc, Lc, Hnc, stride = _thin_hull(H1, L, Hn, ff.screen_points)
            screened = self._coarse(Hc, Lc, Hnc, init, ff.coarse_iterations, self._first_gate(), anchors=A,
                                    hull_pair_weight=stride)
            score = self._score(screened, hull, lengths, f0)
            head = headings(screened, self.model_forward)
            keep = pick_candidates(score, head)
            sol = self._solve(H1, L, Hn, screened[keep], ff.iterations, self.options.solve.symmetric or ff.symmetric,
                              anchors=A, rays=rf)
            idx = list(range(len(keep)))
            s0 = self._score(sol.poses, hull, lengths, f0)
        else:
            sol = self._first_frame(H1, L, Hn, init, A, rf)
            score = self._score(sol.poses, hull, lengths, f0)
            head = headings(sol.poses, self.model_forward)
            keep = idx = pick_candidates(torch.where(sol.diverged, torch.full_like(score, math.inf), score), head)
            s0 = score[idx]
        record = {
            "frame": int(f0),
            "candidates": [{"source": s, "heading_deg": round(math.degrees(float(h)), 1),
                            "score_mm2": round(1e6 * float(c), 2) if math.isfinite(float(c)) else None}
                           for s, h, c in zip(sources, head, score)],
        }
        runs = [[PoseSolution(*(x[i:i + 1] for x in sol))] for i in idx]
        totals = [math.inf if bool(sol.diverged[i]) else float(s0[n]) for n, i in enumerate(idx)]

        def margin():
            m = [t / len(r) for t, r in zip(totals, runs)]
            lo, hi = min(m), max(m)
            return (hi - lo) / max(lo, 1e-6) if math.isfinite(hi) else math.inf  # scores below 1 mm^2 are alike

        f = f0 + 1
        while len(runs) > 1 and margin() < ff.decisive_margin and f < min(T, f0 + ff.window) and bool(usable[f]):
            H1, L, Hn, A, rf = frame_inputs(f)
            for i, run in enumerate(runs):
                prev = run[-1].poses[0]
                prev2 = run[-2].poses[0] if len(run) > 1 else None
                s = _best_of(self._next_frame(H1, L, Hn, prev, prev2, start_poses[f] if restart else None, A, rf))
                run.append(s)
                bad = bool(s.diverged[0]) or not bool(torch.isfinite(s.poses).all())
                totals[i] += math.inf if bad else float(self._score(s.poses, hull, lengths, f)[0])
            f += 1
        means = [t / len(r) for t, r in zip(totals, runs)]
        best = min(range(len(runs)), key=lambda i: means[i])
        m = margin() if len(runs) > 1 else math.inf
        decided = "fit"
        h = [float(headings(r[0].poses, self.model_forward)[0]) for r in runs]
        if len(runs) > 1 and m < ff.decisive_margin and sources[0] == "start pose":
            # not decided by the fit: a start pose (e.g. from 2D landmarks, which tell front from
            # back by the face) votes for the kept candidate facing its way
            h0 = float(headings(init[:1], self.model_forward)[0])
            near = [angle_between(x, h0) < math.pi / 2 for x in h]
            if sum(near) == 1:
                best, decided = near.index(True), "start pose"
        if len(runs) > 1 and m < ff.min_margin and decided == "fit":
            decided = "ambiguous"
            heading = heading_from_trajectory(centers, usable, ff.min_travel)
            if heading is not None:
                near = [angle_between(x, heading) < math.pi / 2 for x in h]
                if sum(near) == 1:
                    best, decided = near.index(True), "trajectory"
        record.update(
            kept=[sources[k] for k in keep], chosen=sources[keep[best]],
            heading_deg=round(math.degrees(h[best]), 1),
            window=len(runs[best]), margin=None if not math.isfinite(m) else round(m, 4),
            mean_score_mm2=[round(1e6 * x, 2) if math.isfinite(x) else None for x in means], decided=decided,
        )
        if decided == "ambiguous":
            warnings.append(
                f"frames {f0}-{f0 + len(runs[best]) - 1}: the start's heading is ambiguous (the facing-away fit "
                f"scores only {100 * m:.1f} % worse); check the overlays")
        return runs[best], record

    def _first_gate(self) -> float:
        """The distance gate of the first frame's coarse stage: the solve's own, at least 0.3 m."""
        d = self.options.solve.max_distance
        return max(d if math.isfinite(d) else 0.0, 0.3)

    def _first_frame(self, H1, L, Hn, init, A, rf) -> PoseSolution:
        """The first frame's solve from its starts ``init`` (K, S, 4, 4)."""
        ff, solve = self.options.first_frame, self.options.solve
        if ff.coarse_iterations > 0:
            # coarse stage from the rough alignment: nearly rigid joints, both matching
            # directions, a wide distance gate and no normal test (a wide basin); the
            # regular soft-joint solve then starts from it
            init = self._coarse(H1, L, Hn, init, ff.coarse_iterations, self._first_gate(), anchors=A)
        return self._solve(H1, L, Hn, init, ff.iterations, solve.symmetric or ff.symmetric, anchors=A, rays=rf)

    def _next_frame(self, H1, L, Hn, prev, prev2, start, A, rf) -> PoseSolution:
        """A later frame's solve: from the previous pose (or its constant-velocity prediction), and
        also from ``start`` (S, 4, 4) when restarting, through the optional per-frame coarse stage."""
        fr, o = self.options.frames, self.options
        init = prev[None]
        if fr.constant_velocity and prev2 is not None:
            init = (prev @ torch.linalg.inv(prev2) @ prev)[None]
        if start is not None:
            init = torch.cat([init, start[None]])
        K = init.shape[0]
        tw = o.terms.temporal_weight
        prior = {} if tw <= 0 else {"prior_poses": init[:1].expand(K, -1, -1, -1), "prior_weight": tw}
        nn = None
        if fr.coarse_iterations > 0:
            Hc, Lc, Hnc, stride = _thin_hull(H1, L, Hn, fr.coarse_points)
            if Hc is H1:  # the coarse and the regular solve search the same hull
                nn = self._hull_nn(H1, L, K)
            init = self._coarse(Hc, Lc, Hnc, init, fr.coarse_iterations, fr.coarse_distance,
                                anchors=A, hull_pair_weight=stride, nn=nn)
        return self._solve(H1, L, Hn, init, o.solve.iterations, anchors=A, nn=nn, rays=rf, **prior)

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
        warm_start: bool = False,
        first_pose: torch.Tensor | None = None,
    ) -> TrackResult:
        """Fit every frame of a sequence.

        Args:
            hull: (T, N, 3) padded hull points per frame.
            lengths: (T,) real points per frame; None means all N.
            hull_normals: (T, N, 3) hull normals, optional.
            centers: (T, 3) centre of volume per frame (the hull stage's); default the mean of
                the hull points.
            start_poses: (T, S, 4, 4) a start pose per frame from another source (e.g.
                :func:`torchmocap.track.init_pose.start_poses` from 2D landmarks), optional. The
                first frame starts from it instead of the centroid alignment; with
                ``landmarks.restart`` every frame also tries it.
            anchors: (T, J, 3) observed joint positions per frame, optional (the anchor term
                of :func:`solve_pose`).
            anchor_weights: (T, J) their weights (0: not observed); required with ``anchors``.
            rays: :class:`torchmocap.contours.ContourRays` of the T frames' silhouette
                contours, optional: a frame's regular solve (not the coarse stages) also pairs
                its rays with the model points that graze them (``rays`` of
                :func:`solve_pose`; needs ``normals``).
            warm_start: with ``start_poses``: start every frame from its own start pose and run
                only the regular solve (no first-frame alignment, no coarse stage, no prediction
                from the previous frames). For a second pass over a sequence that an earlier
                pass has already tracked, where those poses are closer than any prediction.
            first_pose: (S, 4, 4) the start of the first tracked frame, used alone: no
                candidates and no start window (e.g. the pose an earlier pass over the same
                sequence chose); the result's ``start`` is then None.

        Returns:
            :class:`TrackResult`.
        """
        check_shape(hull, ["T", "N", "3"], "hull")
        o = self.options
        T = hull.shape[0]
        dev = hull.device
        dt = self.points.dtype
        S = NUM_SEGMENTS
        mask = valid_mask(hull, lengths)
        counts = mask.sum(1)
        centers, start_poses, usable = self._check_inputs(hull, mask, counts, centers, start_poses, anchors,
                                                          anchor_weights)
        rest = torch.eye(4, dtype=dt, device=dev).expand(S, 4, 4)
        soft = torch.empty(T, S, 4, 4, dtype=dt, device=dev)
        rms = torch.full((T,), math.inf, dtype=dt, device=dev)
        valid = torch.zeros(T, dtype=torch.bool, device=dev)
        iters = torch.zeros(T, dtype=torch.long, device=dev)
        warnings: list[str] = []
        restart = o.landmarks.restart and start_poses is not None
        prev = prev2 = None
        pending: list = []  # the start window's solutions, by frame
        start = None
        for f in range(T):
            if not bool(usable[f]):
                warnings.append(
                    f"frame {f}: {int(counts[f])} usable hull points (need {o.frames.min_points}); "
                    + ("previous pose kept" if prev is not None else "rest pose kept")
                )
                soft[f] = prev if prev is not None else rest
                continue
            H1, L, Hn, A, rf = _frame_inputs(f, hull, lengths, hull_normals, anchors, anchor_weights, rays)
            if warm_start and start_poses is not None:
                sol = self._solve(H1, L, Hn, start_poses[f][None], o.solve.iterations, anchors=A, rays=rf)
            elif f < len(pending):
                sol = pending[f]
            elif prev is None and first_pose is not None:
                sol = self._first_frame(H1, L, Hn, first_pose.to(dev, dt)[None], A, rf)
            elif prev is None:
                sols, start = self._start_window(f, hull, lengths, hull_normals, centers, usable, start_poses,
                                                 anchors, anchor_weights, rays, restart, warnings)
                pending = [None] * f + sols
                sol = pending[f]
            else:
                sol = self._next_frame(H1, L, Hn, prev, prev2, start_poses[f] if restart else None, A, rf)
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
        return TrackResult(poses=chain, soft_poses=soft, joint_centers=centres, joint_mismatch=(a_p - a_c).norm(dim=-1),
                           rms=rms, valid=valid, iterations=iters, warnings=warnings, start=start)

    def _check_inputs(self, hull, mask, counts, centers, start_poses, anchors, anchor_weights):
        """Checked centres (T, 3), start poses and the usable frames (T,) of :meth:`track`."""
        T, dev, dt = hull.shape[0], hull.device, self.points.dtype
        usable = counts >= self.options.frames.min_points
        if centers is None:
            hz = torch.where(mask[..., None], hull, torch.zeros_like(hull))
            centers = hz.sum(1) / counts.clamp(min=1)[:, None].to(hull.dtype)
        else:
            check_shape(centers, ["T", "3"], "centers")
        centers = centers.to(dev, dt)
        usable = usable & torch.isfinite(centers).all(-1)
        if start_poses is not None:
            check_shape(start_poses, [str(T), str(NUM_SEGMENTS), "4", "4"], "start_poses")
            start_poses = start_poses.to(dev, dt)
        if anchors is not None:
            check_shape(anchors, [str(T), str(self.joints.shape[0]), "3"], "anchors")
            if anchor_weights is None:
                raise ShapeError("anchor_weights: required with anchors")
            check_shape(anchor_weights, [str(T), str(self.joints.shape[0])], "anchor_weights")
        return centers, start_poses, usable
