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
from .body.shape_fit import ShapeFitConfig
from .quality import QualityConfig
from .track.options import TrackOptions


@dataclass
class CaptureConfig:
    cameras: Optional[list[str]] = None
    """The cameras to use, by media name, in this order (None: every camera of the capture)."""
    camera_names: dict[str, str] = field(default_factory=dict)
    """Calibration camera name -> media name, for a calibration whose cameras are named otherwise
    than the videos or image folders, e.g. ``capture.camera_names.cam01=Camera_1``."""
    aspect: str = "letterbox"
    """How a video whose aspect ratio differs from its calibration was made: letterbox (scaled
    and padded, as ffmpeg's force_original_aspect_ratio does), crop, stretch, or error
    (docs/calibration.md)."""


@dataclass
class SilhouetteConfig:
    method: str = "auto"
    """auto | masks | plate | median | mediapipe. auto: the capture's silhouettes/ if present, else
    its background plates if present, else the learned segmenter if its extra is installed, else a
    temporal-median plate (report.json's ``silhouette_method`` says which)."""
    params: dict[str, Any] = field(default_factory=dict)
    """Overrides of :class:`torchmocap.silhouettes.SilhouetteParams` fields (thresholds, morphology,
    components), e.g. ``silhouettes.params.intensity_threshold=0.12``."""
    median_frames: int = 25
    """Frames sampled for the temporal-median background when there is no plate."""
    mediapipe_threshold: float = 0.5
    """Person probability above which a pixel is foreground (learned segmenter)."""
    mediapipe_complexity: int = 1
    """BlazePose model complexity 0, 1 or 2 (learned segmenter)."""
    colour_model: bool = False
    """``plate`` / ``median``: re-decide a band around each mask with a colour model of the subject
    and a graph cut (:mod:`torchmocap.colour_model`), so that clothing the colour of the wall
    behind it stays the subject; floor shadows within ``colour_model_floor_radius`` of the origin
    stay background. Off by default: anything near the subject that differs from the plate and
    does not reach past the band (a wall shadow, a lighting change) is added to the subject
    (docs/silhouettes.md has the measurements)."""
    colour_model_floor_radius: float = 3.0
    """Metres around the origin where the floor may carry the subject's shadow (colour model)."""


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
    """A fixed carving volume [xmin, ymin, zmin, xmax, ymax, zmax] in metres (frames whose subject
    touches its faces are flagged ``hull_cut``); None: volumes that follow the subject batch by
    batch and grow where it touches their faces (:mod:`torchmocap.volume`)."""
    max_extent: list[float] = field(default_factory=lambda: [3.0, 3.0, 3.0])
    """The largest (x, y, z) one batch's volume may grow to (z from the floor); also the volume
    around the origin when the coarse pass finds nothing."""
    min_views: int = 2
    """A voxel is kept only if at least this many cameras see it as foreground (and at most
    ``max_background_views`` as background)."""
    max_background_views: Any = "auto"
    """The most cameras that may call a kept voxel background: 0 is the strict visual hull, 1 the
    k-of-n carve that survives a hole in one camera's mask (a shirt the colour of the wall) at the
    price of phantom volume. ``auto`` (4 or more cameras, so that three views still agree; else 0):
    carve 1-of-n, and keep that hull only
    in frames where one camera is at fault (``fault_fraction``, ``fault_ratio``; report.json's
    ``mask_faults`` names the frame and the camera); every other frame gets exactly the strict hull."""
    fault_fraction: float = 0.06
    """``auto``: a camera is at fault when it alone calls at least this share of the 1-of-n hull's
    voxels background (clean 8-camera frames of the demo: at most 0.035)..."""
    fault_ratio: float = 2.0
    """... and at least this many times the share of any other camera (clean demo frames: at most
    1.35; the 1-of-n hull's own phantom voxels are vetoed by every camera alike), and at most half
    of the hull (a camera that vetoes more disagrees with everything, or another camera, covered,
    constrains nothing)."""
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
    """Evenly spaced frames carved by the coarse first pass (at least; see ``coarse_every``)."""
    coarse_every: int = 30
    """The coarse pass also carves at least one frame every this many frames: each batch's volume
    is interpolated between the coarse boxes around it (:mod:`torchmocap.volume`)."""
    margin: float = 0.25
    """Padding (m) around the subject's box (the coarse pass's, then the previous batch's), and the
    step by which a volume grows where the subject touches its faces."""
    contour_rays: int = 400
    """Silhouette contour rays per frame (:mod:`torchmocap.contours`), shared evenly by the cameras,
    from the carve's full-resolution masks; those that miss the hull by more than two voxels are
    dropped. The tracker pairs them with the model (``track.terms.silhouette_weight``); 0: none."""


