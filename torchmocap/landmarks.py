"""2D body landmarks: detection with MediaPipe BlazePose, triangulation across the cameras, and
the reprojection of joint centres onto them.

The person detector that makes the silhouettes (:class:`~torchmocap.silhouettes.MediaPipeSegmenter`)
also returns 33 landmarks per image. :func:`triangulate_landmarks` turns one frame's landmarks
into 3D points; the tracker's landmark start (:mod:`torchmocap.track.init_pose`) and the
landmark refinement of the cameras (:mod:`torchmocap.calibration.refine`) both build on it.

BlazePose labels left and right from the image, and it swaps them on some back views. The
triangulation tries every per-camera labelling and keeps the most consistent one; the global
mirror ambiguity that remains (all cameras swapped is as consistent) is settled by the nose,
which has no side: the subject's left is ``up × forward`` with forward from the ears to the nose.
"""
from __future__ import annotations

import itertools
from typing import Iterable

import numpy as np
import torch

from . import names
from .cameras import CameraRig, triangulate_rays
from .errors import TorchmocapError, check_shape

__all__ = ["LM", "LANDMARK_JOINTS", "detect_landmarks", "detect_landmarks_sequence", "triangulate_landmarks",
           "joint_reprojection"]


#: BlazePose landmark indices used here.
LM = {
    "nose": 0, "left_ear": 7, "right_ear": 8,
    "left_shoulder": 11, "right_shoulder": 12, "left_elbow": 13, "right_elbow": 14,
    "left_wrist": 15, "right_wrist": 16, "left_hip": 23, "right_hip": 24,
    "left_knee": 25, "right_knee": 26, "left_ankle": 27, "right_ankle": 28,
}
#: Pairs of BlazePose indices exchanged by a left/right swap (all 33 landmarks).
_SWAP = np.array([0, 4, 5, 6, 1, 2, 3, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15, 18, 17, 20, 19, 22, 21,
                  24, 23, 26, 25, 28, 27, 30, 29, 32, 31])


def detect_landmarks(frames: torch.Tensor, sizes: torch.Tensor, model_complexity: int = 1):
    """BlazePose landmarks of one frame in every camera.

    Args:
        frames: (C, 3, H, W) uint8 RGB, camera ``c`` in ``[:, :h_c, :w_c]`` (capture padding).
        sizes: (C, 2) (width, height) of each camera's image.

    Returns:
        pixels (C, 33, 2) float64 and visibility (C, 33) float64 in [0, 1] (0 where no person
        was found).
    """
    check_shape(frames, ["C", "3", "H", "W"], "frames")
    px, vis = detect_landmarks_sequence([frames], sizes, model_complexity)
    return px[0], vis[0]


def detect_landmarks_sequence(frames: Iterable[torch.Tensor], sizes: torch.Tensor, model_complexity: int = 1):
    """BlazePose landmarks of several frames in every camera, with one pose model.

    Every image is processed on its own (MediaPipe's static-image mode), so the result of a frame
    does not depend on the others; the model is loaded once.

    Args:
        frames: T tensors (C, 3, H, W) uint8 RGB (an iterable, so they can be read one by one).
        sizes: (C, 2) (width, height) of each camera's image.

    Returns:
        pixels (T, C, 33, 2) float64 and visibility (T, C, 33) float64 (0 where no person was
        found).
    """
    from .silhouettes import _import_mediapipe, landmark_pixels

    mp_pose = _import_mediapipe("landmark detection")
    px, vis = [], []
    with mp_pose.Pose(static_image_mode=True, model_complexity=model_complexity) as pose:
        for f in frames:
            C = f.shape[0]
            p, v = np.zeros((C, 33, 2)), np.zeros((C, 33))
            for c in range(C):
                w, h = int(sizes[c, 0]), int(sizes[c, 1])
                img = f[c, :, :h, :w].permute(1, 2, 0).contiguous().cpu().numpy()
                res = pose.process(img)
                if res.pose_landmarks is None:
                    continue
                p[c], v[c] = landmark_pixels(res.pose_landmarks, w, h)
            px.append(p)
            vis.append(v)
    return torch.from_numpy(np.stack(px)), torch.from_numpy(np.stack(vis))


