"""Articulated body models (15 segments, 14 joints) and the repository they are chosen from.

``model`` holds the pure functions and :class:`ArticulatedModel`; ``repository`` loads the shipped
artefact and selects by stature and volume; ``build`` (needs the optional ``anny`` package)
rebuilds the artefact.
"""
from torchmocap.body.model import (
    ArticulatedModel,
    forward_kinematics,
    forward_kinematics_loop,
    lbs,
    local_transforms,
    mesh_volume,
    rigid_transform,
    sample_surface,
    stature,
)
from torchmocap.body.repository import Repository, fit_phenotype, load_repository

__all__ = [
    "ArticulatedModel",
    "Repository",
    "fit_phenotype",
    "forward_kinematics",
    "forward_kinematics_loop",
    "lbs",
    "local_transforms",
    "load_repository",
    "mesh_volume",
    "rigid_transform",
    "sample_surface",
    "stature",
]
