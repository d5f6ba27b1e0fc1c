"""Typed run configuration, in the style of training jobs.

A run is described by :class:`RunConfig`, an OmegaConf structured config. YAML files in
``configs/`` and dotted ``key=value`` overrides on the command line are merged onto the defaults
with validation: an unknown key raises :class:`~torchmocap.errors.ConfigError` naming the key, and
a value of the wrong type names the key and the value. The resolved config is saved as plain YAML
into the run folder; loading that file back reproduces the run.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .errors import ConfigError


@dataclass
class SilhouetteConfig:
    method: str = "auto"
    """auto | masks | plate | median | mediapipe. auto: the capture's silhouettes/ if present, else
    its background plates if present, else a temporal-median plate."""
    params: dict[str, Any] = field(default_factory=dict)
    """Overrides of :class:`torchmocap.silhouettes.SilhouetteParams` fields (thresholds, morphology,
    components), e.g. ``silhouettes.params.intensity_threshold=0.12``."""
    median_frames: int = 25
    """Frames sampled for the temporal-median background when there is no plate."""
    mediapipe_threshold: float = 0.5
    """Person probability above which a pixel is foreground (learned segmenter)."""
    mediapipe_complexity: int = 1
    """BlazePose model complexity 0, 1 or 2 (learned segmenter)."""


@dataclass
class CalibrationConfig:
    refine: str = "none"
    """none | landmarks. landmarks: before carving, turn each camera about its centre so that
    MediaPipe's body landmarks of ``refine_frames`` frames reproject consistently
    (:func:`torchmocap.calibration.refine.refine_rotations`; needs the mediapipe extra). The
    turns and the reprojection offsets before and after go to report.json, the refined
    cameras to calibration_refined.toml."""
    refine_frames: int = 20
    """Evenly spaced frames whose landmarks drive the refinement."""
    refine_prior: float = 3.0
    """Cost of a 1-degree turn in squared pixels of mean reprojection error."""
    refine_warn_deg: float = 1.0
    """Warn when a camera turns by more than this (a calibration that far off should be redone)."""


@dataclass
class HullConfig:
    voxel_size: float = 0.01
    """Finest voxel edge, metres."""
    bounds: Optional[list[float]] = None
    """Carving volume [xmin, ymin, zmin, xmax, ymax, zmax] in metres; None: from the cameras'
    common view, clipped to ``max_extent`` around the origin."""
    max_extent: list[float] = field(default_factory=lambda: [2.5, 2.5, 2.2])
    """Size (x, y, z) of the default volume centred on the origin, the floor at z = 0."""
    min_views: int = 2
    """A voxel is kept only if at least this many cameras see it, and none sees it as background."""
    coarse_to_fine: bool = True
    """Use the coarse-to-fine carve (identical result to the dense carve, faster)."""
    max_surface_points: int = 15000
    """Hull surface points passed to the tracker per frame (evenly thinned beyond this)."""
    surface_offset: float = 0.0
    """Surface points are boundary-voxel centres moved outward along their normals by this fraction
    of the voxel size (a boundary voxel's centre lies on average half a voxel inside the surface)."""
    coarse_voxel_size: float = 0.05
    """Voxel size of the coarse first pass that finds the carving volume when ``bounds`` is None."""
    coarse_min_views: Optional[int] = None
    """Views needed by the coarse pass (None: C - C // 4, e.g. 3 of 4, 6 of 8): over the whole
    cameras' region, voxels seen by only two cameras form phantom blobs larger than the subject."""
    coarse_frames: int = 5
    """Evenly spaced frames carved by the coarse first pass."""
    margin: float = 0.25
    """Padding (m) around the coarse pass's box of the subject."""


@dataclass
class BodyConfig:
    model: Optional[int] = None
    """Repository model index; None selects by stature and volume."""
    select_frames: int = 5
    """Number of first valid frames whose hull stature and volume choose the model."""
    sex: Optional[str] = None
    """Restrict selection to 'female' or 'male'."""
    num_points: int = 5000
    """Model surface points used by the ICP. On the benchmark's tuning cells (fifth landing, with
    the joint refinement) 3000 -> 5000 took 8 cameras from 27.9 to 27.1 mm (clean; every cell
    better) and 28.0 to 27.4 mm (noisy), 4 cameras from 52.1 to 53.8 mm (clean) and 73.8 to
    64.5 mm (noisy); 6000 had been worse before that landing's silhouettes (38.7 -> 39.9 mm)."""
    scale_to_stature: bool = True
    """Scale the selected model uniformly to the hull's stature (the highest hull top over the
    selection frames)."""
    max_scale: float = 0.08
    """The scale stays within 1 ± this."""
    min_skin_weight: float = 0.0
    """ICP model points come only from faces whose vertices all weigh at least this on their own
    segment (0 = the whole surface). With rigid points (``icp.skinning: false``) 0.8 keeps the skin
    that blends between segments out, for the soft joints to absorb (the default before the
    seventh landing); with skinning the blended skin is modelled and the whole surface is used
    (tuning cells, 8 cameras clean: 0.8 / 0.5 / 0 gave 25.7 / 23.5 / 23.7 mm)."""
    hull_volume_factor: float = 1.15
    """The hull's volume is divided by this before matching it to model volumes. A visual hull
    over-estimates the body, more with fewer cameras and coarser voxels: 8 ring cameras and 1 cm
    voxels gave 1.12-1.20 on standing repository bodies (tests/test_body.py); the 4-camera
    Pose2Sim demo uses 1.3."""


@dataclass
class ICPConfig:
    iterations: int = 25
    """Gauss-Newton iterations per frame (fresh correspondences each). On the benchmark's tuning
    cells (with the elbow hinge) 15 / 25 / 40 gave 67.4 / 61.2 / 65.6 mm with 8 cameras and
    129.1 / 118.3 mm (15 / 25) with 4."""
    w_point: float = 1.0
    """Weight w_H of the point term."""
    w_joint: float = 100.0
    """Global weight w_G of the soft-joint term."""
    joint_weights: dict[str, float] = field(default_factory=dict)
    """Per-joint multipliers of w_G, by joint name."""
    hard_joints: bool = False
    """Hard-joint mode: w_G = 1e6, for comparison."""
    backend: str = "kdtree"
    """Nearest-neighbour backend: kdtree | voxel | brute."""
    max_distance: float = 0.10
    """Correspondences farther than this (m) are rejected."""
    symmetric: bool = False
    """Also use hull -> model correspondences (pulls the model into the hull's phantom volume)."""
    max_normal_angle_deg: Optional[float] = 45.0
    """Reject pairs whose normals differ by more than this (degrees); None: off. Model points on
    the inner side of an arm lie inside the hull's phantom volume next to the trunk: their nearest
    hull point faces the other way, and this test drops them."""
    init: str = "centroid"
    """First frame: centroid (heading from the centre-of-volume trajectory, hypotheses when the
    subject does not travel), hypotheses (always try ``heading_hypotheses`` yaws) or landmarks
    (the MediaPipe segmenter's 2D body landmarks, triangulated: a start pose, and an anchor term
    in every frame; needs ``silhouettes.method: mediapipe``)."""
    landmark_weight: float = 20.0
    """With ``init: landmarks``: weight of the anchor term that pulls each joint's two segment
    predictions towards the triangulated, smoothed 2D landmarks in every frame (per joint, in
    units of one point pair's weight; 0: start poses only)."""
    temporal_weight: float = 0.0
    """Weight of a temporal prior on each segment's orientation towards the frame's predicted
    pose (per rad², in units of one point pair; 0: off). It holds the twist of limbs that the
    surface leaves free, which otherwise flips and makes joint angles jump."""
    knee_hinge_weight: float = 20.0
    """Weight of a soft hinge at each knee (:mod:`torchmocap.track.priors`): thigh and shank must turn
    the knee's flexion axis (the thigh's medio-lateral axis) alike, which leaves flexion free and
    holds the shank's ab/adduction and twist against the thigh that the surface leaves loose
    (in units of one point pair per squared unit-vector difference; 0: off)."""
    elbow_hinge_weight: float = 20.0
    """The same soft hinge at each elbow: upper arm and forearm turn the elbow's flexion axis (the
    upper arm's medio-lateral axis) alike. It also holds the forearm's twist (pronation and
    supination are then not tracked); the wrist's position does not depend on that twist.
    Chosen on the benchmark's tuning cells (8 cameras, clean): mean joint error 84.0 mm without,
    74.2 / 67.4 / 73.4 mm at 10 / 20 / 60; 4 cameras 128.0 -> 129.1 mm at 20."""
    wrist_weight: float = 0.0
    """Weight of a soft rotational spring at each wrist: forearm and hand turn two axes of the
    forearm's frame alike, which holds the hand's whole rotation against the forearm (a hull
    says little about a hand's orientation; in units of one point pair; 0: off). Off: on the
    benchmark's tuning cells 5 / 20 / 100 gave 43.6 / 43.5 / 43.7 mm against 38.7 with 8
    cameras (85.9 against 77.0 mm with 4 at 20), though the tracked hands spun by up to 170 deg
    against the forearms without it."""
    limit_weight: float = 0.0
    """Weight of one-sided flexion limits at the knees and elbows: a joint flexed less than
    ``knee_min_flexion_deg`` / ``elbow_min_flexion_deg`` (over-extended) costs
    ``w (sin(min) - sin(flexion))^2`` (:func:`torchmocap.track.priors.limit_cost`; in units of one
    point pair; 0: off). Off: on the benchmark's tuning cells 20 / 100 / 1000 gave 42.4 / 38.8 /
    43.9 mm against 38.7 with 8 cameras and 76.0 / 77.8 / 88.0 against 77.0 with 4 (a first-frame knee bent
    -57 deg the wrong way was held at +14 deg, but the error did not fall)."""
    knee_min_flexion_deg: float = -5.0
    """The knees' smallest flexion (degrees, negative: hyperextension) under ``limit_weight``."""
    elbow_min_flexion_deg: float = -5.0
    """The elbows' smallest flexion (degrees) under ``limit_weight``."""
    landmark_restart: bool = False
    """With ``init: landmarks``: solve every frame from both the previous pose and the
    landmarks' pose, and keep the lower cost."""
    landmark_smooth: int = 9
    """With ``init: landmarks``: Savitzky–Golay window (frames, odd) of the landmark smoothing."""
    landmark_max_error_px: float = 25.0
    """With ``init: landmarks``: landmarks whose reprojection RMS exceeds this are not used."""
    heading_hypotheses: int = 8
    """Yaw hypotheses solved as one batch on the first frame."""
    first_frame_iterations: int = 40
    """ICP iterations on the first frame."""
    first_frame_coarse_iterations: int = 20
    """Iterations of a coarse first-frame stage (nearly hard joints, symmetric matching, 0.3 m gate)
    before the regular first-frame solve; 0 turns it off."""
    first_frame_symmetric: bool = False
    """Use hull -> model pairs as well in the regular first-frame solve."""
    constant_velocity: bool = True
    """Predict each frame from the two before it."""
    frame_coarse_iterations: int = 10
    """Iterations of a coarse stage before every later frame's regular solve: nearly hard
    joints, both matching directions, a ``frame_coarse_distance`` gate and no normal test
    (0: off). It catches limbs that move farther between frames than ``max_distance`` (a
    throwing arm at 15 fps moves 10-25 cm). Chosen on the benchmark's tuning cells: 8 cameras
    clean 61.2 mm without, 40.6 / 40.1 mm with 10 / 20 iterations at a 0.3 m gate, 38.7 mm with
    10 at 0.2 m; 4 cameras 118.3 -> 78.4 / 77.0 mm (0.3 / 0.2 m)."""
    frame_coarse_distance: float = 0.2
    """The gate (m) of that per-frame coarse stage."""
    frame_coarse_points: int = 0
    """Hull points that per-frame coarse stage uses (evenly strided, each hull -> model pair
    weighted by the stride; 0: all of them). The stage makes tracking about 2.5-3x slower (demo:
    2.1-2.6 -> 5.7-7.3 s); 3000 points: 4.4-5.1 s, tuning cells 38.7 -> 40.3 mm with 8 cameras,
    77.0 -> 76.7 mm with 4 (within the cells' scatter)."""
    skinning: bool = True
    """Pose the ICP's model points by linear blend skinning over their two heaviest segments
    (the model's own skin weights) instead of rigidly with one segment: the skin near a joint then
    follows both segments and pulls on both (docs/tracking.md, "Skinned model points"). On the
    benchmark's tuning cells, with ``body.min_skin_weight`` 0: 8 cameras clean 26.1 -> 23.7 mm,
    4 cameras clean 44.5 -> 41.3 mm; the pelvis's rotation drift 4.4 -> 2.5 degrees."""
    refine_joints: int = 1
    """Passes of functional joint-centre refinement: the joints are re-estimated from the tracked
    segments' relative motion (SCoRE) and the sequence is tracked again (0: the model's joints).
    Each pass tracks the sequence once more. On the benchmark's tuning cells (6 per camera count
    and noise, with the fifth landing's silhouettes) one pass took 8 cameras from 28.9 to
    27.9 mm (clean; every cell improved) and 28.6 to 28.0 mm (noisy), 4 cameras from 55.2 to
    52.1 mm (clean) and 75.9 to 73.8 mm (noisy); two passes gave 28.4 mm (8 cameras clean).
    Before that landing (arms lost in some cells) one pass had made them worse."""
    refine_joint_scale: float = 0.05
    """w_G is multiplied by this in the passes whose poses feed the refinement (tuning cells, 8
    cameras clean: 0.01 / 0.05 / 0.2 gave 27.7 / 27.9 / 28.1 mm, 0.01 losing the first throw cell
    by 1.4 mm)."""
    silhouette_weight: float = 2.0
    """Weight of each silhouette contour ray's pair (:mod:`torchmocap.contours`: the ray through
    a contour pixel must graze the model; in units of one point pair; 0: off), in the real
    tracking pass (not the refinement pass). The rays come from the carve's full-resolution
    masks; those that miss the hull by more than two voxels are dropped; the coarse stages do
    not use them. Chosen on the benchmark's tuning cells (6 per row, weight 2): 8 cameras clean
    27.1 -> 26.1 mm, 4 cameras clean 53.8 -> 44.5 (with the rays in the coarse stages too:
    25.9 and 49.7; noisy, so: 8 cameras 27.4 -> 26.4, 4 cameras 64.5 -> 46.9). An earlier
    variant from the down-sampled masks: weights 1 / 2 / 5 gave 48.2 / 47.1 / 47.2 mm on
    subject 57's three 4-camera clean cells, 58.9 without."""
    silhouette_rays: int = 400
    """Contour rays per frame with ``silhouette_weight``, shared evenly by the cameras."""
    refine_warm_start: bool = False
    """In the passes after the first, start every frame from the previous pass's pose and run
    only the regular solve (no first-frame alignment, no per-frame coarse stage). On the
    benchmark's tuning cells: tracking about 1.45x faster and 8 cameras clean 27.1 -> 26.8 mm,
    but 4 cameras clean worse in 4 of 6 cells (57 throw 76.9 -> 146.3 mm: the real pass keeps
    what the softer first pass lost), hence off."""
    joint_prior: float = 0.3
    """Weight of the model's joint position in that refinement (fixes what the motion leaves open).
    Tuning cells, 8 cameras clean, one pass: 0.1 / 0.3 / 1.0 gave 28.5 / 27.9 / 28.5 mm."""
    damping: float = 1e-3
    """Levenberg damping."""


@dataclass
class OutputConfig:
    overlays: bool = True
    """Write overlay PNGs of the tracked model on camera frames."""
    overlay_frames: int = 3
    """Number of frames with overlays."""
    overlay_video: bool = False
    """Also write an overlay video (all cameras tiled, every tracked frame)."""
    overlay_video_max_side: int = 540
    """The video's camera tiles are rendered at most this many pixels on their longer side."""
    plots: bool = True
    """Write PNG plots and report.md."""


@dataclass
class RunConfig:
    device: str = "cpu"
    """cpu or cuda."""
    dtype: str = "float32"
    """float32 or float64 for the tensor stages (the normal equations are always float64)."""
    batch_size: int = 8
    """Frames per batch in the silhouette, hull and tracking stages."""
    threads: int = 1
    """torch CPU threads during a run (0: torch's default). The stages issue many small tensor
    operations; on a 2-core machine with any other load, 2 threads measured 5-25x slower than 1."""
    start: int = 0
    """First frame."""
    stop: Optional[int] = None
    """One past the last frame (None: all)."""
    seed: int = 0
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    silhouettes: SilhouetteConfig = field(default_factory=SilhouetteConfig)
    hull: HullConfig = field(default_factory=HullConfig)
    body: BodyConfig = field(default_factory=BodyConfig)
    icp: ICPConfig = field(default_factory=ICPConfig)
    output: OutputConfig = field(default_factory=OutputConfig)


def _merge(base: Any, other: Any, source: str) -> Any:
    try:
        return OmegaConf.merge(base, other)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or ""
        msg = str(e).splitlines()[0]
        if "not in struct" in msg or "Key '" in msg and "not" in msg:
            raise ConfigError(f"{source}: unknown config key '{key}'{_known_keys(base, key)}") from None
        raise ConfigError(f"{source}: invalid value for '{key}': {msg}") from None


def _known_keys(base: Any, key: str) -> str:
    """``"; known keys in 'icp': [...]"`` for an unknown ``key`` (empty when not found)."""
    parent = key.rsplit(".", 1)[0] if "." in key else ""
    try:
        node = OmegaConf.select(base, parent) if parent else base
        known = sorted(str(k) for k in node.keys())
    except Exception:  # not a mapping, or the parent itself is unknown
        return ""
    return f"; known keys in '{parent}': {known}" if parent else f"; known top-level keys: {known}"


def load_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> RunConfig:
    """Build a validated :class:`RunConfig` from defaults, an optional YAML file and overrides.

    Args:
        path: a YAML file with any subset of the fields.
        overrides: dotted ``key=value`` strings, e.g. ``icp.w_joint=5``.

    Raises:
        ConfigError: naming the unknown key or the bad value and where it came from.
    """
    cfg = OmegaConf.structured(RunConfig)
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        try:
            y = OmegaConf.load(p)
        except Exception as e:  # yaml errors
            raise ConfigError(f"{p}: not valid YAML ({e})") from None
        cfg = _merge(cfg, y, str(p))
    for o in overrides:
        if "=" not in o:
            raise ConfigError(f"override {o!r} is not key=value")
        try:
            dot = OmegaConf.from_dotlist([o])
        except OmegaConfBaseException as e:
            raise ConfigError(f"override {o!r}: {e}") from None
        cfg = _merge(cfg, dot, f"override {o!r}")
    obj = OmegaConf.to_object(cfg)
    validate(obj)
    return obj


def validate(cfg: RunConfig) -> None:
    """Check values that types alone cannot (choices and ranges)."""
    choices = {
        "device": (cfg.device.split(":")[0], ("cpu", "cuda")),
        "dtype": (cfg.dtype, ("float32", "float64")),
        "silhouettes.method": (cfg.silhouettes.method, ("auto", "masks", "plate", "median", "mediapipe")),
        "icp.backend": (cfg.icp.backend, ("kdtree", "voxel", "brute")),
        "icp.init": (cfg.icp.init, ("centroid", "hypotheses", "landmarks")),
        "calibration.refine": (cfg.calibration.refine, ("none", "landmarks")),
    }
    for key, (val, ok) in choices.items():
        if val not in ok:
            raise ConfigError(f"config key '{key}': {val!r} is not one of {list(ok)}")
    if cfg.hull.voxel_size <= 0:
        raise ConfigError(f"config key 'hull.voxel_size' must be positive, got {cfg.hull.voxel_size}")
    if cfg.calibration.refine_frames < 1:
        raise ConfigError(f"config key 'calibration.refine_frames' must be >= 1, got {cfg.calibration.refine_frames}")
    if cfg.calibration.refine_prior <= 0:
        raise ConfigError(f"config key 'calibration.refine_prior' must be positive, got {cfg.calibration.refine_prior}")
    if cfg.batch_size < 1:
        raise ConfigError(f"config key 'batch_size' must be >= 1, got {cfg.batch_size}")
    if cfg.hull.bounds is not None and len(cfg.hull.bounds) != 6:
        raise ConfigError("config key 'hull.bounds' must be [xmin, ymin, zmin, xmax, ymax, zmax]")
    from dataclasses import fields

    from .names import JOINTS
    from .silhouettes import SilhouetteParams

    known = {f.name for f in fields(SilhouetteParams)}
    for k in cfg.silhouettes.params:
        if k not in known:
            raise ConfigError(f"unknown config key 'silhouettes.params.{k}'; known: {sorted(known)}")

    if cfg.icp.init == "landmarks" and cfg.silhouettes.method != "mediapipe":
        raise ConfigError("config key 'icp.init': 'landmarks' needs silhouettes.method=mediapipe (the "
                          f"landmarks come from its pose model), got silhouettes.method={cfg.silhouettes.method!r}")
    for key in ("knee_hinge_weight", "elbow_hinge_weight", "temporal_weight", "landmark_weight"):
        if getattr(cfg.icp, key) < 0:
            raise ConfigError(f"config key 'icp.{key}' must be >= 0, got {getattr(cfg.icp, key)}")
    if cfg.icp.landmark_smooth > 1 and cfg.icp.landmark_smooth % 2 == 0:
        raise ConfigError(f"config key 'icp.landmark_smooth' must be odd (or 0/1: off), got {cfg.icp.landmark_smooth}")
    for j in cfg.icp.joint_weights:
        if j not in JOINTS:
            raise ConfigError(f"config key 'icp.joint_weights.{j}': unknown joint; known: {list(JOINTS)}")


def to_yaml(cfg: RunConfig) -> str:
    """The resolved config as plain YAML (no Python objects)."""
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


def save_config(cfg: RunConfig, path: str | Path) -> None:
    Path(path).write_text(to_yaml(cfg))
