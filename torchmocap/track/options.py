"""The tracker's options: one typed tree, which is also the ``track`` node of the run config.

:class:`TrackOptions` groups the knobs by what they act on:

- :class:`SolveOptions` (``track.solve``): every Gauss–Newton / Levenberg–Marquardt solve;
- :class:`TermOptions` (``track.terms``): the weights of the cost's residual terms;
- :class:`FirstFrameOptions` (``track.first_frame``): how the first frame is started;
- :class:`FrameOptions` (``track.frames``): how every later frame is started;
- :class:`LandmarkOptions` (``track.landmarks``): the 2D-landmark start and anchors;
- :class:`RefineOptions` (``track.refine``): the functional joint-centre refinement passes.

The defaults here are the defaults of ``torchmocap run`` and of a :class:`~torchmocap.track.Tracker`
built in Python alike; :func:`torchmocap.config.load_config` builds these very classes, so a value
is checked (``__post_init__``) when the config loads, under its config key. What each knob did on
the benchmark is recorded in ``docs/tracking.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

from ..errors import ConfigError

__all__ = [
    "SolveOptions",
    "TermOptions",
    "FirstFrameOptions",
    "FrameOptions",
    "LandmarkOptions",
    "RefineOptions",
    "TrackOptions",
    "INITS",
]

#: First-frame starts.
INITS = ("auto", "centroid", "hypotheses", "landmarks")


def _at_least(key: str, value: float, low: float, strict: bool = False) -> None:
    bad = value <= low if strict else value < low
    if bad or (isinstance(value, float) and math.isnan(value)):
        rel = ">" if strict else ">="
        raise ConfigError(f"config key '{key}': expected {rel} {low}, got {value}")


def _one_of(key: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"config key '{key}': {value!r} is not one of {list(choices)}")


@dataclass
class SolveOptions:
    """``track.solve``: one articulated ICP solve (the inner loop of every frame)."""

    iterations: int = 25
    """ICP iterations of a regular solve (fresh correspondences and one damped Gauss–Newton step
    each)."""
    damping: float = 1e-3
    """Initial Levenberg–Marquardt damping factor (relative to the diagonal)."""
    max_trials: int = 8
    """Damping increases tried per iteration before the step is given up."""
    xtol: float = 1e-6
    """Converged when the largest step component (rad or m) falls below this."""
    ftol: float = 1e-10
    """... or when the relative decrease of the cost falls below this."""
    backend: str = "kdtree"
    """Nearest-neighbour backend: kdtree | voxel | brute."""
    nn_voxel_size: float = 0.01
    """Voxel edge (m) of the ``voxel`` backend."""
    cache_nn: bool = True
    """Keep model -> hull neighbours between iterations and re-query only the points that may have
    changed neighbour (exact backends; same results, fewer queries)."""
    max_distance: float = 0.10
    """Pairs farther apart than this (m) are rejected (``.inf``: no gate)."""
    max_normal_angle_deg: Optional[float] = 45.0
    """Pairs whose normals differ by more than this (degrees) are rejected; None: off. Model points
    on the inner side of an arm lie inside the hull's phantom volume next to the trunk: their
    nearest hull point faces the other way, and this test drops them."""
    symmetric: bool = False
    """Also match each hull point to its nearest model point (pulls the model into the hull's
    phantom volume)."""

    def __post_init__(self) -> None:
        _at_least("track.solve.iterations", self.iterations, 0)
        _at_least("track.solve.max_trials", self.max_trials, 1)
        _at_least("track.solve.damping", self.damping, 0)
        _at_least("track.solve.xtol", self.xtol, 0)
        _at_least("track.solve.ftol", self.ftol, 0)
        _at_least("track.solve.nn_voxel_size", self.nn_voxel_size, 0, strict=True)
        _at_least("track.solve.max_distance", self.max_distance, 0, strict=True)
        if self.max_normal_angle_deg is not None and not 0 <= self.max_normal_angle_deg <= 180:
            raise ConfigError("config key 'track.solve.max_normal_angle_deg': expected null or a value in "
                              f"[0, 180], got {self.max_normal_angle_deg}")
        from .correspond import NN_BACKENDS

        _one_of("track.solve.backend", self.backend, tuple(NN_BACKENDS))

    @property
    def min_normal_cos(self) -> float | None:
        """cos of ``max_normal_angle_deg`` (None: no normal test)."""
        d = self.max_normal_angle_deg
        return None if d is None else math.cos(math.radians(d))


@dataclass
class TermOptions:
    """``track.terms``: the residual terms of the cost (weights in units of one point pair)."""

    w_point: float = 1.0
    """Weight w_H of the point term (per model-hull pair)."""
    w_joint: float = 100.0
    """Global weight w_G of the soft-joint term, times the per-joint weights. One joint then weighs
    about as much as the points of a small segment; much larger values make the joints practically
    hard, smaller ones let them drift."""
    joint_weights: dict[str, float] = field(default_factory=dict)
    """Per-joint multipliers of w_G, by joint name."""
    hard_joints: bool = False
    """Hard-joint mode: w_G becomes ``hard_joint_weight``, for comparison."""
    hard_joint_weight: float = 1e6
    """The joint weight of the hard-joint mode."""
    skinning: bool = True
    """Pose the model points by linear blend skinning over their two heaviest segments (the
    model's own skin weights) instead of rigidly with one segment."""
    silhouette_weight: float = 2.0
    """Weight of each silhouette contour ray's pair (the ray through a contour pixel must graze
    the model), in a frame's regular solve of the real pass; 0: off. The rays are the hull stage's
    (``hull.contour_rays``; set that to 0 as well to skip making them)."""
    ray_min_cos: float = 0.5
    """A ray's model point must have its normal within ``acos`` of this of the ray's outward
    direction."""
    temporal_weight: float = 0.0
    """Weight of a temporal prior on each segment's orientation towards the frame's predicted pose
    (per rad²; 0: off)."""
    knee_hinge_weight: float = 20.0
    """Soft hinge at each knee: thigh and shank turn the knee's flexion axis (the thigh's
    medio-lateral axis) alike (per squared unit-vector difference; 0: off)."""
    elbow_hinge_weight: float = 20.0
    """The same soft hinge at each elbow (it also holds the forearm's twist)."""
    wrist_weight: float = 0.0
    """Soft rotational spring at each wrist: forearm and hand turn two axes of the forearm's frame
    alike (0: off)."""
    limit_weight: float = 0.0
    """One-sided flexion limits at the knees and elbows: a joint flexed less than its minimum costs
    ``w (sin(min) - sin(flexion))^2`` (0: off)."""
    knee_min_flexion_deg: float = -5.0
    """The knees' smallest flexion (degrees; negative: hyperextension) under ``limit_weight``."""
    elbow_min_flexion_deg: float = -5.0
    """The elbows' smallest flexion (degrees) under ``limit_weight``."""

    def __post_init__(self) -> None:
        _at_least("track.terms.w_point", self.w_point, 0, strict=True)
        for key in ("w_joint", "hard_joint_weight", "silhouette_weight", "temporal_weight", "knee_hinge_weight",
                    "elbow_hinge_weight", "wrist_weight", "limit_weight"):
            _at_least(f"track.terms.{key}", getattr(self, key), 0)
        if not -1 <= self.ray_min_cos <= 1:
            raise ConfigError(f"config key 'track.terms.ray_min_cos': expected a value in [-1, 1], got {self.ray_min_cos}")
        from ..names import JOINTS

        for j, w in self.joint_weights.items():
            if j not in JOINTS:
                raise ConfigError(f"config key 'track.terms.joint_weights.{j}': unknown joint; known: {list(JOINTS)}")
            _at_least(f"track.terms.joint_weights.{j}", w, 0)

    @property
    def joint_weight(self) -> float:
        """The effective global joint weight: ``w_joint``, or ``hard_joint_weight`` in hard mode."""
        return self.hard_joint_weight if self.hard_joints else self.w_joint


@dataclass
class FirstFrameOptions:
    """``track.first_frame``: the start of the first tracked frame."""

    init: str = "auto"
    """auto (``heading_hypotheses`` yaws and the heading of the centre-of-volume trajectory, when
    the subject travels, all scored by :func:`~torchmocap.track.start.fit_score`), centroid (the
    trajectory's heading alone when the subject travels, else the yaws: faster, but a subject who
    turns or steps in place can lock into a mirror), hypotheses (the yaws alone) or landmarks (the
    MediaPipe segmenter's 2D body landmarks, triangulated: a start pose, beside the yaws, and an
    anchor term in every frame; needs ``silhouettes.method: mediapipe``)."""
    heading_hypotheses: int = 8
    """Yaw hypotheses solved as one batch."""
    min_travel: float = 0.1
    """Centre travel (m) needed to take a heading from the trajectory."""
    window: int = 8
    """Frames over which the best start and the best one facing the other way are both tracked
    until their mean fit scores separate (1: decide on the first frame)."""
    decisive_margin: float = 0.1
    """Relative gap of the mean fit scores that ends the start window early."""
    min_margin: float = 0.03
    """A gap still below this at the end of the window flags its frames (``heading``), unless the
    trajectory settles it (the subject walks towards one of the two)."""
    score_distance: float = 0.05
    """Truncation distance (m) of the fit score."""
    screen_points: int = 2000
    """Hull points (evenly strided, each pair weighted by the stride; 0: all) of the coarse stage
    that screens the candidates before the two kept ones get the full solve."""
    iterations: int = 40
    """ICP iterations of the first frame's regular solve."""
    coarse_iterations: int = 20
    """Iterations of a coarse stage before that solve: joints weighted ``coarse_joint_weight``,
    symmetric matching, a 0.3 m gate and no normal test (0: off)."""
    coarse_joint_weight: float = 1e4
    """Joint weight of the coarse stages (nearly hard joints); the per-frame coarse stage uses it
    too."""
    symmetric: bool = False
    """Match in both directions in the first frame's regular solve."""

    def __post_init__(self) -> None:
        _one_of("track.first_frame.init", self.init, INITS)
        _at_least("track.first_frame.heading_hypotheses", self.heading_hypotheses, 1)
        _at_least("track.first_frame.min_travel", self.min_travel, 0)
        _at_least("track.first_frame.window", self.window, 1)
        _at_least("track.first_frame.decisive_margin", self.decisive_margin, 0)
        _at_least("track.first_frame.min_margin", self.min_margin, 0)
        _at_least("track.first_frame.score_distance", self.score_distance, 0, strict=True)
        _at_least("track.first_frame.screen_points", self.screen_points, 0)
        _at_least("track.first_frame.iterations", self.iterations, 0)
        _at_least("track.first_frame.coarse_iterations", self.coarse_iterations, 0)
        _at_least("track.first_frame.coarse_joint_weight", self.coarse_joint_weight, 0)


@dataclass
class FrameOptions:
    """``track.frames``: the start of every frame after the first."""

    constant_velocity: bool = True
    """Predict each frame's start from the two frames before it."""
    coarse_iterations: int = 10
    """Iterations of a coarse stage before every later frame's regular solve: nearly hard joints,
    both matching directions, a ``coarse_distance`` gate and no normal test (0: off). It catches
    limbs that move farther between frames than ``track.solve.max_distance``."""
    coarse_distance: float = 0.2
    """The gate (m) of that per-frame coarse stage."""
    coarse_points: int = 0
    """Hull points that per-frame coarse stage uses (evenly strided, each hull -> model pair
    weighted by the stride; 0: all of them)."""
    min_points: int = 50
    """Frames with fewer hull points are flagged and keep the previous pose."""

    def __post_init__(self) -> None:
        _at_least("track.frames.coarse_iterations", self.coarse_iterations, 0)
        _at_least("track.frames.coarse_distance", self.coarse_distance, 0, strict=True)
        _at_least("track.frames.coarse_points", self.coarse_points, 0)
        _at_least("track.frames.min_points", self.min_points, 1)


@dataclass
class LandmarkOptions:
    """``track.landmarks``: with ``track.first_frame.init: landmarks``."""

    weight: float = 20.0
    """Weight of the anchor term that pulls each joint's two segment predictions towards the
    triangulated, smoothed landmarks in every frame (per joint; 0: start poses only)."""
    restart: bool = False
    """Solve every frame from both the previous pose and the landmarks' pose; keep the lower cost."""
    smooth: int = 9
    """Savitzky–Golay window (frames, odd; 0 or 1: off) of the landmark smoothing."""
    max_error_px: float = 25.0
    """Landmarks whose reprojection RMS exceeds this are not used."""

    def __post_init__(self) -> None:
        _at_least("track.landmarks.weight", self.weight, 0)
        _at_least("track.landmarks.smooth", self.smooth, 0)
        if self.smooth > 1 and self.smooth % 2 == 0:
            raise ConfigError(f"config key 'track.landmarks.smooth': expected odd (or 0/1: off), got {self.smooth}")
        _at_least("track.landmarks.max_error_px", self.max_error_px, 0, strict=True)


@dataclass
class RefineOptions:
    """``track.refine``: functional joint-centre refinement (SCoRE on the tracked segments)."""

    passes: int = 1
    """Refinement passes: the joints are re-estimated from the soft segments' relative motion and
    the sequence is tracked again (0: the model's joints). Each pass tracks the sequence once more."""
    joint_scale: float = 0.05
    """w_G is multiplied by this in the passes whose poses feed the refinement."""
    joint_prior: float = 0.3
    """Weight of the model's joint position in the refinement (fixes what the motion leaves open)."""
    warm_start: bool = False
    """In the passes after the first, start every frame from the previous pass's pose and run only
    the regular solve."""

    def __post_init__(self) -> None:
        _at_least("track.refine.passes", self.passes, 0)
        _at_least("track.refine.joint_scale", self.joint_scale, 0, strict=True)
        _at_least("track.refine.joint_prior", self.joint_prior, 0)


@dataclass
class TrackOptions:
    """``track``: everything the tracker is told."""

    solve: SolveOptions = field(default_factory=SolveOptions)
    terms: TermOptions = field(default_factory=TermOptions)
    first_frame: FirstFrameOptions = field(default_factory=FirstFrameOptions)
    frames: FrameOptions = field(default_factory=FrameOptions)
    landmarks: LandmarkOptions = field(default_factory=LandmarkOptions)
    refine: RefineOptions = field(default_factory=RefineOptions)
