"""First-frame initialisation from 2D body landmarks seen by several cameras.

A subject who does not walk gives no heading, and a rest-pose model started from a yaw
hypothesis falls into local minima on a real 4-view hull (the Pose2Sim demo: residual RMS
31-38 mm and silhouette IoU 0.62-0.73 for every one of 16 yaws). The person detector that
makes the silhouettes (MediaPipe BlazePose) also returns 33 landmarks per image; triangulated
across the calibrated cameras they give the joints of the first frame, and from them one rigid
pose per segment, a start close enough for the articulated ICP.

Functions (the detection and triangulation of the landmarks are :mod:`torchmocap.landmarks`'):
    :func:`joints_from_landmarks`, :func:`poses_from_joints`, :func:`start_poses` and
    :func:`sequence_from_landmarks` (pure tensor code). The pipeline uses the last one with the
    landmarks that :class:`~torchmocap.silhouettes.MediaPipeSegmenter` returns beside its masks
    (``track.first_frame.init=landmarks``): start poses for the tracker and observed joints for the ICP's
    anchor term (:func:`torchmocap.track.terms.anchor_terms`).

BlazePose labels left and right from the image, and it swaps them on some back views. The
triangulation tries every per-camera labelling and keeps the most consistent one; the global
mirror ambiguity that remains (all cameras swapped is as consistent) is settled by the nose,
which has no side: the subject's left is ``up × forward`` with forward from the ears to the nose.
"""
from __future__ import annotations

import numpy as np
import roma
import torch

from .. import names
from ..cameras import CameraRig
from ..errors import TorchmocapError, check_shape
from ..landmarks import LM, triangulate_landmarks
from ..utils import smallest_rotation

def joints_from_landmarks(points: torch.Tensor, rest_joints: torch.Tensor) -> torch.Tensor:
    """The 14 joints of :data:`torchmocap.names.JOINTS` from 3D BlazePose landmarks.

    Limb joints are the landmarks themselves; the neck is the shoulders' midpoint raised, and
    the lumbar joint is placed between the hips and the neck, both in the rest model's proportions.

    Args:
        points: (33, 3) triangulated landmarks.
        rest_joints: (J, 3) the model's rest joints (for the trunk proportions).

    Returns:
        (J, 3) joints, dtype of ``points``.
    """
    J = {n: i for i, n in enumerate(names.JOINTS)}
    r = rest_joints.to(points)
    out = torch.zeros(len(names.JOINTS), 3, dtype=points.dtype, device=points.device)
    for n in ("left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist",
              "left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle"):
        out[J[n]] = points[LM[n]]
    sh_r = 0.5 * (r[J["left_shoulder"]] + r[J["right_shoulder"]])
    hip_r = 0.5 * (r[J["left_hip"]] + r[J["right_hip"]])
    sh = 0.5 * (out[J["left_shoulder"]] + out[J["right_shoulder"]])
    hip = 0.5 * (out[J["left_hip"]] + out[J["right_hip"]])
    up = torch.nn.functional.normalize(sh - hip, dim=0)
    out[J["neck"]] = sh + up * (r[J["neck"]] - sh_r).norm()
    frac = float((r[J["lumbar"]] - hip_r).norm() / (r[J["neck"]] - hip_r).norm())
    out[J["lumbar"]] = hip + frac * (out[J["neck"]] - hip)
    return out


