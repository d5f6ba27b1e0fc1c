"""Per-frame quality of a tracked run: which frames may be wrong, and why.

A motion-capture result that looks plausible but is wrong is worse than an error, so every run
flags the frames whose fit says something is off. :func:`frame_flags` reads what the run already
measured and returns one record per problem::

    {"frame": 12, "camera": "cam03", "check": "iou", "reason": "silhouette IoU 0.41 in cam03 (its median 0.93)"}

(``camera`` is None when no single camera is to blame; ``check`` is one of ``not_tracked``,
``hull_cut``, ``heading``, ``iou``, ``iou_many``, ``iou_all``, ``angle``, ``jump``). The checks, each with its
threshold in :class:`QualityConfig` (the run config's ``quality`` node) or the tracker's options:

- **not tracked**: the tracker or the hull stage gave up on the frame (empty hull, too few
  points, a diverging fit);
- **hull cut**: the carving volume still cuts the subject off at one of its faces after it grew
  (:mod:`torchmocap.volume`): the hull lacks a head, a hand or the feet;
- **heading**: the tracker's start window could not tell the subject's front from its back
  (:mod:`torchmocap.track.start`; ``track.first_frame.min_margin``): the window's frames may be
  tracked facing the wrong way, left and right swapped;
- **silhouette IoU** of the posed model against one camera's mask, far below that camera's
  median over the run, or below the cameras' median when the camera's own is lower (a camera
  covered for some frames, a late video in all of them), or below an absolute floor in
  every camera (the model does not match the masks at all); when it drops in most cameras at once
  (at least half of them, and at least 3), one ``iou_many`` record without a camera: no camera
  is to blame, something besides the subject is in the masks (a second person crossing);
- **joint angles outside the anatomical range**: hip, knee and ankle angles beyond a generous
  range of motion (a foot turned over, a knee bent the wrong way, a swapped leg);
- **jumps**: a joint centre moving faster between two tracked frames than a body part does.

The thresholds are generous: the benchmark's clean cells and the demo raise no flag
(``tests/test_quality.py``). A whole-body flip keeps the outline, so no IoU check sees it: the
tracker's start window (:mod:`torchmocap.track.start`) decides front from back with a fit score
and flags the frames it could not decide.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .errors import ConfigError

__all__ = ["QualityConfig", "ANGLE_RANGES", "frame_flags", "summarize_flags", "matched_fraction",
           "mask_fault_records", "summarize_mask_faults"]

#: Generous ranges of motion (degrees) of the lower-limb angles (flexion, adduction, rotation) in
#: the conventions of :mod:`torchmocap.kinematics` (Plug-in Gait signs): the normal ranges
#: (hip flexion 120, extension 30, abduction 45, adduction 30, rotation 45 each way; knee
#: flexion 0-140; ankle dorsiflexion 20, plantarflexion 50, inversion 35, eversion 20) widened by
#: 20-40 degrees for tracking noise, the model's own chain and extreme motions.
ANGLE_RANGES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "hip": ((-60.0, 150.0), (-70.0, 60.0), (-75.0, 75.0)),
    "knee": ((-25.0, 165.0), (-35.0, 35.0), (-50.0, 50.0)),
    "ankle": ((-80.0, 60.0), (-60.0, 60.0), (-60.0, 60.0)),
}
_ANGLE_NAMES = ("flexion", "adduction", "rotation")


@dataclass
class QualityConfig:
    """``quality``: when a tracked frame is flagged (see :mod:`torchmocap.quality`)."""

    iou_drop: float = 0.25
    """A camera's IoU in a frame this far below its median over the run flags the frame and names
    the camera."""
    min_iou: float = 0.5
    """An IoU below this in every camera flags the frame (the model does not match the masks)."""
    angle_margin_deg: float = 0.0
    """Widens every range of :data:`ANGLE_RANGES` by this on both sides (negative: narrows)."""
    max_joint_speed: float = 15.0
    """A joint centre moving faster than this (m/s) between two tracked frames flags the later one
    (a throwing hand reaches about 10 m/s)."""
    min_matched_fraction: float = 0.5
    """The run fails (one line: what to install or set) when fewer than this fraction of the frames
    were tracked with the model matching the masks (not ``not_tracked``, not ``iou_all``): the
    silhouettes are unusable and the result would be garbage. 0: write such a run anyway."""

    def __post_init__(self) -> None:
        if not 0 <= self.min_matched_fraction <= 1:
            raise ConfigError(f"config key 'quality.min_matched_fraction': expected a value in [0, 1], "
                              f"got {self.min_matched_fraction}")
        for key in ("iou_drop", "min_iou", "max_joint_speed"):
            v = getattr(self, key)
            if not v >= 0:
                raise ConfigError(f"config key 'quality.{key}': expected >= 0, got {v}")


def _flag(out: list, frame: int, check: str, reason: str, camera: str | None = None) -> None:
    out.append({"frame": int(frame), "camera": camera, "check": check, "reason": reason})


def frame_flags(
    frames: Sequence[int],
    valid: np.ndarray,
    iou: np.ndarray,
    cameras: Sequence[str],
    angles: dict[str, np.ndarray],
    joint_centers: np.ndarray,
    times: np.ndarray,
    config: QualityConfig | None = None,
    not_tracked: dict[int, str] | None = None,
    hull_cut: dict[int, Sequence[str]] | None = None,
    heading: dict[int, str] | None = None,
) -> list[dict[str, Any]]:
    """The flags of a tracked run (see the module), sorted by frame.

    Args:
        frames: (T,) capture frame indices (what the flags name).
        valid: (T,) bool, the frame was tracked.
        iou: (T, C) silhouette IoU of the posed model per camera (NaN where not computed).
        cameras: the C camera names.
        angles: joint name -> (T, 3) degrees (flexion, adduction, rotation), e.g. ``left_knee``.
        joint_centers: (T, J, 3) metres (NaN on untracked frames).
        times: (T,) seconds.
        config: the thresholds (default :class:`QualityConfig`).
        not_tracked: frame index (position in ``frames``) -> why it was not tracked, optional.
        hull_cut: capture frame -> the faces of the carving volume that cut the subject off
            (:attr:`torchmocap.pipeline.HullSequence.cut`), optional.
        heading: frame index (position in ``frames``) -> why the subject may be tracked facing
            the wrong way (the start window could not tell front from back), optional.

    Returns:
        ``[{"frame", "camera", "check", "reason"}, ...]``.
    """
    q = config or QualityConfig()
    valid = np.asarray(valid, dtype=bool)
    out: list[dict[str, Any]] = []
    for t in np.nonzero(~valid)[0]:
        _flag(out, frames[t], "not_tracked", "not tracked" + (f": {not_tracked[t]}" if not_tracked and t in not_tracked else ""))
    for f, faces in sorted((hull_cut or {}).items()):
        _flag(out, f, "hull_cut", f"the carving volume cuts the subject off at its {', '.join(faces)} face(s)")
    for t, why in sorted((heading or {}).items()):
        _flag(out, frames[t], "heading", why)
    _iou_flags(out, frames, valid, np.asarray(iou, dtype=float), cameras, q)
    _angle_flags(out, frames, valid, angles, q)
    _jump_flags(out, frames, valid, np.asarray(joint_centers, dtype=float), np.asarray(times, dtype=float), q)
    return sorted(out, key=lambda r: (r["frame"], r["camera"] or "", r["reason"]))


def _iou_flags(out, frames, valid, iou, cameras, q: QualityConfig) -> None:
    if iou.size == 0 or not np.isfinite(iou).any():
        return
    with np.errstate(all="ignore"):
        own = np.nanmedian(np.where(valid[:, None], iou, np.nan), axis=0)  # (C,)
    # each camera against its own median, or against the cameras' usual one when its own is lower:
    # a camera wrong in most frames (a late video) has a low median of its own
    usual = float(np.nanmedian(own)) if np.isfinite(own).any() else np.nan
    med = np.where(np.isfinite(own) & (own < usual), usual, own)
    for t in np.nonzero(valid)[0]:
        row = iou[t]
        if not np.isfinite(row).any():
            continue
        if np.nanmax(row) < q.min_iou:
            _flag(out, frames[t], "iou_all", f"silhouette IoU below {q.min_iou} in every camera (best {np.nanmax(row):.2f}): "
                                  "the model does not match the masks")
            continue
        drop = [c for c in range(len(cameras))
                if np.isfinite(row[c]) and np.isfinite(med[c]) and row[c] < med[c] - q.iou_drop]
        if len(drop) >= max(3, math.ceil(len(cameras) / 2)):
            # no single camera to blame: something besides the subject is in most masks
            _flag(out, frames[t], "iou_many",
                  f"silhouette IoU far below its median in {len(drop)} of {len(cameras)} cameras "
                  f"({', '.join(cameras[c] for c in drop)}; worst {np.nanmin(row[drop]):.2f}): something besides the "
                  "subject is in the masks (a second person, a moved object, a change of light)")
            continue
        for c in drop:
            name = cameras[c]
            ref = (f"its median {own[c]:.2f}" if med[c] == own[c] else
                   f"the cameras' median {med[c]:.2f}; its own, {own[c]:.2f}, is far below theirs: a late or "
                   "unsynchronised video, a wrong calibration")
            _flag(out, frames[t], "iou", f"silhouette IoU {row[c]:.2f} in {name} ({ref})", name)


def _angle_flags(out, frames, valid, angles, q: QualityConfig) -> None:
    m = q.angle_margin_deg
    for joint, a in angles.items():
        kind = joint.split("_", 1)[-1]
        if kind not in ANGLE_RANGES:
            continue
        a = np.asarray(a, dtype=float)
        for k, (lo, hi) in enumerate(ANGLE_RANGES[kind]):
            lo, hi = lo - m, hi + m
            bad = valid & np.isfinite(a[:, k]) & ((a[:, k] < lo) | (a[:, k] > hi))
            for t in np.nonzero(bad)[0]:
                _flag(out, frames[t], "angle", f"{joint} {_ANGLE_NAMES[k]} {a[t, k]:.0f} deg outside [{lo:.0f}, {hi:.0f}]")


def _jump_flags(out, frames, valid, jc, times, q: QualityConfig) -> None:
    idx = np.nonzero(valid & np.isfinite(jc).all(axis=(1, 2)))[0]
    for a, b in zip(idx[:-1], idx[1:]):
        dt = times[b] - times[a]
        if not dt > 0:
            continue
        speed = np.linalg.norm(jc[b] - jc[a], axis=-1) / dt  # (J,)
        if speed.max() > q.max_joint_speed:
            _flag(out, frames[b], "jump", f"joint centres jump: {speed.max():.1f} m/s since frame {frames[a]} "
                                  f"(more than {q.max_joint_speed} m/s)")


def mask_fault_records(faults: dict[int, tuple[str, float]]) -> list[dict[str, Any]]:
    """``report.json``'s ``mask_faults``: the frames whose hull overruled one camera's mask
    (:attr:`torchmocap.pipeline.HullSequence.faults`), as ``{"frame", "camera", "share", "reason"}``.

    They are not frame flags: the hull kept what the other cameras agree on, so the frame is
    probably right; the camera's mask (a hole, a missed body part) is what to look at.
    """
    return [{"frame": int(f), "camera": cam, "share": round(float(share), 4),
             "reason": f"{cam}'s mask alone calls {100 * share:.0f}% of the hull background (a hole, a missed body "
                       "part or a wrong mask); the hull kept what the other cameras agree on"}
            for f, (cam, share) in sorted(faults.items())]


def summarize_mask_faults(records: list[dict[str, Any]]) -> str:
    """One line: in how many frames the hull overruled a camera, and which cameras."""
    per: dict[str, int] = {}
    for r in records:
        per[r["camera"]] = per.get(r["camera"], 0) + 1
    return (f"the hull overruled one camera's mask in {len(records)} frame(s) ("
            + ", ".join(f"{c}: {n}" for c, n in sorted(per.items(), key=lambda kv: (-kv[1], kv[0]))) + ")")


def summarize_flags(flags: list[dict[str, Any]], num_frames: int) -> str:
    """One line: how many frames are flagged, and by which checks (with the camera to blame)."""
    frames = {f["frame"] for f in flags}
    if not frames:
        return f"0/{num_frames}"
    kinds: dict[str, set] = {}
    for f in flags:
        key = f["check"] + (f" {f['camera']}" if f["camera"] else "")
        if f["check"] == "angle":
            key = "angle " + " ".join(f["reason"].split()[:2])  # e.g. "angle left_ankle adduction"
        kinds.setdefault(key, set()).add(f["frame"])
    top = sorted(kinds.items(), key=lambda kv: (-len(kv[1]), kv[0]))
    more = f"; {len(top) - 4} more" if len(top) > 4 else ""
    return f"{len(frames)}/{num_frames} (" + "; ".join(f"{k}: {len(v)}" for k, v in top[:4]) + more + ")"


def matched_fraction(flags: list[dict[str, Any]], num_frames: int) -> float:
    """The fraction of the frames tracked with the model matching the masks (no ``not_tracked``
    or ``iou_all`` flag)."""
    bad = {f["frame"] for f in flags if f["check"] in ("not_tracked", "iou_all")}
    return 1.0 - len(bad) / max(num_frames, 1)
