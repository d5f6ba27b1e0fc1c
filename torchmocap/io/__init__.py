"""File exports and imports: CSV, OpenSim TRC/MOT, C3D (ezc3d), BVH and glTF (GLB, write only).

Each format lives in its own submodule (``torchmocap.io.csv``, ``.trc``, ``.mot``, ``.c3d``,
``.bvh``) with a writer and a reader; missing frames (NaN) are written as the format's gaps and
read back as NaN. Submodules are imported on use so that ``import torchmocap.io`` stays light.
"""
from __future__ import annotations

import importlib

__all__ = ["csv", "trc", "mot", "c3d", "bvh", "gltf"]


def __getattr__(name: str):
    if name in __all__:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