def _kabsch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rigid transform moving points ``a`` onto points ``b`` in least squares (Kabsch).

    Args:
        a: (N, 3) source points.
        b: (N, 3) target points.

    Returns:
        (4, 4) transform ``T`` with ``T[:3, :3] a_i + T[:3, 3] ≈ b_i`` (a proper rotation:
        :func:`roma.rigid_points_registration`).
    """
    R, t = roma.rigid_points_registration(a, b)
    T = torch.eye(4, dtype=a.dtype, device=a.device)
    T[:3, :3], T[:3, 3] = R, t
    return T


def poses_from_joints(rest_joints: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """One rigid world-from-rest pose per segment that moves the rest joints near ``joints``.

    Pelvis and trunk: Kabsch on their hips, shoulders and the other end's midpoint. Each limb
    segment: its parent's rotation, then the smallest rotation that turns the bone (proximal to
    distal joint) onto the observed bone, anchored at the observed proximal joint. Head, hands
    and feet (no distal joint) follow their parent's rotation.

    Args:
        rest_joints: (J, 3) rest joints.
        joints: (J, 3) observed joints (e.g. :func:`joints_from_landmarks`).

    Returns:
        (S, 4, 4) poses, dtype of ``joints``.
    """
    check_shape(joints, [str(len(names.JOINTS)), "3"], "joints")
    J = {n: i for i, n in enumerate(names.JOINTS)}
    r = rest_joints.to(joints)
    S = names.NUM_SEGMENTS
    poses = torch.eye(4, dtype=joints.dtype, device=joints.device).repeat(S, 1, 1)
    mid = lambda x, a, b: 0.5 * (x[J[a]] + x[J[b]])  # noqa: E731
    pel = ["left_hip", "right_hip"]
    tr = ["left_shoulder", "right_shoulder"]
    a = torch.stack([r[J[n]] for n in pel] + [mid(r, *tr)])
    b = torch.stack([joints[J[n]] for n in pel] + [mid(joints, *tr)])
    poses[names.SEGMENT_INDEX["pelvis"]] = _kabsch(a, b)
    a = torch.stack([r[J[n]] for n in tr] + [mid(r, *pel), r[J["neck"]]])
    b = torch.stack([joints[J[n]] for n in tr] + [mid(joints, *pel), joints[J["neck"]]])
    poses[names.SEGMENT_INDEX["trunk"]] = _kabsch(a, b)
    # distal joint of each segment (the joint whose proximal segment it is), if any
    distal = {p: j for j, (p, c) in enumerate(names.JOINT_PAIRS)}
    for s in sorted(range(1, S), key=lambda s: names.SEGMENT_DEPTH[s]):
        if s == names.SEGMENT_INDEX["trunk"]:
            continue
        par = names.SEGMENT_PARENT[s]
        jp = names.SEGMENT_JOINT[s]
        Rp = poses[par, :3, :3]
        R = Rp
        jd = distal.get(s)
        if jd is not None:
            R = smallest_rotation(Rp @ (r[jd] - r[jp]), joints[jd] - joints[jp]) @ Rp
        anchor = joints[jp] if s != names.SEGMENT_INDEX["head"] else poses[par, :3, :3] @ r[jp] + poses[par, :3, 3]
        poses[s, :3, :3] = R
        poses[s, :3, 3] = anchor - R @ r[jp]
    return poses


def start_poses(points: torch.Tensor, rest_joints: torch.Tensor, smooth_window: int = 9) -> torch.Tensor:
    """Per-frame start poses from a sequence of triangulated landmarks.

    The landmarks are smoothed in time first (Savitzky–Golay, order 2, ``smooth_window`` frames;
    ``scipy.signal.savgol_filter``; 0 or 1 disables it, and it is skipped for sequences shorter
    than the window).

    Args:
        points: (T, 33, 3) landmarks from :func:`triangulate_landmarks`, one row per frame.
        rest_joints: (J, 3) the model's rest joints.
        smooth_window: odd window length in frames.

    Returns:
        (T, S, 4, 4) poses, dtype and device of ``points``.
    """
    check_shape(points, ["T", "33", "3"], "points")
    X = _smooth_landmarks(points, smooth_window, "start_poses")
    return torch.stack([poses_from_joints(rest_joints, joints_from_landmarks(X[t], rest_joints))
                        for t in range(X.shape[0])])


def _smooth_landmarks(points: torch.Tensor, window: int, who: str) -> torch.Tensor:
    """Savitzky–Golay smoothing (order 2, ``window`` frames) of (T, 33, 3) landmarks along time;
    unchanged for ``window`` <= 1 or a sequence shorter than the window."""
    if window <= 1 or points.shape[0] < window:
        return points
    if window % 2 == 0:
        raise TorchmocapError(f"{who}: smooth_window must be odd, got {window}")
    from scipy.signal import savgol_filter

    return torch.from_numpy(savgol_filter(points.detach().cpu().double().numpy(), window, 2, axis=0)).to(points)


def sequence_from_landmarks(
    pixels: torch.Tensor,
    visibility: torch.Tensor,
    rig: CameraRig,
    rest_joints: torch.Tensor,
    smooth_window: int = 9,
    max_error_px: float = 25.0,
    min_visibility: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[str]]:
    """Start poses and observed joints for a whole sequence from per-camera 2D landmarks.

    Each frame is triangulated (:func:`triangulate_landmarks`). A landmark is observed when at
    least two views vote for it and its RMS reprojection error is below ``max_error_px``; the
    others are filled by linear interpolation in time (and get weight 0). The landmarks are
    then smoothed in time (Savitzky–Golay, order 2, ``smooth_window`` frames; 0 or 1: off), the
    joints built with :func:`joints_from_landmarks` and the poses with :func:`poses_from_joints`.

    Args:
        pixels: (T, C, 33, 2) BlazePose pixels.
        visibility: (T, C, 33) in [0, 1] (0: not found in that view).
        rig: the C cameras.
        rest_joints: (J, 3) the model's rest joints.
        smooth_window: odd window length in frames.
        max_error_px: reprojection RMS above which a landmark is not trusted.
        min_visibility: views below this visibility do not vote.

    Returns:
        start poses (T, S, 4, 4), joints (T, J, 3), joint weights (T, J) in {0, 1} (the trunk's
        neck and lumbar joints, which no landmark marks, are 0), and one warning per frame
        without a usable triangulation. All float64 on the CPU.

    Raises:
        TorchmocapError: no frame could be triangulated.
    """
    check_shape(pixels, ["T", str(len(rig)), "33", "2"], "pixels")
    check_shape(visibility, [str(pixels.shape[0]), str(len(rig)), "33"], "visibility")
    T = pixels.shape[0]
    X = torch.zeros(T, 33, 3, dtype=torch.float64)
    ok = torch.zeros(T, 33, dtype=torch.bool)
    warnings: list[str] = []
    rig64 = rig.to("cpu", torch.float64)
    for t in range(T):
        try:
            Xt, rms, _ = triangulate_landmarks(pixels[t].cpu(), visibility[t].cpu(), rig64, min_visibility)
        except TorchmocapError as e:
            warnings.append(f"frame {t}: {e}")
            continue
        votes = (visibility[t].cpu() >= min_visibility).sum(0)
        X[t] = Xt
        ok[t] = (votes >= 2) & (rms < max_error_px) & torch.isfinite(Xt).all(-1)
    if not bool(ok.any()):
        raise TorchmocapError("landmarks: no frame gave a usable triangulation")
    # fill the gaps of each landmark in time (linear, held at the ends)
    tt = np.arange(T)
    Xn = X.numpy().copy()
    okn = ok.numpy()
    for k in range(33):
        good = okn[:, k]
        if not good.any():
            # a landmark never seen: its side's counterpart or the body centre fills it below
            continue
        for d in range(3):
            Xn[:, k, d] = np.interp(tt, tt[good], Xn[good, k, d])
    Xs = _smooth_landmarks(torch.from_numpy(Xn), smooth_window, "landmarks")
    r = rest_joints.detach().cpu().double()
    joints = torch.stack([joints_from_landmarks(Xs[t], r) for t in range(T)])
    poses = torch.stack([poses_from_joints(r, joints[t]) for t in range(T)])
    Jn = {n: i for i, n in enumerate(names.JOINTS)}
    weights = torch.zeros(T, len(names.JOINTS), dtype=torch.float64)
    for n, lm in LM.items():
        if n in Jn:
            weights[:, Jn[n]] = ok[:, lm].double()
    return poses, joints, weights, warnings
