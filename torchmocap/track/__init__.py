"""Articulated ICP with soft-joint constraints (paper, section 3.4), batched Gauss–Newton.

- :mod:`~torchmocap.track.options`: the tracker's typed options (the run config's ``track`` node);
- :mod:`~torchmocap.track.geometry`: segment transforms, increments, the posed model of a solve;
- :mod:`~torchmocap.track.terms`: the residual terms of the cost, each with its normal equations;
- :mod:`~torchmocap.track.correspond`: nearest-neighbour backends, gating, contour-ray pairs;
- :mod:`~torchmocap.track.solver`: :func:`solve_pose`, the damped Gauss–Newton loop;
- :mod:`~torchmocap.track.tracker`: :class:`Tracker`, sequences and the first-frame start;
- :mod:`~torchmocap.track.chain`: the consistent chain and functional joint centres;
- :mod:`~torchmocap.track.init_pose`: the start from 2D landmarks.
"""
from .chain import consistent_chain, functional_joints
from .geometry import apply_increment, joint_predictions, segment_centroids, transform_points
from .options import (
    FirstFrameOptions,
    FrameOptions,
    LandmarkOptions,
    RefineOptions,
    SolveOptions,
    TermOptions,
    TrackOptions,
)
from .solver import PoseSolution, solve_pose
from .terms import anchor_terms, jacobian, normal_equations, residuals
from .tracker import TrackResult, Tracker, centroid_alignment, heading_from_trajectory, yaw_hypotheses

__all__ = [
    "SolveOptions",
    "TermOptions",
    "FirstFrameOptions",
    "FrameOptions",
    "LandmarkOptions",
    "RefineOptions",
    "TrackOptions",
    "PoseSolution",
    "solve_pose",
    "Tracker",
    "TrackResult",
    "consistent_chain",
    "functional_joints",
    "apply_increment",
    "transform_points",
    "joint_predictions",
    "segment_centroids",
    "residuals",
    "jacobian",
    "normal_equations",
    "anchor_terms",
    "centroid_alignment",
    "yaw_hypotheses",
    "heading_from_trajectory",
]