def triangulate_landmarks(pixels: torch.Tensor, visibility: torch.Tensor, rig: CameraRig,
                          min_visibility: float = 0.5):
    """3D landmarks from several views, with the left/right labelling of each view checked.

    Args:
        pixels: (C, 33, 2) BlazePose pixels per camera.
        visibility: (C, 33) in [0, 1].
        rig: the C cameras.
        min_visibility: views below this do not vote for a landmark.

    Returns:
        points (33, 3) world metres, reprojection error (33,) pixels (RMS over the voting views),
        and swapped (C,) bool: the views whose left/right labels were exchanged.

    Raises:
        TorchmocapError: fewer than two cameras found the person.
    """
    check_shape(pixels, [str(len(rig)), "33", "2"], "pixels")
    rig = rig.to(pixels.device, torch.float64)
    pixels = pixels.double()
    visibility = visibility.double()
    found = visibility.amax(1) > 0
    if int(found.sum()) < 2:
        raise TorchmocapError(f"first-frame landmarks: the person was found in {int(found.sum())} camera(s), need 2")
    C = len(rig)
    origins, _ = rig.pixel_to_ray(pixels[:, :1])
    best = None
    for combo in itertools.product([False, True], repeat=C - 1):
        sw = (False,) + combo
        px = torch.stack([pixels[c, _SWAP] if sw[c] else pixels[c] for c in range(C)])
        vs = torch.stack([visibility[c, _SWAP] if sw[c] else visibility[c] for c in range(C)])
        w = torch.where(vs >= min_visibility, vs, torch.zeros_like(vs))
        _, d = rig.pixel_to_ray(px)
        X = triangulate_rays(origins, d, w)
        uv, _ = rig.project(X)
        e2 = ((uv - px) ** 2).sum(-1)
        err = float((w * e2).sum() / w.sum().clamp(min=1e-9))
        if best is None or err < best[0]:
            rms = torch.sqrt((w * e2).sum(0) / w.sum(0).clamp(min=1e-9))
            best = (err, X, rms, torch.tensor(sw))
    _, X, rms, sw = best
    # settle the global mirror with the nose: the subject's left is up x forward
    fwd = X[LM["nose"]] - 0.5 * (X[LM["left_ear"]] + X[LM["right_ear"]])
    up = torch.tensor([0.0, 0.0, 1.0], dtype=X.dtype)
    left = torch.linalg.cross(up, fwd)
    lr = (X[LM["left_hip"]] - X[LM["right_hip"]]) + (X[LM["left_shoulder"]] - X[LM["right_shoulder"]])
    if float(lr @ left) < 0:
        X, rms, sw = X[_SWAP], rms[_SWAP], ~sw
    return X, rms, sw


#: The joints that a BlazePose landmark marks (shoulders, elbows, wrists, hips, knees, ankles).
LANDMARK_JOINTS: tuple[str, ...] = tuple(j for j in names.JOINTS if j in LM)


def joint_reprojection(joints: torch.Tensor, pixels: torch.Tensor, visibility: torch.Tensor, rig: CameraRig,
                       min_visibility: float = 0.5) -> torch.Tensor:
    """Distance in each image between the tracked joint centres, projected, and the 2D landmarks.

    A quality measure without ground truth: for each frame, camera and joint of
    :data:`LANDMARK_JOINTS`, the pixel distance between the projected joint centre and the
    detected landmark. Each view's left/right labelling is the one that fits the projected
    joints better (BlazePose swaps the sides on some back views). The landmarks are not joint
    centres (BlazePose's hip is placed higher and more lateral than the hip joint centre, for
    one), so this is a consistency check between two estimates, not an error.

    Args:
        joints: (T, J, 3) world joint centres (NaN rows for frames not tracked).
        pixels: (T, C, 33, 2) BlazePose pixels.
        visibility: (T, C, 33) in [0, 1].
        rig: the C cameras.
        min_visibility: landmarks below this visibility are not compared.

    Returns:
        (T, C, L) pixel distances, L = len(:data:`LANDMARK_JOINTS`); NaN where the landmark is not
        visible, the frame has no joints or the joint is behind the camera.
    """
    T, C = pixels.shape[:2]
    check_shape(joints, [str(T), str(names.NUM_JOINTS), "3"], "joints")
    check_shape(pixels, [str(T), str(len(rig)), "33", "2"], "pixels")
    rig64 = rig.to("cpu", torch.float64)
    jidx = [names.JOINT_INDEX[j] for j in LANDMARK_JOINTS]
    lidx = torch.tensor([LM[j] for j in LANDMARK_JOINTS])
    swap = torch.as_tensor(_SWAP)
    uv, depth = rig64.project(joints.detach().to("cpu", torch.float64)[:, jidx].reshape(-1, 3))  # (C, T*L, 2)
    L = len(jidx)
    uv = uv.reshape(C, T, L, 2).permute(1, 0, 2, 3)  # (T, C, L, 2)
    depth = depth.reshape(C, T, L).permute(1, 0, 2)
    px = pixels.detach().to("cpu", torch.float64)
    vis = visibility.detach().to("cpu", torch.float64)
    out = []
    for idx in (lidx, swap[lidx]):
        d = (px[:, :, idx] - uv).norm(dim=-1)
        ok = (vis[:, :, idx] >= min_visibility) & (depth > 0) & torch.isfinite(d)
        out.append(torch.where(ok, d, torch.full_like(d, float("nan"))))
    straight, swapped = out
    use_swap = torch.nanmean(swapped, dim=-1) < torch.nanmean(straight, dim=-1)  # (T, C); NaN compares False
    return torch.where(use_swap[..., None], swapped, straight)
