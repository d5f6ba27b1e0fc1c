"""Refine camera orientations from 2D points seen by several cameras.

A calibration can be slightly off for the capture it is used with: a camera bumped after the
wand dance, a tripod that settled, a clock drift between the calibration and the session. A
visual hull is the intersection of the cameras' silhouette cones, so a camera that is off by a
few pixels shaves the hull on one side and leaves phantom volume on the other; the tracked
model then follows the shaved hull and misses every camera's mask by the same few pixels.

:func:`refine_rotations` is a small bundle adjustment: it turns each camera about its own centre
(3 parameters per camera; the centres, intrinsics and distortion are kept) so that the
triangulated points reproject onto their 2D observations, alternating a closed-form
triangulation (:func:`~torchmocap.cameras.triangulate_rays`) with a robust (Huber) fit of the
turns. A weak prior on the turns fixes the near-gauge directions (turning every camera so
that the scene slides as a whole). The points can be any correspondences; the pipeline uses
MediaPipe's body landmarks (:func:`landmark_correspondences`, ``calibration.refine=landmarks``).

On the Pose2Sim demo the limb landmarks of 20 frames turned the four cameras by 0.25-0.49 deg;
the per-camera mean reprojection offsets of up to 15 px went below 0.5 px, and the hull's
agreement with the masks (a measure that uses no landmark) rose from 0.882 to 0.936 mean IoU
(``docs/calibration.md``).
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch

from ..cameras import CameraRig, triangulate_rays
from ..errors import TorchmocapError, check_shape

__all__ = ["Refinement", "refine_rotations", "refine_capture", "landmark_correspondences", "reprojection_stats",
           "CALIBRATION_LANDMARKS"]

#: BlazePose landmarks that mark the same 3D point in every view: shoulders, elbows, wrists and
#: hand points (11-22), knees, ankles, heels and toes (25-32). Left out: the face (0-10: eyes,
#: ears and mouth are surface points, and BlazePose places them on back views too) and the hips
#: (23-24: the network puts them at view-dependent depths). On the Pose2Sim demo this set gave the
#: hull that agrees best with the masks, a measure that uses no landmark: mean IoU 0.936 against
#: 0.931 with all 33 (docs/pose2sim_demo.md).
CALIBRATION_LANDMARKS: tuple[int, ...] = tuple(range(11, 23)) + tuple(range(25, 33))


class Refinement(NamedTuple):
    """The result of :func:`refine_rotations` (C cameras).

    Attributes:
        rig: the refined cameras.
        rotvec: (C, 3) the turns applied, axis-angle in each camera's frame, radians.
        degrees: (C,) their angles in degrees.
        bias_before: (C, 2) mean signed reprojection residual (observed - reprojected), pixels,
            with the input rig.
        bias_after: (C, 2) the same with the refined rig.
        rms_before: (C,) RMS reprojection error, pixels, with the input rig.
        rms_after: (C,) the same with the refined rig.
        num_points: the number of points seen by at least ``min_views`` cameras.
    """

    rig: CameraRig
    rotvec: torch.Tensor
    degrees: torch.Tensor
    bias_before: torch.Tensor
    bias_after: torch.Tensor
    rms_before: torch.Tensor
    rms_after: torch.Tensor
    num_points: int


def _triangulate(rig: CameraRig, pixels: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    origins, dirs = rig.pixel_to_ray(pixels)
    return triangulate_rays(origins, dirs, weights)


def reprojection_stats(rig: CameraRig, pixels: torch.Tensor, weights: torch.Tensor):
    """Triangulate and reproject; per-camera weighted bias (C, 2) and RMS (C,) in pixels.

    Args:
        rig: C cameras.
        pixels: (C, N, 2) observations.
        weights: (C, N) their weights (0: not seen); every point needs two views.
    """
    X = _triangulate(rig, pixels, weights)
    uv, _ = rig.project(X)
    r = pixels - uv
    sw = weights.sum(1).clamp(min=1e-12)
    bias = (weights[..., None] * r).sum(1) / sw[:, None]
    rms = torch.sqrt((weights * (r ** 2).sum(-1)).sum(1) / sw)
    return bias, rms


def refine_rotations(
    pixels: torch.Tensor,
    weights: torch.Tensor,
    rig: CameraRig,
    prior: float = 3.0,
    robust_px: float = 20.0,
    rounds: int = 15,
    min_views: int = 2,
) -> Refinement:
    """Turn each camera about its centre so that multi-view points reproject consistently.

    Minimises, over one axis-angle turn ``w_c`` per camera,

        mean_{c,n} huber(|x_cn - proj_c(X_n)|)  +  prior * sum_c |w_c|_deg^2

    alternating the triangulation of the points ``X_n`` (closed form, iteratively re-weighted
    with the Huber weights of the current residuals) with the turns (L-BFGS, the points held),
    ``rounds`` times or until the turns change by less than 1e-6 degree. The Huber loss
    (quadratic up to ``robust_px``) keeps a few wrong detections from pulling a camera or a
    point.

    Args:
        pixels: (C, N, 2) observations of N points in the C cameras (any value where unseen).
        weights: (C, N) non-negative confidences; 0 where a camera does not see a point.
        rig: the C cameras (any dtype; the fit runs in float64 on the CPU).
        prior: cost of a 1-degree turn, in squared pixels of mean reprojection error. The
            default 3 is small against what a consistent offset costs (12 px in one of four
            cameras: 36 px^2), and holds the turns that only slide the scene (which change
            the error little) near zero.
        robust_px: the Huber scale, pixels.
        rounds: the most triangulate/fit alternations.
        min_views: points seen (weight > 0) by fewer cameras are dropped.

    Returns:
        a :class:`Refinement` (the rig in the input's dtype and device).

    Raises:
        TorchmocapError: fewer than 6 usable points.
    """
    C = len(rig)
    check_shape(pixels, [str(C), "N", "2"], "pixels")
    check_shape(weights, [str(C), str(pixels.shape[1])], "weights")
    dev, dt = rig.device, rig.dtype
    rig64 = rig.to("cpu", torch.float64)
    px = pixels.detach().to("cpu", torch.float64)
    w = weights.detach().to("cpu", torch.float64).clamp(min=0)
    keep = (w > 0).sum(0) >= min_views
    px, w = px[:, keep], w[:, keep]
    N = int(keep.sum())
    if N < 6:
        raise TorchmocapError(f"calibration refinement: {N} points seen by {min_views}+ cameras; need 6")
    lam = prior * (180.0 / math.pi) ** 2  # squared pixels per squared radian
    bias0, rms0 = reprojection_stats(rig64, px, w)
    omega = torch.zeros(C, 3, dtype=torch.float64)
    tw = w  # triangulation weights, re-weighted (IRLS) so that wrong detections do not drag points
    for _ in range(rounds):
        cur = rig64.rotated(omega)
        X = _triangulate(cur, px, tw)
        r = (px - cur.project(X)[0]).norm(dim=-1)
        tw = w * (robust_px / r.clamp(min=1e-12)).clamp(max=1.0)
        X = _triangulate(cur, px, tw)
        om = omega.clone().requires_grad_(True)
        opt = torch.optim.LBFGS([om], max_iter=50, tolerance_change=1e-12, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            uv, _ = rig64.rotated(om).project(X)
            r = (px - uv).norm(dim=-1)
            hub = torch.where(r < robust_px, 0.5 * r ** 2, robust_px * (r - 0.5 * robust_px))
            loss = 2.0 * (w * hub).sum() / w.sum() + lam * (om ** 2).sum()
            loss.backward()
            return loss

        opt.step(closure)
        step = float((om.detach() - omega).norm(dim=-1).max())
        omega = om.detach()
        if math.degrees(step) < 1e-6:
            break
    refined = rig64.rotated(omega)
    bias1, rms1 = reprojection_stats(refined, px, w)
    return Refinement(refined.to(dev, dt), omega, torch.rad2deg(omega.norm(dim=-1)), bias0, bias1, rms0,
                      rms1, N)


def landmark_correspondences(pixels: torch.Tensor, visibility: torch.Tensor, rig: CameraRig,
                             min_visibility: float = 0.5,
                             landmarks: tuple[int, ...] = CALIBRATION_LANDMARKS):
    """Per-camera observations of BlazePose landmarks over frames, with left/right settled.

    Each frame goes through :func:`~torchmocap.landmarks.triangulate_landmarks`, which finds the
    views whose left/right labels are exchanged; they are put back, so that landmark ``k`` of
    frame ``t`` is one 3D point in every view (all 33 landmarks vote for the labelling); only
    ``landmarks`` are returned. Frames where fewer than two cameras found the person are
    skipped.

    Args:
        pixels: (T, C, 33, 2) BlazePose pixels.
        visibility: (T, C, 33) in [0, 1].
        rig: the C cameras.
        min_visibility: views below this get weight 0.
        landmarks: the L BlazePose indices to return (default :data:`CALIBRATION_LANDMARKS`).

    Returns:
        pixels (C, T*L, 2) and weights (C, T*L) (the visibility, or 0), float64 on the CPU,
        and the list of frames used.
    """
    from ..landmarks import _SWAP, triangulate_landmarks

    T, C = pixels.shape[:2]
    check_shape(pixels, ["T", str(len(rig)), "33", "2"], "pixels")
    rig64 = rig.to("cpu", torch.float64)
    px_out, w_out, used = [], [], []
    for t in range(T):
        p, v = pixels[t].cpu().double(), visibility[t].cpu().double()
        try:
            _, _, swapped = triangulate_landmarks(p, v, rig64, min_visibility)
        except TorchmocapError:
            continue
        p = torch.stack([p[c, _SWAP] if swapped[c] else p[c] for c in range(C)])
        v = torch.stack([v[c, _SWAP] if swapped[c] else v[c] for c in range(C)])
        keep = list(landmarks)
        px_out.append(p[:, keep])
        w_out.append(torch.where(v >= min_visibility, v, torch.zeros_like(v))[:, keep])
        used.append(t)
    if not used:
        return torch.zeros(C, 0, 2, dtype=torch.float64), torch.zeros(C, 0, dtype=torch.float64), used
    return torch.cat(px_out, 1), torch.cat(w_out, 1), used


def refine_capture(capture, indices: np.ndarray, config, bar_factory) -> dict[str, Any]:
    """``calibration.refine=landmarks``: turn each camera about its centre so that MediaPipe's
    body landmarks of ``calibration.refine_frames`` evenly spaced frames reproject
    consistently, and install the refined rig on ``capture``.

    Args:
        capture: the open :class:`~torchmocap.capture.Capture` (its ``rig`` is replaced).
        indices: the run's capture frames.
        config: the run config (its ``calibration`` and ``silhouettes`` nodes).
        bar_factory: ``n -> progress bar`` with ``update`` and ``close``.

    Returns:
        the report entry (per camera: the turn in degrees, the mean reprojection offset and
        RMS in pixels before and after).
    """
    from ..landmarks import detect_landmarks_sequence
    from ..silhouettes import _import_mediapipe

    c = config.calibration
    _import_mediapipe("calibration.refine=landmarks")  # the extra is checked before any work
    n = min(len(indices), c.refine_frames)
    pick = indices[np.unique(np.linspace(0, len(indices) - 1, n).round().astype(int))].tolist()
    rig = capture.rig
    bar = bar_factory(len(pick))

    def frames():  # read one frame at a time
        for i in pick:
            yield capture.read_frames([i])[0]
            bar.update(1)

    pixels, vis = detect_landmarks_sequence(frames(), rig.sizes, config.silhouettes.mediapipe_complexity)
    bar.close()
    P, W, used = landmark_correspondences(pixels, vis, rig)
    if len(used) == 0:
        raise TorchmocapError(f"calibration.refine=landmarks: no two cameras found the person in "
                              f"any of frames {pick}")
    ref = refine_rotations(P, W, rig, prior=c.refine_prior)
    capture.rig = ref.rig
    cams = list(rig.names)
    per = lambda x, nd=2: {cam: [round(float(a), nd) for a in x[k]] for k, cam in enumerate(cams)}  # noqa: E731
    info = {
        "method": "landmarks",
        "frames": [pick[u] for u in used],
        "points": ref.num_points,
        "rotation_deg": {cam: round(float(ref.degrees[k]), 4) for k, cam in enumerate(cams)},
        "rotvec_deg": per(torch.rad2deg(ref.rotvec), 4),
        "offset_px_before": per(ref.bias_before),
        "offset_px_after": per(ref.bias_after),
        "rms_px_before": {cam: round(float(ref.rms_before[k]), 2) for k, cam in enumerate(cams)},
        "rms_px_after": {cam: round(float(ref.rms_after[k]), 2) for k, cam in enumerate(cams)},
        "warnings": [f"calibration: camera {cam} was turned by {float(ref.degrees[k]):.2f} deg to fit the "
                     f"landmarks (more than calibration.refine_warn_deg={c.refine_warn_deg}); check "
                     "or redo its calibration" for k, cam in enumerate(cams)
                     if float(ref.degrees[k]) > c.refine_warn_deg],
    }
    return info
