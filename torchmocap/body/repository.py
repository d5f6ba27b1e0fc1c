"""The repository of body models: load it (no anny needed) and pick a model by stature and volume.

The artefact ``torchmocap/data/repository.npz`` is built by ``scripts/build_repository.py``
(see :mod:`torchmocap.body.build`). Topology, vertex labels and skin weights are shared by all
models and stored once; per-model vertices are int16 multiples of ``vertex_quantum`` (0.1 mm).

Selection metric (:meth:`Repository.select`): the distance between a query (s, v) and model i is

    d_i = sqrt( ((s − s_i) / σ_s)² + ((v − v_i) / σ_v)² )

with σ_s and σ_v the standard deviations of stature and volume over the whole repository, so
that one unit is "one repository-spread" along each axis and neither metres nor cubic metres
dominate.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from torchmocap import names
from torchmocap.body.model import ArticulatedModel
from torchmocap.errors import TorchmocapError

DEFAULT_PATH = Path(__file__).resolve().parents[1] / "data" / "repository.npz"
"""The shipped artefact."""

_SEXES = ("male", "female")


#: The visual hull's volume over the body's, (mean, SD) by camera count: rings of cameras at 1.0 and
#: 2.2 m, 4 m from the subject, 1 cm strict carve of exact masks, 8 repository bodies in three poses
#: at three headings (``scripts/hull_volume_factors.py``; its held-out bodies: mean corrected error
#: +2.6 / +1.4 / +0.8 %, worst single frame 26 / 17 / 9 % with 4 / 6 / 8 cameras).
HULL_VOLUME_FACTORS: dict[int, tuple[float, float]] = {4: (1.5746, 0.1884), 6: (1.2324, 0.0791), 8: (1.1297, 0.0473)}


def hull_volume_factor(num_cameras: int) -> tuple[float, float]:
    """(factor, SD) of :data:`HULL_VOLUME_FACTORS` for a camera count, linear in between, the
    nearest measured count outside (fewer than 4 cameras hold even more phantom volume)."""
    ks = sorted(HULL_VOLUME_FACTORS)
    c = min(max(int(num_cameras), ks[0]), ks[-1])
    for a, b in zip(ks[:-1], ks[1:]):
        if a <= c <= b:
            w = (c - a) / (b - a)
            fa, fb = HULL_VOLUME_FACTORS[a], HULL_VOLUME_FACTORS[b]
            return fa[0] + w * (fb[0] - fa[0]), fa[1] + w * (fb[1] - fa[1])
    return HULL_VOLUME_FACTORS[c]


@dataclass
class Repository:
    """All models of the repository as numpy arrays (M models, V vertices).

    Attributes:
        vertices_q: (M, V, 3) int16; vertices = vertices_q × vertex_quantum (metres).
        vertex_quantum: metres per unit of ``vertices_q``.
        faces: (F, 3) shared triangles.
        labels: (V,) shared segment label per vertex.
        skin_weights: (V, S) shared skin weights (rows sum to 1 after loading).
        joints: (M, J, 3) rest joint centres.
        rest_frames: (M, S, 4, 4) rest anatomical frames.
        stature: (M,) metres. volume: (M,) cubic metres.
        phenotype: (M, P) anny phenotype values, named by ``phenotype_names``.
        landmarks: surface landmark name -> vertex index of the A-pose rest mesh
            (``left_acromion``, ``left_radiale``, ..., see
            :func:`torchmocap.body.build.surface_landmarks`); the A-pose measure of
            :meth:`landmark_distance`. Figure 2 uses :meth:`acromion_radiale` instead.
        source: provenance string.
    """

    vertices_q: np.ndarray
    vertex_quantum: float
    faces: np.ndarray
    labels: np.ndarray
    skin_weights: np.ndarray
    joints: np.ndarray
    rest_frames: np.ndarray
    stature: np.ndarray
    volume: np.ndarray
    phenotype: np.ndarray
    phenotype_names: tuple[str, ...]
    landmarks: dict[str, int]
    source: str = ""

    def __len__(self) -> int:
        return int(self.vertices_q.shape[0])

    @property
    def sex(self) -> np.ndarray:
        """(M,) ``"male"`` / ``"female"`` (anny gender: 0 = male, 1 = female)."""
        g = self.phenotype[:, self.phenotype_names.index("gender")]
        return np.where(g > 0.5, "female", "male")

    def vertices(self, i: int) -> np.ndarray:
        """(V, 3) float64 rest vertices of model ``i``."""
        return self.vertices_q[i].astype(np.float64) * self.vertex_quantum

    def scales(self) -> tuple[float, float]:
        """(σ_s, σ_v): the spreads used to normalise the selection distance."""
        return float(np.std(self.stature)), float(np.std(self.volume))

    def select(
        self,
        stature: float,
        volume: float,
        sex: Optional[str] = None,
        k: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest models to a subject's stature and volume (see the module docstring).

        Args:
            stature: metres (e.g. the hull's height).
            volume: cubic metres (e.g. the hull's volume).
            sex: ``"male"``, ``"female"`` or None (all models).
            k: how many models to return.

        Returns:
            indices (k,) into the repository and their distances (k,), nearest first.

        Raises:
            TorchmocapError: for a non-finite or non-positive stature/volume, an unknown sex,
                or k outside [1, number of candidates].
        """
        for name, value in (("stature", stature), ("volume", volume)):
            if not np.isfinite(value) or value <= 0:
                raise TorchmocapError(f"select: {name} must be a positive finite number, got {value}")
        candidates = np.arange(len(self))
        if sex is not None:
            if sex not in _SEXES:
                raise TorchmocapError(f"select: sex must be one of {_SEXES} or None, got {sex!r}")
            candidates = candidates[self.sex == sex]
        if not 1 <= k <= len(candidates):
            raise TorchmocapError(f"select: k must be in [1, {len(candidates)}], got {k}")
        s_scale, v_scale = self.scales()
        d = np.hypot((stature - self.stature[candidates]) / s_scale,
                     (volume - self.volume[candidates]) / v_scale)
        order = np.argsort(d, kind="stable")[:k]
        return candidates[order], d[order]

    def model(
        self, i: int, dtype: torch.dtype = torch.float32, device: Optional[torch.device] = None
    ) -> ArticulatedModel:
        """Model ``i`` as an :class:`ArticulatedModel` (on ``device``, in ``dtype``)."""
        if not 0 <= int(i) < len(self):
            raise TorchmocapError(f"model: index must be in [0, {len(self)}), got {i}")
        i = int(i)
        w = self.skin_weights.astype(np.float64)
        w = w / w.sum(1, keepdims=True)
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), device=device)  # noqa: E731
        phen = {n: float(v) for n, v in zip(self.phenotype_names, self.phenotype[i])}
        return ArticulatedModel(
            vertices=t(self.vertices(i)).to(dtype),
            faces=t(self.faces.astype(np.int64)),
            labels=t(self.labels.astype(np.int64)),
            skin_weights=t(w).to(dtype),
            joints=t(self.joints[i]).to(dtype),
            rest_frames=t(self.rest_frames[i]).to(dtype),
            stature=float(self.stature[i]),
            volume=float(self.volume[i]),
            sex=str(self.sex[i]),
            phenotype=phen,
            name=f"anny_{i:03d}",
        )

    def joint_distance(self, a: str, b: str) -> np.ndarray:
        """(M,) distance between two named joints of every model (e.g. upper-arm length)."""
        ia, ib = names.JOINT_INDEX[a], names.JOINT_INDEX[b]
        return np.linalg.norm(self.joints[:, ia] - self.joints[:, ib], axis=-1)

    def landmark_distance(
        self, a: str, b: str, along: Optional[tuple[str, str]] = None
    ) -> np.ndarray:
        """(M,) distance between two surface landmarks of every model, on the A-pose rest mesh.

        With ``("left_acromion", "left_radiale", along=("left_shoulder", "left_elbow"))`` this is
        the earlier, A-pose Figure 2 measure (arm abducted ~42°, elbow flexed), kept for
        comparison; ANSUR II measures with the arms hanging, see :meth:`acromion_radiale`.

        Args:
            a, b: landmark names (see ``landmarks``).
            along: optional (joint, joint): measure only the component along the axis between
                these two joints (ANSUR measures acromion–radiale "parallel to the long axis
                of the upper arm": ``along=("left_shoulder", "left_elbow")``).
        """
        ia, ib = self.landmarks[a], self.landmarks[b]
        d = (self.vertices_q[:, ib].astype(np.float64)
             - self.vertices_q[:, ia].astype(np.float64)) * self.vertex_quantum
        if along is None:
            return np.linalg.norm(d, axis=-1)
        axis = (self.joints[:, names.JOINT_INDEX[along[1]]]
                - self.joints[:, names.JOINT_INDEX[along[0]]]).astype(np.float64)
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        return np.abs((d * axis).sum(-1))

    def acromion_radiale(self, side: str = "left") -> np.ndarray:
        """(M,) acromion–radiale length in ANSUR II's posture, metres: the Figure 2 measure.

        Arms hanging with the elbows straight (posed with the repository's own skin weights),
        acromion and radiale picked once by an anatomical rule on the builder's reference man
        and carried to every model as face points of the shared topology, measured along the
        posed (vertical) shoulder->elbow axis; see
        :func:`torchmocap.body.ansur.ansur_arm_length` (numpy/torch only, no anny).
        The older A-pose measure is ``landmark_distance("left_acromion", "left_radiale",
        along=("left_shoulder", "left_elbow"))``.

        Args:
            side: ``"left"`` or ``"right"``.
        """
        from torchmocap.body.ansur import ansur_arm_length
        from torchmocap.body.build import reference_model_index

        w = self.skin_weights.astype(np.float64)
        return ansur_arm_length(self.vertices_q.astype(np.float64) * self.vertex_quantum,
                                self.joints, self.faces, w / w.sum(1, keepdims=True),
                                reference_model_index(self.phenotype), side)


