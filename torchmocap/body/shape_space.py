"""The shape space: a linear basis of body shapes that moves the chain with the shape (no anny needed).

The artefact ``torchmocap/data/shape_space.npz`` is written by
``scripts/build_repository.py --shape-space`` (:func:`torchmocap.body.build.build_shape_space`):
a PCA over anny bodies (continuous phenotypes and local changes: belly, girths, limb lengths)
of the stacked rest vertices **and** the points of :data:`SHAPE_POINT_NAMES` (the 14 joints and
the distal landmarks that orient the end segments), so a body at coefficients ``β`` is

    x(β, α) = (1 + α) · (μ + Σ_k β_k B_k)          (scaled by 1 + α about the floor origin)

with one coefficient per standard deviation of the bodies it was built from. Joints and landmarks
come from the same ``β``; the rest anatomical frames are
:func:`~torchmocap.body.build.anatomical_frames` of them; topology, vertex labels and skin weights
are the repository's (shared by every body). Stature and volume are the mesh's.

The repository's models are points of this space (``repository_coefficients``), so selection gives
the shape fit (:mod:`torchmocap.body.shape_fit`) its start.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from torchmocap import names
from torchmocap.body.model import ArticulatedModel, mesh_volume, stature
from torchmocap.errors import TorchmocapError

DEFAULT_PATH = Path(__file__).resolve().parents[1] / "data" / "shape_space.npz"
"""The shipped artefact."""

LANDMARK_NAMES = ("head_top", "left_hand_end", "right_hand_end", "left_toe", "right_toe")
SHAPE_POINT_NAMES: tuple[str, ...] = names.JOINTS + LANDMARK_NAMES
"""The points carried besides the vertices (the builder's ``SHAPE_POINT_NAMES``)."""


def hip_width(joints: torch.Tensor) -> torch.Tensor:
    """(...,) distance between the hip joint centres of joints (..., J, 3)."""
    return (joints[..., names.JOINT_INDEX["left_hip"], :] - joints[..., names.JOINT_INDEX["right_hip"], :]).norm(dim=-1)


@dataclass
class ShapeSpace:
    """The basis and the repository's shared topology, as float64 tensors on the CPU.

    Attributes:
        mean: (D,) the mean body, D = 3 (V + P): V vertices then P points, flattened.
        components: (K, D) one standard deviation per row.
        num_vertices: V.
        faces, labels, skin_weights: the repository's shared topology (F, 3), (V,), (V, S).
        repository_coefficients: (M, K) the shipped repository's models in this space (by index
            of the full repository; :meth:`project` gives any other body's).
        sample_coefficients: (N, K) the random bodies the space was built from, with their
            ``sample_parameters`` (N, Q) named by ``parameter_names`` (anny phenotypes and local
            changes); their sex gives the per-sex prior (:meth:`prior`).
        source: provenance.
    """

    mean: torch.Tensor
    components: torch.Tensor
    num_vertices: int
    faces: torch.Tensor
    labels: torch.Tensor
    skin_weights: torch.Tensor
    repository_coefficients: torch.Tensor
    sample_coefficients: torch.Tensor
    sample_parameters: np.ndarray
    parameter_names: tuple[str, ...]
    source: str = ""

    @property
    def num_components(self) -> int:
        return int(self.components.shape[0])

    def _flat(self, beta: torch.Tensor, scale=None) -> torch.Tensor:
        beta = torch.as_tensor(beta, dtype=torch.float64)
        k = beta.shape[-1]
        if k > self.num_components:
            raise TorchmocapError(f"shape space: {k} coefficients given, the space has {self.num_components}")
        x = self.mean + beta @ self.components[:k]
        if scale is not None:
            x = x * torch.as_tensor(scale, dtype=torch.float64)[..., None]
        return x

    def vertices(self, beta: torch.Tensor, scale=None) -> torch.Tensor:
        """(..., V, 3) rest vertices at coefficients (..., k) (the first k components), times ``scale``."""
        x = self._flat(beta, scale)
        return x[..., : 3 * self.num_vertices].reshape(*x.shape[:-1], self.num_vertices, 3)

    def points(self, beta: torch.Tensor, scale=None) -> torch.Tensor:
        """(..., P, 3) the :data:`SHAPE_POINT_NAMES` points."""
        x = self._flat(beta, scale)
        return x[..., 3 * self.num_vertices:].reshape(*x.shape[:-1], -1, 3)

    def joints(self, beta: torch.Tensor, scale=None) -> torch.Tensor:
        """(..., J, 3) rest joint centres."""
        return self.points(beta, scale)[..., : names.NUM_JOINTS, :]

    def rest_frames(self, beta: torch.Tensor, scale=None) -> torch.Tensor:
        """(..., S, 4, 4) rest anatomical frames of the body's joints and landmarks."""
        from torchmocap.body.build import anatomical_frames

        p = self.points(beta, scale)
        lead = p.shape[:-2]
        p = p.reshape(-1, *p.shape[-2:])
        J = names.NUM_JOINTS
        lms = {n: p[:, J + i] for i, n in enumerate(LANDMARK_NAMES)}
        return anatomical_frames(p[:, :J], lms).reshape(*lead, names.NUM_SEGMENTS, 4, 4)

    def measures(self, beta: torch.Tensor, scale=None) -> dict[str, float]:
        """Stature (m), volume (m³) and hip width (m, between the hip joint centres) of one body."""
        v = self.vertices(beta, scale)
        return dict(stature=float(stature(v[None])[0]), volume=float(mesh_volume(v[None], self.faces)[0]),
                    hip_width=float(hip_width(self.joints(beta, scale))))

    def model(self, beta: torch.Tensor, scale: float = 1.0, sex: str = "unknown", name: str = "fitted",
              dtype: torch.dtype = torch.float32, device: Optional[torch.device] = None) -> ArticulatedModel:
        """The body at coefficients ``beta`` (k,) and ``scale`` as an :class:`ArticulatedModel`."""
        beta = torch.as_tensor(beta, dtype=torch.float64)
        v = self.vertices(beta, scale)
        m = self.measures(beta, scale)
        t = lambda a: a.to(device=device)  # noqa: E731
        return ArticulatedModel(
            vertices=t(v).to(dtype), faces=t(self.faces), labels=t(self.labels),
            skin_weights=t(self.skin_weights).to(dtype), joints=t(self.joints(beta, scale)).to(dtype),
            rest_frames=t(self.rest_frames(beta, scale)).to(dtype), stature=m["stature"], volume=m["volume"],
            sex=sex, phenotype={}, name=name)

    def project(self, vertices: torch.Tensor, joints: Optional[torch.Tensor] = None, k: Optional[int] = None
                ) -> torch.Tensor:
        """Least-squares coefficients (k,) of a body given by its rest vertices (V, 3) (and joints
        (J, 3): then the joints count as vertices do; the landmarks are left free)."""
        k = self.num_components if k is None else int(k)
        V = self.num_vertices
        rows = torch.arange(3 * V)
        target = torch.as_tensor(vertices, dtype=torch.float64).reshape(-1)
        if joints is not None:
            rows = torch.cat([rows, 3 * V + torch.arange(3 * names.NUM_JOINTS)])
            target = torch.cat([target, torch.as_tensor(joints, dtype=torch.float64).reshape(-1)])
        A = self.components[:k, rows].T
        return torch.linalg.lstsq(A, (target - self.mean[rows])[:, None]).solution[:, 0]

    def prior(self, sex: Optional[str] = None, k: Optional[int] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, SD) of the first k coefficients over the space's bodies of that sex (all: None)."""
        k = self.num_components if k is None else int(k)
        c = self.sample_coefficients[:, :k]
        if sex is not None:
            if sex not in ("male", "female"):
                raise TorchmocapError(f"shape space prior: sex must be 'male', 'female' or None, got {sex!r}")
            g = torch.as_tensor(self.sample_parameters[:, self.parameter_names.index("gender")])
            c = c[(g > 0.5) == (sex == "female")]
        return c.mean(0), c.std(0).clamp_min(1e-3)


def load_shape_space(path: Optional[str | Path] = None, repository=None) -> ShapeSpace:
    """Load the shape space (default: the shipped ``torchmocap/data/shape_space.npz``), with the
    topology of ``repository`` (default: the shipped repository).

    Raises:
        TorchmocapError: naming the file, when it is missing, lacks a field, or does not match the
            repository's vertex count.
    """
    from torchmocap.body.repository import load_repository

    path = Path(path) if path is not None else DEFAULT_PATH
    if not path.is_file():
        raise TorchmocapError(f"{path}: shape space not found (build it with "
                              "scripts/build_repository.py --shape-space)")
    repo = repository if repository is not None else load_repository()
    with np.load(path, allow_pickle=False) as z:
        try:
            V = int(z["num_vertices"])
            pn = tuple(str(s) for s in z["point_names"])
            space = ShapeSpace(
                mean=torch.from_numpy(z["mean"].astype(np.float64)),
                components=torch.from_numpy(z["components"].astype(np.float64)),
                num_vertices=V, faces=torch.from_numpy(repo.faces.astype(np.int64)),
                labels=torch.from_numpy(repo.labels.astype(np.int64)),
                skin_weights=torch.from_numpy(repo.skin_weights.astype(np.float64)),
                repository_coefficients=torch.from_numpy(z["repository_coefficients"].astype(np.float64)),
                sample_coefficients=torch.from_numpy(z["sample_coefficients"].astype(np.float64)),
                sample_parameters=z["sample_parameters"].astype(np.float64),
                parameter_names=tuple(str(s) for s in z["parameter_names"]),
                source=str(z["source"]),
            )
        except KeyError as err:
            raise TorchmocapError(f"{path}: missing field {err} in the shape space") from err
    if pn != SHAPE_POINT_NAMES:
        raise TorchmocapError(f"{path}: point names {pn} differ from {SHAPE_POINT_NAMES}")
    if V != repo.vertices_q.shape[1]:
        raise TorchmocapError(f"{path}: built for {V} vertices; the repository has {repo.vertices_q.shape[1]}")
    w = space.skin_weights
    space.skin_weights = w / w.sum(1, keepdim=True)
    return space