@dataclass
class BodyConfig:
    model: Optional[int] = None
    """Repository model index; None selects by stature and volume."""
    select_frames: int = 5
    """Number of first valid frames whose hull stature and volume choose the model."""
    sex: Optional[str] = None
    """Restrict selection to 'female' or 'male'."""
    num_points: int = 5000
    """Model surface points used by the ICP (what other counts gave: docs/tracking.md)."""
    scale_to_stature: bool = True
    """Scale the selected model uniformly to the hull's stature (the highest hull top over the
    selection frames)."""
    max_scale: float = 0.08
    """The scale stays within 1 ± this."""
    min_skin_weight: float = 0.0
    """ICP model points come only from faces whose vertices all weigh at least this on their own
    segment (0 = the whole surface). With rigid points (``track.terms.skinning: false``) a high
    value keeps the skin that blends between segments out, for the soft joints to absorb; with
    skinning the blended skin is modelled (measurements: docs/tracking.md)."""
    fit: str = "shape"
    """``shape``: after the first tracking pass, fit the subject's own shape (the shape space's
    coefficients and a scale, :mod:`torchmocap.body.shape_fit`) to the contour rays, the hull
    surface and the chain of ``shape.frames`` frames, starting from the selected model; the
    later passes track the fitted body. ``none``: the selected (scaled) repository model."""
    shape: ShapeFitConfig = field(default_factory=ShapeFitConfig)
    """Options of ``fit: shape`` (:class:`~torchmocap.body.shape_fit.ShapeFitConfig`)."""
    subject: Optional[str] = None
    """A ``subject.npz`` (``torchmocap subject``, or any run folder's): track with that body and its
    joints as they are (no selection, scaling, shape fit or joint refinement); ``--subject`` of
    ``torchmocap run``."""
    stature: Optional[float] = None
    """The subject's measured stature (m), when the lab knows it: constrains the shape fit."""
    mass: Optional[float] = None
    """The subject's body mass (kg), when known: constrains the shape fit's volume
    (mass / :data:`~torchmocap.body.shape_fit.BODY_DENSITY`)."""
    hull_volume_factor: Any = 1.15
    """The hull's volume is divided by this before matching it to model volumes: a visual hull
    over-estimates the body, more with fewer cameras. ``auto``: by camera count from
    :data:`torchmocap.body.repository.HULL_VOLUME_FACTORS` (measured on exact masks of repository
    bodies, ``scripts/hull_volume_factors.py``: 4 cameras 1.57 ± 0.19, 6 1.23 ± 0.08, 8 1.13 ±
    0.05; docs/hull_volume_factors.md). Not the default: on the 4-camera demo (a heavy 1.92 m
    man, plate masks, true ratio 1.45) ``auto`` corrected the volume to -8 % and picked a lighter
    neighbour (41.1 -> 51.8 mm). report.json's model entry always gives the camera-count
    estimate and its ± 1 SD band (``hull_volume_for_cameras``). The 4-camera Pose2Sim demo uses
    1.45."""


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
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    silhouettes: SilhouetteConfig = field(default_factory=SilhouetteConfig)
    hull: HullConfig = field(default_factory=HullConfig)
    body: BodyConfig = field(default_factory=BodyConfig)
    track: TrackOptions = field(default_factory=TrackOptions)
    quality: QualityConfig = field(default_factory=QualityConfig)
    output: OutputConfig = field(default_factory=OutputConfig)


