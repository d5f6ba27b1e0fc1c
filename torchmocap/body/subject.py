"""A subject's own body, kept between trials: ``subject.npz``.

Every run folder has one (its fitted shape and the joints the last pass tracked with). Fitted on a
functional calibration trial (``torchmocap subject --capture ROM --out subject.npz``: the trial's
range of motion moves every joint, so the joints refined from the segments' relative motion are
the subject's own), it is then given to every later trial of that person
(``torchmocap run --subject subject.npz``): the body is not selected, scaled or fitted again, and
its joints are used as they are.

Fields (numpy ``.npz``, no pickles): ``format_version``, ``coefficients`` (k,) and ``scale`` in
the shape space (:mod:`torchmocap.body.shape_space`) the ``shape_space`` string names, ``joints``
(14, 3) rest joint centres (metres, the rest frame of :mod:`torchmocap.body.model`), ``sex``,
``stature``, ``volume``, ``hip_width`` (of the body at those coefficients), ``source`` (the
capture it came from).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from torchmocap import names
from torchmocap.errors import TorchmocapError

FORMAT_VERSION = 1


@dataclass
class Subject:
    coefficients: np.ndarray
    scale: float
    joints: np.ndarray
    sex: str = "unknown"
    stature: float = float("nan")
    volume: float = float("nan")
    hip_width: float = float("nan")
    source: str = ""
    shape_space: str = ""

    def model(self, space, dtype: torch.dtype = torch.float32, device: Optional[torch.device] = None,
              name: str = "subject"):
        """The subject's :class:`~torchmocap.body.ArticulatedModel`: the shape at its coefficients,
        with the stored joints (and the rest frames of those joints and the shape's landmarks)."""
        from torchmocap.body.build import anatomical_frames
        from torchmocap.body.model import ArticulatedModel
        from torchmocap.body.shape_space import LANDMARK_NAMES

        beta = torch.as_tensor(self.coefficients, dtype=torch.float64)
        if beta.shape[0] > space.num_components:
            raise TorchmocapError(f"subject ({self.source}): {beta.shape[0]} shape coefficients, the shape "
                                  f"space has {space.num_components}")
        base = space.model(beta, self.scale, sex=self.sex, name=name, dtype=torch.float64)
        joints = torch.as_tensor(self.joints, dtype=torch.float64)
        pts = space.points(beta, self.scale)
        lms = {n: pts[None, names.NUM_JOINTS + i] for i, n in enumerate(LANDMARK_NAMES)}
        frames = anatomical_frames(joints[None], lms)[0]
        t = lambda a: a.to(device=device)  # noqa: E731
        return ArticulatedModel(t(base.vertices).to(dtype), t(base.faces), t(base.labels),
                                t(base.skin_weights).to(dtype), t(joints).to(dtype), t(frames).to(dtype),
                                float(base.stature), float(base.volume), sex=self.sex, phenotype={}, name=name)


def save_subject(path: str | Path, subject: Subject) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, format_version=np.int32(FORMAT_VERSION),
             coefficients=np.asarray(subject.coefficients, dtype=np.float64),
             scale=np.float64(subject.scale), joints=np.asarray(subject.joints, dtype=np.float64),
             joint_names=np.array(names.JOINTS), sex=np.array(subject.sex), stature=np.float64(subject.stature),
             volume=np.float64(subject.volume), hip_width=np.float64(subject.hip_width),
             source=np.array(subject.source), shape_space=np.array(subject.shape_space))
    return path


def load_subject(path: str | Path) -> Subject:
    """Read a ``subject.npz``.

    Raises:
        TorchmocapError: naming the file, when it is missing, not a subject file, or holds joints
            other than :data:`torchmocap.names.JOINTS`, or non-finite values.
    """
    path = Path(path)
    if not path.is_file():
        raise TorchmocapError(f"{path}: subject file not found (write one with `torchmocap subject`, or take "
                              "subject.npz from a run folder)")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise TorchmocapError(f"{path}: not a subject file ({err})") from err
    with z:
        try:
            version = int(z["format_version"])
            if version > FORMAT_VERSION:
                raise TorchmocapError(f"{path}: subject format {version} is newer than this torchmocap "
                                      f"reads ({FORMAT_VERSION})")
            jn = tuple(str(s) for s in z["joint_names"])
            sub = Subject(coefficients=z["coefficients"].astype(np.float64), scale=float(z["scale"]),
                          joints=z["joints"].astype(np.float64), sex=str(z["sex"]), stature=float(z["stature"]),
                          volume=float(z["volume"]), hip_width=float(z["hip_width"]), source=str(z["source"]),
                          shape_space=str(z["shape_space"]))
        except KeyError as err:
            raise TorchmocapError(f"{path}: missing field {err} in the subject file") from err
    if jn != names.JOINTS or sub.joints.shape != (names.NUM_JOINTS, 3):
        raise TorchmocapError(f"{path}: joints {jn} {sub.joints.shape} differ from torchmocap.names.JOINTS")
    if not (np.isfinite(sub.coefficients).all() and np.isfinite(sub.joints).all() and np.isfinite(sub.scale)
            and sub.scale > 0):
        raise TorchmocapError(f"{path}: non-finite coefficients, joints or scale")
    return sub
