"""Tracker options for the tests of the solver and the tracker.

Most of these tests were written against the settings a solve or a ``Tracker`` built in Python had
before the tracker's options became the run config's ``track`` node (the run's defaults differ:
25 iterations, damping 1e-3, a 10 cm gate, a 45° normal test, coarse stages on). The tests keep
exercising those settings, now named here instead of implied: 15 iterations, damping 1e-4, no
distance gate, no normal test, the 2 cm voxel backend, a contour-ray pair weighing one point pair;
for the tracker no coarse stages, a symmetric first-frame solve and a 0.3 m per-frame coarse gate.
"""
from __future__ import annotations

import math
from dataclasses import replace

from torchmocap.track.options import FirstFrameOptions, FrameOptions, LandmarkOptions, SolveOptions, TermOptions, TrackOptions

BASE_SOLVE = SolveOptions(iterations=15, damping=1e-4, max_distance=math.inf, max_normal_angle_deg=None,
                          nn_voxel_size=0.02)
BASE_TERMS = TermOptions(silhouette_weight=1.0)


def solve_options(**changes) -> SolveOptions:
    """The tests' solve options with ``changes``."""
    return replace(BASE_SOLVE, **changes)


def term_options(**changes) -> TermOptions:
    """The tests' term options with ``changes``."""
    return replace(BASE_TERMS, **changes)


def track_options(solve: SolveOptions | None = None, terms: TermOptions | None = None, first_frame: dict | None = None,
                  frames: dict | None = None, landmarks: dict | None = None) -> TrackOptions:
    """The tests' tracker options; ``first_frame`` / ``frames`` / ``landmarks``: changed fields."""
    ff = {"iterations": 40, "coarse_iterations": 0, "symmetric": True, **(first_frame or {})}
    fr = {"coarse_iterations": 0, "coarse_distance": 0.3, **(frames or {})}
    return TrackOptions(solve=solve or BASE_SOLVE, terms=terms or BASE_TERMS, first_frame=FirstFrameOptions(**ff),
                        frames=FrameOptions(**fr), landmarks=LandmarkOptions(**(landmarks or {})))
