"""Helpers shared by the calibration readers: building float64 rigs and naming errors.

Every reader returns per-camera numpy arrays; :func:`build_rig` stacks them into a
:class:`~torchmocap.cameras.CameraRig` in float64 and pads distortion vectors of different
lengths with zeros.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import cv2
import numpy as np
import torch

from ..cameras import CameraRig
from ..errors import CalibrationError


@dataclass
class CameraRecord:
    """One camera as read from a file, in OpenCV conventions (world-to-camera, metres)."""

    name: str
    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    dist: np.ndarray  # (k,)
    size: tuple[int, int]  # (width, height)
    extra: dict = field(default_factory=dict)


def as_array(value: Any, shape: Sequence[int], what: str, where: str) -> np.ndarray:
    """A float64 array of ``shape`` from a parsed value, or a CalibrationError naming ``where``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{where}: {what} is not numeric ({e})") from None
    if arr.size != int(np.prod(shape)):
        raise CalibrationError(
            f"{where}: {what} should have shape {tuple(shape)}, got {arr.shape} ({arr.size} values)"
        )
    return arr.reshape(shape)


def as_size(value: Any, where: str) -> tuple[int, int]:
    """(width, height) as integers from a 2-sequence of numbers."""
    arr = as_array(value, (2,), "size [width, height]", where)
    if not np.all(np.isfinite(arr)) or np.any(np.abs(arr - np.round(arr)) > 1e-6):
        raise CalibrationError(f"{where}: image size must be two whole numbers, got {arr.tolist()}")
    return int(round(arr[0])), int(round(arr[1]))


def as_dist(value: Any, where: str) -> np.ndarray:
    """A flat distortion vector with a length OpenCV knows (0, 4, 5, 8, 12 or 14)."""
    arr = np.asarray(value if value is not None else [], dtype=np.float64).reshape(-1)
    if arr.size not in (0, 4, 5, 8, 12, 14):
        raise CalibrationError(
            f"{where}: distortion must have 4, 5, 8, 12 or 14 coefficients (OpenCV order "
            f"k1, k2, p1, p2[, k3, ...]), got {arr.size}"
        )
    return arr


def rodrigues_to_matrix(rvec: np.ndarray) -> np.ndarray:
    """(3,) Rodrigues vector to a (3, 3) rotation matrix, float64, via OpenCV."""
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


def matrix_to_rodrigues(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix to a (3,) Rodrigues vector, float64, via OpenCV."""
    return cv2.Rodrigues(np.asarray(R, dtype=np.float64).reshape(3, 3))[0].reshape(3)


def build_rig(records: Sequence[CameraRecord], source: str, fmt: str, warnings: list[str] | None = None,
              meta: dict | None = None) -> CameraRig:
    """Stack camera records into a float64 :class:`CameraRig`.

    Args:
        records: the cameras in file order.
        source: file name used in messages.
        fmt: format tag stored in ``rig.meta["format"]``.
        warnings: non-fatal warnings gathered while reading.
        meta: extra metadata to keep.
    """
    if not records:
        raise CalibrationError(f"{source}: no cameras found")
    k = max(max(r.dist.size for r in records), 4)
    dist = np.zeros((len(records), k))
    for i, r in enumerate(records):
        dist[i, : r.dist.size] = r.dist
    f64 = torch.float64
    rig = CameraRig(
        [r.name for r in records],
        torch.as_tensor(np.stack([r.K for r in records]), dtype=f64),
        torch.as_tensor(np.stack([r.R for r in records]), dtype=f64),
        torch.as_tensor(np.stack([r.t for r in records]), dtype=f64),
        torch.as_tensor(dist, dtype=f64),
        torch.as_tensor([list(r.size) for r in records], dtype=torch.long),
    )
    rig.meta.update(meta or {})
    rig.meta["format"] = fmt
    rig.meta["source"] = source
    rig.meta["warnings"] = list(warnings or [])
    rig.meta["sizes_guessed"] = [r.name for r in records if r.extra.get("size_guessed")]
    extras = {r.name: r.extra for r in records if r.extra}
    if extras:
        rig.meta["cameras"] = extras
    return rig


def rig_to_records(rig: CameraRig) -> list[CameraRecord]:
    """The cameras of a rig as float64 numpy records (for the writers)."""
    K = rig.K.detach().cpu().double().numpy()
    R = rig.R.detach().cpu().double().numpy()
    t = rig.t.detach().cpu().double().numpy()
    dist = rig.dist.detach().cpu().double().numpy()
    sizes = rig.sizes.detach().cpu().numpy()
    return [
        CameraRecord(n, K[c], R[c], t[c], dist[c], (int(sizes[c, 0]), int(sizes[c, 1])))
        for c, n in enumerate(rig.names)
    ]
