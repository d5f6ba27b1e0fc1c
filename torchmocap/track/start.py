"""The first frames of a track: heading candidates, a fit score that the outline alone does not
fool, and a start window that keeps the facing-away candidate alive until the scores separate.

A body's outline is nearly the same from the front and from behind, so a tracker started facing
the wrong way can fit every frame of a trial (outline IoU 0.8 and more) with the left and right
limbs swapped. The solver's own cost cannot tell: it sums over the pairs it keeps, and a wrong
pose keeps fewer of them (its cost is often the *lower* one). Three things here can:

- :func:`fit_score`, a truncated two-way chamfer distance between the posed model and the hull:
  the model points far from the hull *and* the hull points far from the model count, each at
  most ``tau``. The feet pointing forward of the ankles, a bent knee, the belly and the buttocks
  make the facing-away fit worse by 15-50 % in the first frame of every benchmark capture looked
  at (4 and 8 cameras; ``docs/tracking.md``);
- :func:`pick_candidates`: the best start and the best one facing the other way
  (:func:`headings` more than 90 degrees apart), the two a mirror confuses;
- the tracker then follows both over ``track.first_frame.window`` frames and keeps the one with
  the lower mean score, stopping early once the scores are ``decisive_margin`` apart. A margin
  still below ``min_margin`` at the end of the window flags the window's frames
  (``heading`` in ``report.json``'s ``frame_flags``) unless the subject's straight travel settles
  it (people walk forwards).
"""
from __future__ import annotations

import math

import torch

from .geometry import transform_points

__all__ = ["fit_score", "headings", "pick_candidates", "angle_between"]


def fit_score(
    points: torch.Tensor,
    labels: torch.Tensor,
    poses: torch.Tensor,
    hull: torch.Tensor,
    tau: float = 0.05,
    max_points: int = 3000,
) -> torch.Tensor:
    """Truncated two-way chamfer score of K posed models against one hull (lower is better).

    ``mean_model min(d, tau)^2 + mean_hull min(d, tau)^2`` in square metres: the first term
    is large when model parts float outside the hull, the second when the model leaves hull parts
    unexplained. Both sets are evenly strided to at most ``max_points`` points (a score, not a fit).

    Args:
        points: (M, 3) rest model points.
        labels: (M,) long segment of each point.
        poses: (K, S, 4, 4) candidate segment poses.
        hull: (N, 3) the frame's real hull points (no padding).
        tau: truncation distance (metres).
        max_points: points kept of each set.

    Returns:
        (K,) scores; ``inf`` for a candidate with non-finite poses or for an empty hull.
    """
    K = poses.shape[0]
    if hull.shape[0] == 0:
        return torch.full((K,), math.inf, dtype=poses.dtype, device=poses.device)
    sm = max(1, math.ceil(points.shape[0] / max_points))
    sh = max(1, math.ceil(hull.shape[0] / max_points))
    pts, lab, h = points[::sm], labels[::sm], hull[::sh].to(poses.dtype)
    finite = torch.isfinite(poses).flatten(1).all(1)
    safe = torch.where(finite[:, None, None, None], poses, torch.eye(4, dtype=poses.dtype, device=poses.device))
    x = transform_points(safe, pts, lab)  # (K, m, 3)
    t2 = tau * tau
    out = torch.empty(K, dtype=poses.dtype, device=poses.device)
    for k in range(K):  # one (m, n) distance matrix at a time (K is a handful of candidates)
        d = torch.cdist(x[k], h)
        out[k] = d.min(1).values.pow(2).clamp(max=t2).mean() + d.min(0).values.pow(2).clamp(max=t2).mean()
    return torch.where(finite, out, torch.full_like(out, math.inf))


def headings(poses: torch.Tensor, model_forward=(1.0, 0.0, 0.0)) -> torch.Tensor:
    """(K,) heading (radians about +Z, from +X) of each pose's pelvis: where the model's rest
    facing direction ``model_forward`` points, projected on the floor."""
    fwd = torch.as_tensor(model_forward, dtype=poses.dtype, device=poses.device)
    f = poses[:, 0, :3, :3] @ fwd
    return torch.atan2(f[:, 1], f[:, 0])


def angle_between(a: float, b: float) -> float:
    """The absolute difference of two headings (radians), in [0, pi]."""
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def pick_candidates(score: torch.Tensor, heading: torch.Tensor) -> list[int]:
    """The indices to keep alive: the best score, then the best score facing more than 90 degrees
    away from it (when one has a finite score)."""
    order = [int(k) for k in torch.argsort(score) if math.isfinite(float(score[int(k)]))]
    if not order:
        return [0]
    best = order[0]
    for k in order[1:]:
        if angle_between(float(heading[k]), float(heading[best])) > math.pi / 2:
            return [best, k]
    return [best]