#: Keys of the former ``icp`` section (before 0.1.0's layout) and where they live now.
_RENAMED = {
    "icp.iterations": "track.solve.iterations",
    "icp.damping": "track.solve.damping",
    "icp.backend": "track.solve.backend",
    "icp.max_distance": "track.solve.max_distance",
    "icp.symmetric": "track.solve.symmetric",
    "icp.max_normal_angle_deg": "track.solve.max_normal_angle_deg",
    "icp.w_point": "track.terms.w_point",
    "icp.w_joint": "track.terms.w_joint",
    "icp.joint_weights": "track.terms.joint_weights",
    "icp.hard_joints": "track.terms.hard_joints",
    "icp.skinning": "track.terms.skinning",
    "icp.silhouette_weight": "track.terms.silhouette_weight",
    "icp.temporal_weight": "track.terms.temporal_weight",
    "icp.knee_hinge_weight": "track.terms.knee_hinge_weight",
    "icp.elbow_hinge_weight": "track.terms.elbow_hinge_weight",
    "icp.wrist_weight": "track.terms.wrist_weight",
    "icp.limit_weight": "track.terms.limit_weight",
    "icp.knee_min_flexion_deg": "track.terms.knee_min_flexion_deg",
    "icp.elbow_min_flexion_deg": "track.terms.elbow_min_flexion_deg",
    "icp.init": "track.first_frame.init",
    "icp.heading_hypotheses": "track.first_frame.heading_hypotheses",
    "icp.first_frame_iterations": "track.first_frame.iterations",
    "icp.first_frame_coarse_iterations": "track.first_frame.coarse_iterations",
    "icp.first_frame_symmetric": "track.first_frame.symmetric",
    "icp.constant_velocity": "track.frames.constant_velocity",
    "icp.frame_coarse_iterations": "track.frames.coarse_iterations",
    "icp.frame_coarse_distance": "track.frames.coarse_distance",
    "icp.frame_coarse_points": "track.frames.coarse_points",
    "icp.landmark_weight": "track.landmarks.weight",
    "icp.landmark_restart": "track.landmarks.restart",
    "icp.landmark_smooth": "track.landmarks.smooth",
    "icp.landmark_max_error_px": "track.landmarks.max_error_px",
    "icp.refine_joints": "track.refine.passes",
    "icp.refine_joint_scale": "track.refine.joint_scale",
    "icp.refine_warm_start": "track.refine.warm_start",
    "icp.joint_prior": "track.refine.joint_prior",
    "icp.silhouette_rays": "hull.contour_rays",
}


def _merge(base: Any, other: Any, source: str) -> Any:
    try:
        return OmegaConf.merge(base, other)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or ""
        msg = str(e).splitlines()[0]
        if "not in struct" in msg or "Key '" in msg and "not" in msg:
            if key == "icp":
                raise ConfigError(f"{source}: {_icp_hint(other)}") from None
            raise ConfigError(f"{source}: unknown config key '{key}'{_renamed(key) or _known_keys(base, key)}") from None
        raise ConfigError(f"{source}: invalid value for '{key}': {msg}") from None


def _icp_hint(other: Any) -> str:
    """The error for a config that still has the former ``icp`` section: each of its keys and where
    it lives now."""
    try:
        sub = OmegaConf.select(other, "icp")
        olds = [f"icp.{k}" for k in sub.keys()]
    except Exception:
        olds = []
    moves = ", ".join(f"'{k}' -> '{_RENAMED[k]}'" if k in _RENAMED else f"'{k}' (unknown)" for k in olds)
    return f"unknown config key 'icp': the 'icp' section is now 'track' ({moves or 'see docs/tracking.md'})"