def load_repository(path: Optional[str | Path] = None) -> Repository:
    """Load the repository artefact (default: the shipped ``torchmocap/data/repository.npz``).

    Raises:
        TorchmocapError: naming the file, when it is missing or lacks a field.
    """
    path = Path(path) if path is not None else DEFAULT_PATH
    if not path.is_file():
        raise TorchmocapError(f"{path}: body repository not found (build it with "
                              "scripts/build_repository.py)")
    with np.load(path, allow_pickle=False) as z:
        try:
            repo = Repository(
                vertices_q=z["vertices_q"], vertex_quantum=float(z["vertex_quantum"]),
                faces=z["faces"], labels=z["labels"], skin_weights=z["skin_weights"],
                joints=z["joints"], rest_frames=z["rest_frames"], stature=z["stature"],
                volume=z["volume"], phenotype=z["phenotype"],
                phenotype_names=tuple(str(s) for s in z["phenotype_names"]),
                landmarks={str(n): int(i) for n, i in
                           zip(z["landmark_names"], z["landmark_vertices"])},
                source=str(z["source"]),
            )
            segment_names = tuple(str(s) for s in z["segment_names"])
        except KeyError as err:
            raise TorchmocapError(f"{path}: missing field {err} in the body repository") from err
    if segment_names != names.SEGMENTS:
        raise TorchmocapError(f"{path}: segment names {segment_names} differ from "
                              f"torchmocap.names.SEGMENTS")
    return repo


def fit_phenotype(stature: float, volume: float, sex: str = "male", **kwargs):
    """Continuous phenotype fit with anny (optional; see :func:`torchmocap.body.build.fit_phenotype`).

    Returns:
        (phenotype dict, :class:`ArticulatedModel`).

    Raises:
        ImportError: when anny is not installed.
    """
    from torchmocap.body.build import fit_phenotype as _fit

    return _fit(stature, volume, sex=sex, **kwargs)