def _renamed(key: str) -> str:
    """A hint for a key of the former ``icp`` section (empty for any other key)."""
    if key == "icp" or not key.startswith("icp"):
        return "; the 'icp' section is now 'track' (docs/tracking.md lists its keys)" if key == "icp" else ""
    new = _RENAMED.get(key)
    return f"; it is now '{new}'" if new else "; the 'icp' section is now 'track' (docs/tracking.md lists its keys)"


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
        overrides: dotted ``key=value`` strings, e.g. ``track.terms.w_joint=5``.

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
        if o.split("=", 1)[0] in _RENAMED:
            raise ConfigError(f"override {o!r}: '{o.split('=', 1)[0]}' is now '{_RENAMED[o.split('=', 1)[0]]}'")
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
    from .calibration.media import ASPECT_RULES

    choices = {
        "device": (cfg.device.split(":")[0], ("cpu", "cuda")),
        "dtype": (cfg.dtype, ("float32", "float64")),
        "silhouettes.method": (cfg.silhouettes.method, ("auto", "masks", "plate", "median", "mediapipe")),
        "calibration.refine": (cfg.calibration.refine, ("none", "landmarks")),
        "capture.aspect": (cfg.capture.aspect, ASPECT_RULES),
        "body.fit": (cfg.body.fit, ("none", "shape")),
        "body.shape.chain": (cfg.body.shape.chain, ("repass", "offsets", "none")),
    }
    for key, (val, ok) in choices.items():
        if val not in ok:
            raise ConfigError(f"config key '{key}': {val!r} is not one of {list(ok)}")
    if cfg.hull.voxel_size <= 0:
        raise ConfigError(f"config key 'hull.voxel_size' must be positive, got {cfg.hull.voxel_size}")
    if cfg.hull.contour_rays < 0:
        raise ConfigError(f"config key 'hull.contour_rays' must be >= 0, got {cfg.hull.contour_rays}")
    if cfg.calibration.refine_frames < 1:
        raise ConfigError(f"config key 'calibration.refine_frames' must be >= 1, got {cfg.calibration.refine_frames}")
    if cfg.calibration.refine_prior <= 0:
        raise ConfigError(f"config key 'calibration.refine_prior' must be positive, got {cfg.calibration.refine_prior}")
    if cfg.hull.coarse_every < 1 or cfg.hull.coarse_frames < 1:
        raise ConfigError("config keys 'hull.coarse_frames' and 'hull.coarse_every' must be >= 1")
    if cfg.batch_size < 1:
        raise ConfigError(f"config key 'batch_size' must be >= 1, got {cfg.batch_size}")
    if cfg.hull.bounds is not None and len(cfg.hull.bounds) != 6:
        raise ConfigError("config key 'hull.bounds' must be [xmin, ymin, zmin, xmax, ymax, zmax]")
    mb = cfg.hull.max_background_views
    if mb != "auto" and (isinstance(mb, bool) or not isinstance(mb, int) or mb < 0):
        raise ConfigError(f"config key 'hull.max_background_views': expected 'auto' or an integer >= 0, got {mb!r}")
    for key in ("stature", "mass"):
        val = getattr(cfg.body, key)
        if val is not None and not (isinstance(val, (int, float)) and val > 0):
            raise ConfigError(f"config key 'body.{key}': expected a positive number or null, got {val!r}")
    if cfg.body.stature is not None and not 0.5 < cfg.body.stature < 2.6:
        raise ConfigError(f"config key 'body.stature' is in metres: {cfg.body.stature} is not a human stature")
    sh = cfg.body.shape
    if sh.components < 1 or sh.frames < 1 or sh.rounds < 0 or sh.steps < 1:
        raise ConfigError("config keys 'body.shape.components', 'frames' and 'steps' must be >= 1, 'rounds' >= 0")
    hf = cfg.body.hull_volume_factor
    if hf != "auto" and (isinstance(hf, bool) or not isinstance(hf, (int, float)) or not hf > 0):
        raise ConfigError(f"config key 'body.hull_volume_factor': expected 'auto' or a positive number, got {hf!r}")
    if len(cfg.hull.max_extent) != 3 or min(cfg.hull.max_extent) <= 0:
        raise ConfigError(f"config key 'hull.max_extent': expected 3 positive sizes (x, y, z) in metres, "
                          f"got {list(cfg.hull.max_extent)}")
    from dataclasses import fields

    from .silhouettes import SilhouetteParams

    known = {f.name for f in fields(SilhouetteParams)}
    for k in cfg.silhouettes.params:
        if k not in known:
            raise ConfigError(f"unknown config key 'silhouettes.params.{k}'; known: {sorted(known)}")
    # the track node's own values are checked when it is built (TrackOptions.__post_init__)
    if cfg.track.first_frame.init == "landmarks" and cfg.silhouettes.method != "mediapipe":
        raise ConfigError("config key 'track.first_frame.init': 'landmarks' needs silhouettes.method=mediapipe (the "
                          f"landmarks come from its pose model), got silhouettes.method={cfg.silhouettes.method!r}")


def to_yaml(cfg: RunConfig) -> str:
    """The resolved config as plain YAML (no Python objects)."""
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


def save_config(cfg: RunConfig, path: str | Path) -> None:
    Path(path).write_text(to_yaml(cfg))
