"""The end-to-end pipeline: capture -> (calibration refinement) -> silhouettes -> hulls -> model
selection -> tracking -> kinematics -> run folder.

:class:`Pipeline` exposes every stage as a method so that each can be called alone (from a
notebook, a training loop or a test); :meth:`Pipeline.run` chains them and writes the run folder
described in ``docs/run_folder.md``. The pipeline holds no global state: two pipelines with
different configs and devices can live in one process.

Memory: frames, silhouettes and voxel grids are streamed by batches of ``config.batch_size``
frames. What is kept for the whole sequence is small: the hull surface points (at most
``hull.max_surface_points`` per frame, about 0.2 MB), the hull statistics, and the silhouettes
down-sampled to at most :data:`IOU_MAX_SIDE` pixels per side for the model-vs-mask IoU.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from . import names
from .cameras import CameraRig
from .config import RunConfig, load_config
from .errors import ConfigError, TorchmocapError

#: Silhouettes are kept for the IoU check at most this many pixels on their longer side.
IOU_MAX_SIDE = 320

#: :meth:`Pipeline.run` writes the run folder's files into this folder inside ``--out`` and moves
#: them into ``--out`` once the run has succeeded (a failed run leaves no half-written folder).
STAGING_FOLDER = ".torchmocap-partial"


@dataclass
class HullSequence:
    """Hull data of T frames, as the tracker and the report need them.

    Attributes:
        points: (T, N, 3) padded surface points (metres), zero beyond ``lengths``.
        normals: (T, N, 3) outward normals.
        lengths: (T,) points per frame.
        volume: (T,) m³. top: (T,) m above the floor. center: (T, 3) centre of volume.
        bbox_min, bbox_max: (T, 3).
        valid: (T,) bool: a non-empty hull.
        masks_small: (T, C, h, w) bool silhouettes down-sampled for the IoU, or None.
        small_sizes: (C, 2) (width, height) of each camera's down-sampled mask.
        frames: (T,) capture frame indices.
        warnings: one line per problem.
        landmarks: (pixels (T, C, 33, 2), visibility (T, C, 33)) BlazePose landmarks per frame
            and camera, when the silhouettes came from the MediaPipe segmenter; else None.
        rays: :class:`~torchmocap.contours.ContourRays` of the silhouettes' contours (full
            resolution, only those that graze the hull), with ``hull.contour_rays`` > 0;
            else None.
    """

    points: torch.Tensor
    normals: torch.Tensor
    lengths: torch.Tensor
    volume: torch.Tensor
    top: torch.Tensor
    center: torch.Tensor
    bbox_min: torch.Tensor
    bbox_max: torch.Tensor
    valid: torch.Tensor
    masks_small: Optional[torch.Tensor]
    small_sizes: Optional[torch.Tensor]
    frames: np.ndarray
    warnings: list[str] = field(default_factory=list)
    landmarks: Optional[tuple[torch.Tensor, torch.Tensor]] = None
    rays: Optional[Any] = None
    silhouette_method: Optional[str] = None
    """The silhouette method the masks came from (``masks``, ``plate``, ``median``, ``mediapipe``)."""
    cameras: Optional[list[str]] = None
    """The cameras' names, in the order of the masks' camera axis."""
    capture: Optional[str] = None
    """The capture folder."""
    cut: dict = field(default_factory=dict)
    """Capture frame -> the faces of its carving volume that still cut the subject off (after the
    volume grew; :mod:`torchmocap.volume`); empty when the volume held the subject in every frame."""
    faults: dict = field(default_factory=dict)
    """Capture frame -> (camera, share of the hull it alone called background): the frames whose
    hull overruled one camera at fault (``hull.max_background_views: auto``)."""
    consistency: Optional[torch.Tensor] = None
    """(T, C) each camera's share of the 1-of-n hull's voxels that it alone calls background
    (``auto`` only; else None)."""


@dataclass
class RunResult:
    """What :meth:`Pipeline.run` produced (also written to the run folder)."""

    out: Optional[Path]
    times: np.ndarray
    joint_centers: np.ndarray
    """(T, J, 3) metres; NaN on frames that could not be tracked (flagged in ``valid``)."""
    poses: np.ndarray
    """(T, S, 4, 4) chain-consistent segment poses."""
    angles: dict[str, np.ndarray]
    """joint name -> (T, 3) degrees (flexion, adduction, rotation)."""
    valid: np.ndarray
    report: dict[str, Any]
    model_name: str
    soft_poses: Optional[np.ndarray] = None
    """(T, S, 4, 4) the soft-joint poses the joint centres are the midpoints of."""
    rest_joints: Optional[np.ndarray] = None
    """(J, 3) the model's rest joints as tracking used them (scaled, and refined by ``track.refine``):
    ``joint_centers`` are the midpoints of ``soft_poses``' two predictions of each."""
    subject: Optional[Any] = None
    """The tracked body and its joints (:class:`~torchmocap.body.subject.Subject`), the run folder's
    ``subject.npz``."""


def _mediapipe_installed() -> bool:
    """Whether the learned segmenter's extra is installed (found, not imported)."""
    import importlib.util

    try:
        return importlib.util.find_spec("mediapipe") is not None
    except (ImportError, ValueError, AttributeError):  # e.g. sys.modules["mediapipe"] = None
        return False


def _dtype(name: str) -> torch.dtype:
    return {"float32": torch.float32, "float64": torch.float64}[name]


def _downsample_masks(masks: torch.Tensor, sizes: torch.Tensor, max_side: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Area-average (B, C, H, W) bool masks to at most ``max_side`` px, per-camera sizes kept.

    Camera c's whole image ``[:h_c, :w_c]`` is resampled (area average, majority vote) to
    ``floor(size_c / f)`` with one integer factor f for all cameras, so that it keeps its field
    of view and :meth:`CameraRig.with_sizes` gives its cameras exactly (a crop to a multiple of
    f would shift a camera whose size f does not divide by up to f - 1 pixels).
    """
    B, C, H, W = masks.shape
    f = max(1, math.ceil(max(H, W) / max_side))
    if f == 1:
        return masks.clone(), sizes.clone()
    small = torch.div(sizes, f, rounding_mode="floor")
    out = torch.zeros(B, C, H // f, W // f, dtype=torch.bool, device=masks.device)
    for c in range(C):
        w, h = int(sizes[c, 0]), int(sizes[c, 1])
        ws, hs = int(small[c, 0]), int(small[c, 1])
        m = torch.nn.functional.interpolate(masks[:, c:c + 1, :h, :w].float(), size=(hs, ws), mode="area")
        out[:, c, :hs, :ws] = m[:, 0] >= 0.5
    return out, small


class Pipeline:
    """The torchmocap pipeline, configured by a :class:`~torchmocap.config.RunConfig`.

    Args:
        config: the run configuration (default: the built-in defaults).
        repository: a loaded body repository to share between runs (default: loaded lazily).
        progress: show tqdm progress bars.
    """

    def __init__(self, config: RunConfig | None = None, repository=None, progress: bool = True) -> None:
        self.config = config or load_config()
        self._repository = repository
        self.progress = progress
        dev = self.config.device
        if dev.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"config key 'device': {dev!r} requested but CUDA is not available")
        self.device = torch.device(dev)
        self.dtype = _dtype(self.config.dtype)
        self.timings: dict[str, float] = {}

    # ------------------------------------------------------------------ helpers
    def _bar(self, total: int, desc: str):
        return tqdm(total=total, desc=desc, unit="frame", disable=not self.progress, leave=False,
                    file=sys.stderr, dynamic_ncols=True)

    def _tic(self, stage: str, t0: float) -> None:
        self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - t0

    @property
    def repository(self):
        if self._repository is None:
            from .body import load_repository

            self._repository = load_repository()
        return self._repository

    # ------------------------------------------------------------------ capture
    def open_capture(self, folder: str | Path):
        """Open a capture folder (:class:`~torchmocap.capture.Capture`)."""
        from .capture import Capture

        t0 = time.perf_counter()
        c = self.config.capture
        cap = Capture.open(folder, cameras=c.cameras, camera_names=dict(c.camera_names) or None, aspect=c.aspect)
        self._tic("capture", t0)
        return cap

    def frame_indices(self, capture) -> np.ndarray:
        """Capture frames selected by ``config.start``/``config.stop``."""
        T = capture.num_frames
        start = self.config.start
        stop = T if self.config.stop is None else min(self.config.stop, T)
        if not 0 <= start < stop:
            raise ConfigError(f"config keys 'start'/'stop': empty frame range [{start}, {stop}) for a "
                              f"capture of {T} frames")
        return np.arange(start, stop)

    # ------------------------------------------------------------------ silhouettes
    def silhouette_method(self, capture) -> str:
        m = self.config.silhouettes.method
        if m == "auto":
            if capture.has_masks:
                return "masks"
            if capture.has_background:
                return "plate"
            return "mediapipe" if _mediapipe_installed() else "median"
        if m == "masks" and not capture.has_masks:
            raise ConfigError(f"silhouettes.method=masks but {capture.folder} has no silhouettes/ folder")
        if m == "plate" and not capture.has_background:
            raise ConfigError(f"silhouettes.method=plate but {capture.folder} has no background/ folder")
        return m

    def _silhouette_params(self):
        from .silhouettes import SilhouetteParams

        try:
            return SilhouetteParams(**dict(self.config.silhouettes.params))
        except TypeError as e:
            raise ConfigError(f"config key 'silhouettes.params': {e}") from None

    def prepare_silhouettes(self, capture, indices: np.ndarray):
        """Set up the silhouette stage for a capture: the plate, the segmenter or nothing
        (:class:`~torchmocap.silhouettes.SilhouetteStage`)."""
        from .silhouettes import SilhouetteStage

        method = self.silhouette_method(capture)
        state = SilhouetteStage(method, self._silhouette_params())
        if method in ("plate", "median") and self.config.silhouettes.colour_model:
            from .colour_model import floor_mask

            state.floor = floor_mask(capture.rig, self.config.silhouettes.colour_model_floor_radius)
        if method == "plate":
            state.plate = capture.background().to(self.device)
        elif method == "median":
            from .silhouettes import median_background

            n = min(len(indices), self.config.silhouettes.median_frames)
            pick = indices[np.unique(np.linspace(0, len(indices) - 1, n).round().astype(int))]
            state.plate = median_background(capture.read_frames(pick.tolist())).to(self.device)
        elif method == "mediapipe":
            from .silhouettes import MediaPipeSegmenter

            state.segmenter = MediaPipeSegmenter(threshold=self.config.silhouettes.mediapipe_threshold,
                                                    model_complexity=self.config.silhouettes.mediapipe_complexity)
        return state

    def silhouettes(self, capture, indices: Sequence[int], state, frames: torch.Tensor | None = None) -> torch.Tensor:
        """Silhouettes (B, C, H, W) bool of the given frames, cut as ``state``
        (:meth:`prepare_silhouettes`) says; the segmenter's landmarks go to ``state.landmarks``."""
        from .silhouettes import clean_masks, subtract_background

        method = state.method
        if method == "masks":
            return capture.read_masks(list(indices)).to(self.device)
        if frames is None:
            frames = capture.read_frames(list(indices))
        frames = frames.to(self.device)
        if method in ("plate", "median"):
            if state.floor is None:
                return subtract_background(frames, state.plate, state.params)
            from .colour_model import refine_with_colour_model

            # every component kept before the colour model: a lost torso no longer joins the head
            # and the forearms to the legs, and the component rule would drop them
            raw = subtract_background(frames, state.plate, state.params, component_ratio=0.0)
            return clean_masks(refine_with_colour_model(frames, state.plate, raw, shadow_mask=state.floor.to(raw.device)),
                               state.params)
        masks = state.segmenter(frames)
        lm = state.segmenter.last_landmarks
        for b, i in enumerate(indices):
            state.landmarks[int(i)] = (lm[0][b], lm[1][b])
        return clean_masks(masks, state.params)

    # ------------------------------------------------------------------ calibration
    def refine_calibration(self, capture, indices: np.ndarray) -> dict[str, Any] | None:
        """``calibration.refine=landmarks``: refine the cameras from the subject's landmarks and install
        the refined rig on ``capture`` (:func:`torchmocap.calibration.refine.refine_capture`); None when
        ``calibration.refine`` is ``none``."""
        if self.config.calibration.refine == "none":
            return None
        from .calibration.refine import refine_capture

        return refine_capture(capture, indices, self.config, lambda n: self._bar(n, "calibration landmarks"))

    # ------------------------------------------------------------------ hull
    def volume(self, capture, state=None, indices: np.ndarray | None = None):
        """The carving volumes (:class:`~torchmocap.volume.VolumeTracker`): ``hull.bounds`` if set,
        else boxes that follow the subject, seeded by a coarse pass over a few frames."""
        from .volume import VolumeTracker, camera_region, coarse_boxes

        h = self.config.hull
        region = camera_region(capture.rig, h.max_extent[2])
        if h.bounds is not None:
            b = list(h.bounds)
            return VolumeTracker(h.voxel_size, h.margin, h.max_extent, region, fixed=(b[:3], b[3:])), []
        indices = self.frame_indices(capture) if indices is None else np.asarray(indices)
        state = state or self.prepare_silhouettes(capture, indices)
        n = min(len(indices), max(h.coarse_frames, math.ceil(len(indices) / h.coarse_every) + 1))
        pick = indices[np.unique(np.linspace(0, len(indices) - 1, n).round().astype(int))].tolist()
        if state.method == "mediapipe":
            from .silhouettes import MediaPipeSegmenter, clean_masks

            seg = MediaPipeSegmenter(static_image_mode=True, threshold=self.config.silhouettes.mediapipe_threshold,
                                     model_complexity=self.config.silhouettes.mediapipe_complexity)
            masks = clean_masks(seg(capture.read_frames(pick).to(self.device)), state.params)
        else:
            masks = self.silhouettes(capture, pick, state)
        C = len(capture.rig)
        # over the whole cameras' region, voxels seen by only two cameras form phantom blobs larger
        # than the subject: the coarse pass needs most cameras, and keeps each frame's largest blob
        mv = h.coarse_min_views or max(h.min_views, C - C // 4)
        boxes = coarse_boxes(masks, capture.rig.to(self.device, self.dtype), region, h.coarse_voxel_size, mv)
        warn = []
        if all(b is None for b in boxes):
            warn.append("coarse pass: no frame gave a hull; starting from the default volume around the origin")
        return VolumeTracker(h.voxel_size, h.margin, h.max_extent, region, coarse=dict(zip(pick, boxes))), warn

    def carve(self, masks: torch.Tensor, rig: CameraRig, grid, frame_ids: Sequence[int] | None = None):
        """Carve (B, C, H, W) masks into the grid (dense or coarse-to-fine per the config);
        ``frame_ids`` name the frames in the carve's warnings (default 0 .. B-1)."""
        from .hull import carve_coarse_to_fine, carve_dense

        rig = rig.to(self.device, self.dtype)
        h = self.config.hull
        carve = carve_coarse_to_fine if h.coarse_to_fine else carve_dense
        return carve(masks, rig, grid, min_views=h.min_views, frame_ids=frame_ids,
                     max_background=self.max_background(len(rig)))

    def max_background(self, num_cameras: int) -> int:
        """The ``max_background`` the carve runs with: ``hull.max_background_views``, or for ``auto``
        1 with 4 or more cameras (three views must still agree; then :meth:`carve_batch` keeps the
        strict hull of every frame without a camera at fault), else 0."""
        m = self.config.hull.max_background_views
        if m == "auto":
            return 1 if num_cameras >= 4 else 0
        return int(m)

    def carve_batch(self, volume, capture, masks: torch.Tensor, idx: list[int]):
        """Carve one batch's masks in the volume (:meth:`~torchmocap.volume.VolumeTracker.carve`); with
        ``hull.max_background_views: auto`` each carve overrules a camera at fault
        (:meth:`_fault_check`) before the volume decides whether the subject touches its faces."""
        auto = self.config.hull.max_background_views == "auto" and self.max_background(len(capture.rig)) > 0
        info: dict[str, Any] = {}

        def carve(grid):
            carved = self.carve(masks, capture.rig, grid, frame_ids=idx)
            if auto:
                carved, info["faults"], info["consistency"] = self._fault_check(carved, masks, capture.rig, idx)
            return carved

        batch = volume.carve(carve, idx)
        batch.faults = info.get("faults", {})
        batch.consistency = info.get("consistency")
        return batch

    def _fault_check(self, carved, masks: torch.Tensor, rig: CameraRig, idx: list[int]):
        """``hull.max_background_views: auto``: from each camera's vetoes of the 1-of-n hull, name a
        camera at fault (it alone calls at least ``hull.fault_fraction`` of the hull background, at
        least ``hull.fault_ratio`` times as much as any other camera, and at most half) and keep the 1-of-n hull
        only in those frames; every other frame gets the strict hull (exactly the 0-of-n carve).

        Returns:
            the carved grid, frame -> (camera, share) of the frames at fault, and the (B, C) shares.
        """
        from .hull import camera_vetoes

        h = self.config.hull
        vetoes, strict = camera_vetoes(carved, masks.to(carved.occupancy.device), rig.to(self.device, self.dtype))
        n = carved.occupancy.flatten(1).sum(1).clamp(min=1).to(torch.float64)
        frac = vetoes.to(torch.float64) / n[:, None]  # (B, C)
        top2 = frac.topk(min(2, frac.shape[1]), dim=1).values
        second = top2[:, 1] if top2.shape[1] > 1 else torch.zeros_like(top2[:, 0])
        # a camera that vetoes most of the 1-of-n hull disagrees with everything (or another camera
        # constrains nothing, e.g. a covered one whose mask is all foreground): not a hole
        fault = (top2[:, 0] >= h.fault_fraction) & (top2[:, 0] >= h.fault_ratio * second) & (top2[:, 0] <= 0.5)
        occ = torch.where(fault[:, None, None, None].to(strict.device), carved.occupancy, strict)
        names_ = list(rig.names)
        faults = {idx[b]: (names_[int(frac[b].argmax())], float(frac[b].max()))
                  for b in torch.nonzero(fault).flatten().tolist()}
        return carved.with_occupancy(occ, occ.flatten(1).any(1), carved.warnings), faults, frac.cpu()

    def carved_batches(self, capture, indices: np.ndarray | None = None, state=None):
        """Silhouettes and hulls of the selected frames, batch by batch, in volumes that follow the
        subject: yields ``(frames, masks, batch)`` with the capture frame indices (list), the
        (B, C, H, W) bool masks and a :class:`~torchmocap.volume.CarvedBatch` (``batch.carved`` the
        carved grid, ``batch.cut`` the frames the volume still cuts, and with
        ``hull.max_background_views: auto`` ``batch.faults`` (frame -> (camera, share of the hull it
        alone vetoes)) and ``batch.consistency`` (B, C) those shares). ``self.last_volume`` is the
        :class:`~torchmocap.volume.VolumeTracker` (its ``summary()`` goes into report.json)."""
        indices = self.frame_indices(capture) if indices is None else np.asarray(indices)
        t0 = time.perf_counter()
        state = state or self.prepare_silhouettes(capture, indices)
        volume, warnings = self.volume(capture, state, indices)
        self.last_volume = volume
        self._tic("silhouettes", t0)
        self.volume_warnings = warnings
        bs = self.config.batch_size
        for s in range(0, len(indices), bs):
            batch_idx = indices[s:s + bs].tolist()
            t0 = time.perf_counter()
            batch_masks = self.silhouettes(capture, batch_idx, state)
            self._tic("silhouettes", t0)
            pos = {f: k for k, f in enumerate(batch_idx)}
            for idx in volume.split(batch_idx):  # runs whose boxes fit hull.max_extent
                masks = batch_masks[[pos[f] for f in idx]] if len(idx) < len(batch_idx) else batch_masks
                t0 = time.perf_counter()
                batch = self.carve_batch(volume, capture, masks, idx)
                self._tic("hull", t0)
                yield idx, masks, batch

    def hulls(self, capture, indices: np.ndarray | None = None) -> HullSequence:
        """Silhouettes and hulls of every selected frame, streamed by batches."""
        from .hull import hull_stats, surface_points

        indices = self.frame_indices(capture) if indices is None else np.asarray(indices)
        t0 = time.perf_counter()
        state = self.prepare_silhouettes(capture, indices)
        self._tic("silhouettes", t0)
        rig = capture.rig
        pts, nrm, lens, stats, small, small_sizes, rays, cut = [], [], [], [], [], None, [], {}
        faults, consistency = {}, []
        warnings: list[str] = []
        n_rays = self.config.hull.contour_rays
        if n_rays > 0:
            from .contours import contour_rays, rays_near_hull

            ray_rig = rig.to(self.device, self.dtype)
        bar = self._bar(len(indices), "silhouettes + hull")
        for idx, masks, batch in self.carved_batches(capture, indices, state):
            t0 = time.perf_counter()
            carved, grid = batch.carved, batch.carved
            cut.update(batch.cut)
            faults.update(batch.faults)
            if batch.consistency is not None:
                consistency.append(batch.consistency)
            sp = surface_points(carved, max_points=self.config.hull.max_surface_points, dtype=self.dtype)
            if self.config.hull.surface_offset:
                # boundary-voxel centres lie on average half a voxel inside the carved surface
                sp = sp._replace(points=sp.points + sp.normals * (self.config.hull.surface_offset * grid.voxel_size))
            st = hull_stats(carved, dtype=self.dtype)
            if n_rays > 0:
                # contour rays at the carve's resolution; a ray that misses the hull came from
                # something only its camera saw (a shadow, a segmentation error)
                r = contour_rays(masks.to(self.device), ray_rig, max(1, n_rays // len(rig)))
                rays.append(rays_near_hull(r, sp.points, sp.lengths, 2 * grid.voxel_size))
            self._tic("hull", t0)
            warnings += [w for w in carved.warnings if "touches the volume" not in w]
            for b in range(len(idx)):
                n = int(sp.lengths[b])
                pts.append(sp.points[b, :n])
                nrm.append(sp.normals[b, :n])
                lens.append(n)
            stats.append(st)
            m_small, small_sizes = _downsample_masks(masks.cpu(), rig.sizes.cpu(), IOU_MAX_SIDE)
            small.append(m_small)
            bar.update(len(idx))
        bar.close()
        warnings = list(self.volume_warnings) + warnings
        T = len(indices)
        N = max(max(lens), 1)
        P = torch.zeros(T, N, 3, dtype=self.dtype, device=self.device)
        Q = torch.zeros_like(P)
        for f in range(T):
            P[f, : lens[f]] = pts[f]
            Q[f, : lens[f]] = nrm[f]
        cat = lambda k: torch.cat([getattr(s, k) for s in stats])  # noqa: E731
        valid = cat("valid")
        for f in np.nonzero(~valid.cpu().numpy())[0]:
            warnings.append(f"frame {int(indices[f])}: empty hull; the frame is marked missing")
        if cut:
            ks = sorted(cut)
            which = ", ".join(str(k) for k in ks[:10]) + (f" and {len(ks) - 10} more" if len(ks) > 10 else "")
            how = ("the fixed volume hull.bounds" if self.config.hull.bounds is not None
                   else "the carving volume, grown to hull.max_extent or the cameras' region,")
            warnings.append(f"{how} cuts the subject off in {len(ks)} frame(s): frame(s) {which} (frame {ks[0]} at its "
                            f"{', '.join(cut[ks[0]])} face(s)); they are flagged (hull_cut). Check hull.bounds / "
                            "hull.max_extent, or the masks")
        landmarks = None
        if state.landmarks:
            lm = [state.landmarks[int(i)] for i in indices]
            landmarks = (torch.stack([a for a, _ in lm]), torch.stack([b for _, b in lm]))
        if rays:
            from .contours import ContourRays

            rays = ContourRays(*(torch.cat(x) for x in zip(*rays)))
        return HullSequence(P, Q, torch.tensor(lens, device=self.device), cat("volume"), cat("top"),
                            cat("center"), cat("bbox_min"), cat("bbox_max"), valid,
                            torch.cat(small), small_sizes, indices, warnings, landmarks, rays or None,
                            silhouette_method=state.method, cameras=list(capture.cameras),
                            capture=str(capture.folder), cut=cut, faults=faults,
                            consistency=torch.cat(consistency) if len(consistency) == len(stats) and consistency else None)

    # ------------------------------------------------------------------ body model
    def select_model(self, hulls: HullSequence):
        """The repository model closest to the subject's hull in stature and volume.

        Stature and volume are medians over the first ``body.select_frames`` valid frames. The
        visual hull is a superset of the body (more so with few cameras); its volume is divided by
        ``body.hull_volume_factor`` (``auto``: by camera count, with a ± 1 SD band in the report)
        before matching (docs/hull_volume_factors.md).
        """
        b = self.config.body
        info: dict[str, Any] = {}
        if b.subject is not None:
            from .body.subject import load_subject

            sub = load_subject(b.subject)
            model = sub.model(self.shape_space, dtype=self.dtype, device=self.device, name=f"subject {Path(b.subject).name}")
            info.update(reason="body.subject set", subject=str(b.subject), subject_source=sub.source,
                        subject_coefficients=sub.coefficients.tolist(), subject_scale=sub.scale,
                        name=model.name, stature=float(model.stature), volume=float(model.volume), sex=model.sex,
                        hip_width=sub.hip_width)
            return model, info
        if b.model is not None:
            repo = self.repository
            idx = int(b.model)
            info["selected"] = idx
            info["reason"] = "body.model set in the config"
        else:
            v = hulls.valid.cpu().numpy()
            if not v.any():
                raise TorchmocapError(self._empty_hull_message(hulls))
            repo = self.repository
            first = np.nonzero(v)[0][: b.select_frames]
            stature = float(np.median(hulls.top.cpu().numpy()[first]))
            raw = float(np.median(hulls.volume.cpu().numpy()[first]))
            from .body.repository import hull_volume_factor

            f_cam, sd = hull_volume_factor(len(hulls.cameras or []) or 8)  # measured for this camera count
            factor = f_cam if b.hull_volume_factor == "auto" else float(b.hull_volume_factor)
            volume = raw / factor
            ids, dist = repo.select(stature, volume, sex=b.sex, k=min(5, len(repo)))
            idx = int(ids[0])
            tops = hulls.top.cpu().numpy()[first]
            info.update(hull_stature=stature, hull_stature_range=[float(tops.min()), float(tops.max())],
                        hull_volume=raw, hull_volume_factor=factor, hull_volume_corrected=volume,
                        hull_volume_for_cameras=raw / f_cam,
                        hull_volume_for_cameras_band=[raw / (f_cam + sd), raw / max(f_cam - sd, 1.0)],
                        candidates=[int(i) for i in ids], distances=[float(d) for d in dist], selected=idx)
        model = repo.model(idx, dtype=self.dtype, device=self.device)
        info.update(name=model.name, stature=float(model.stature), volume=float(model.volume), sex=model.sex)
        return model, info

    def _empty_hull_message(self, hulls: HullSequence) -> str:
        """What to check when no frame gave a hull: the masks' foreground per camera says whether
        the silhouettes or the calibration is at fault."""
        T = len(hulls.frames)
        where = f"{hulls.capture}: " if hulls.capture else ""
        method = hulls.silhouette_method or self.config.silhouettes.method
        asked = self.config.silhouettes.method
        how = f"silhouettes.method={asked}" + (f" chose {method}" if asked != method else "")
        fg = None
        if hulls.masks_small is not None and hulls.small_sizes is not None:
            m = hulls.masks_small
            area = (hulls.small_sizes[:, 0] * hulls.small_sizes[:, 1]).to(torch.float64)  # (C,) valid pixels
            fg = (m.sum(dim=(0, 2, 3)).to(torch.float64) / (max(m.shape[0], 1) * area.clamp(min=1))).tolist()
        cams = hulls.cameras or [f"camera {k}" for k in range(len(fg or []))]
        share = ", ".join(f"{c} {100 * f:.1f}%" for c, f in zip(cams, fg)) if fg is not None else "unknown"
        if fg is not None and max(fg) < 1e-4:
            hint = ("the masks are empty: "
                    + ("the capture's silhouettes/ images are blank (non-zero pixels are the person); check "
                       "them, or have them cut from the frames with silhouettes.method=median, mediapipe or "
                       "plate (with background/ plates)"
                       if method == "masks" else
                       f"the {method} method found no foreground; lower silhouettes.params.intensity_threshold "
                       "or try silhouettes.method=mediapipe (see docs/silhouettes.md)"))
        elif fg is not None and min(fg) > 0.9:
            hint = ("the masks cover nearly every pixel: the background does not match the frames; check "
                    "background/ or try silhouettes.method=median or mediapipe (see docs/silhouettes.md)")
        else:
            hint = ("the masks are not empty, so the cameras' viewing cones do not meet: check the calibration "
                    "(`torchmocap calib show`; units, camera names matched to the right videos), hull.bounds "
                    f"and hull.min_views ({self.config.hull.min_views} cameras must see each voxel)")
        return (f"{where}no frame of {T} gave a non-empty visual hull ({how}); share of foreground pixels per "
                f"camera: {share}; {hint}")

    def scale_model(self, model, hulls: HullSequence, info: dict[str, Any]):
        """Scale the selected model uniformly (about the floor origin) to the hull's stature.

        Repository statures come in steps of about 9 cm; a uniform scale closes that gap. The
        hull's stature is the highest hull top over the selection frames (a walking subject's
        head dips during the gait cycle), and the scale is clipped to ``body.max_scale``.
        """
        b = self.config.body
        v = hulls.valid.cpu().numpy()
        if not b.scale_to_stature or not v.any() or b.subject is not None:
            return model
        first = np.nonzero(v)[0][: max(b.select_frames, 1)]
        top = float(hulls.top.cpu().numpy()[first].max())
        s = float(np.clip(top / float(model.stature), 1 - b.max_scale, 1 + b.max_scale))
        scaled = model.scaled(s)
        info.update(scale=s, scaled_stature=float(scaled.stature))
        return scaled

    # ------------------------------------------------------------------ tracking
    def model_points(self, model):
        """ICP model points (M, 3), normals (M, 3), labels (M,), sampled uniformly by area, and
        their skinning (:meth:`model_blend`; None unless ``track.terms.skinning``).

        Only faces whose three vertices have a skin weight of at least ``body.min_skin_weight`` on
        the face's segment are sampled (0, the default, samples the whole surface): near the joints
        the skin blends between segments, which rigid points (``track.terms.skinning: false``) cannot
        follow. A segment keeps at least its most rigid half of faces whatever the threshold.
        """
        from .body.model import sample_surface

        w = model.skin_weights
        f = model.faces
        lab_v = model.labels
        face_lab = lab_v[f[:, 0]]
        own = w[f, face_lab.unsqueeze(-1).expand(-1, 3)]  # (F, 3) weight of each corner on the face's segment
        rigid = own.amin(-1) * (lab_v[f] == face_lab.unsqueeze(-1)).all(-1)  # (F,) 0 where labels mix
        keep = rigid >= self.config.body.min_skin_weight
        # keep at least half of every segment's faces (anny's pelvis is mostly blended skin)
        for s in range(names.NUM_SEGMENTS):
            seg = face_lab == s
            n = int(seg.sum())
            if n and int((keep & seg).sum()) < n // 2:
                thr = rigid[seg].sort(descending=True).values[n // 2 - 1] if n > 1 else rigid[seg][0]
                keep |= seg & (rigid >= thr)
        pts, nrm, lab, pw = sample_surface(model.vertices, f[keep], lab_v, self.config.body.num_points,
                                           seed=self.config.seed, weights=w)
        return (pts.to(self.device, self.dtype), nrm.to(self.device, self.dtype), lab.to(self.device),
                self.model_blend(lab, pw))

    def model_blend(self, lab, pw):
        """``track.terms.skinning``: each point's second-heaviest segment and its share of the two
        heaviest weights, ``(second (M,), w (M,))`` for :func:`~torchmocap.track.solver.solve_pose`'s
        ``blend`` (w = 0 where the point is rigid), or None when skinning is off."""
        if not self.config.track.terms.skinning:
            return None
        pw = pw.to(torch.float64)
        own = pw.gather(1, lab[:, None])[:, 0]
        w2, sec = pw.scatter(1, lab[:, None], -1.0).max(1)
        wb = w2.clamp(min=0) / (own + w2.clamp(min=0)).clamp(min=1e-12)
        wb = torch.where(wb < 1e-3, torch.zeros_like(wb), wb)
        sec = torch.where(wb > 0, sec, lab)
        return sec.to(self.device), wb.to(self.device, self.dtype)

    def landmark_inputs(self, model, hulls: HullSequence, rig: CameraRig):
        """Start poses (T, S, 4, 4), observed joints (T, J, 3) and anchor weights (T, J) from the
        segmenter's landmarks (``track.first_frame.init=landmarks``), and the warnings of the triangulation."""
        from .track.init_pose import sequence_from_landmarks

        c = self.config.track.landmarks
        if hulls.landmarks is None:
            raise ConfigError("track.first_frame.init=landmarks: the silhouette stage returned no landmarks "
                              "(it needs silhouettes.method=mediapipe)")
        poses, joints, w, warns = sequence_from_landmarks(
            hulls.landmarks[0], hulls.landmarks[1], rig, model.joints, smooth_window=c.smooth,
            max_error_px=c.max_error_px)
        cast = lambda x: x.to(self.device, self.dtype)  # noqa: E731
        warns = [f"landmarks: {w_}" for w_ in warns]
        return cast(poses), cast(joints), cast(w * c.weight), warns

    def hinges(self, model):
        """The soft hinges of ``track.terms`` for this model
        (:func:`~torchmocap.track.terms.model_hinges`), or None."""
        from .track.terms import model_hinges

        return model_hinges(model.rest_frames.to(self.device, self.dtype), self.config.track.terms)

    def limits(self, model):
        """The joint limits of ``track.terms.limit_weight`` for this model
        (:func:`~torchmocap.track.terms.model_limits`), or None."""
        from .track.terms import model_limits

        return model_limits(model.rest_frames.to(self.device, self.dtype), self.config.track.terms)

    def track(self, model, hulls: HullSequence, rig: CameraRig | None = None, scale: float = 1.0):
        """Track the model through the hull sequence (:class:`~torchmocap.track.tracker.TrackResult`).

        ``rig`` (the capture's cameras) is needed with ``track.first_frame.init=landmarks``; the
        warnings of the landmark triangulation come first in the result's ``warnings``. The joints
        the last pass tracked with (refined by ``track.refine``) are ``self.tracked_joints``. With
        ``body.fit=shape`` the passes after the first track the body fitted to the capture
        (:meth:`fit_shape`; ``scale``: the one :meth:`scale_model` gave ``model``), which is then
        ``self.tracked_model`` and its record ``self.shape_fit``.
        """
        from .track import Tracker, functional_joints

        t0 = time.perf_counter()
        opts = self.config.track
        extra: dict[str, Any] = {}
        warns: list[str] = []
        if opts.first_frame.init == "landmarks":
            if rig is None:
                raise ConfigError("track.first_frame.init=landmarks: Pipeline.track needs the capture's rig")
            start, obs, aw, warns = self.landmark_inputs(model, hulls, rig)
            extra = {"start_poses": start}
            if opts.landmarks.weight > 0:
                extra.update(anchors=obs, anchor_weights=aw)
        elif opts.first_frame.init == "auto" and hulls.landmarks is not None and rig is not None:
            # the segmenter's landmarks, triangulated, give one more start candidate and a vote
            # on front and back (the face); no anchor term
            start, _, _, warns = self.landmark_inputs(model, hulls, rig)
            extra = {"start_poses": start}
        pts, nrm, lab, blend = self.model_points(model)
        jw = self.joint_weights()
        joints = model.joints.to(self.device, self.dtype)
        res = start = None
        fixed = self.config.body.subject is not None  # the subject's body and joints, as they are
        fit = self.config.body.fit == "shape" and not fixed
        chain = self.config.body.shape.chain
        # with a shape fit, one more loose pass: the fitted body's own segments, whose relative
        # motion then refines the joints (chain=repass)
        passes = 1 + opts.refine.passes + (1 if fit and chain == "repass" and opts.refine.passes > 0 else 0)
        passes = max(passes, 2) if fit else passes
        self.tracked_model, self.shape_fit = model, None
        for p in range(passes):
            if res is not None and p == 1 and fit:
                # the subject's own shape, from the first pass's poses; the later passes track it
                # (body.shape.chain: how the joints are then refined from the motion)
                delta = None
                if opts.refine.passes > 0 and chain == "offsets":
                    delta = functional_joints(res.soft_poses, joints, res.valid, opts.refine.joint_prior) - joints
                model, self.shape_fit = self.fit_shape(model, res, hulls, scale)
                self.tracked_model = model
                pts, nrm, lab, blend = self.model_points(model)
                joints = model.joints.to(self.device, self.dtype)
                if delta is not None:
                    joints = joints + delta
            elif res is not None and not fixed:
                # re-estimate the joints from the soft segments' relative motion, then track again
                joints = functional_joints(res.soft_poses, joints, res.valid, opts.refine.joint_prior)
            o = opts
            if p < passes - 1:
                # a refinement pass lets the segments follow the data more freely, so that their
                # relative motion shows the subject's joints rather than the model's
                o = replace(opts, terms=replace(opts.terms, w_joint=opts.terms.w_joint * opts.refine.joint_scale))
            kw = dict(extra)
            if p == passes - 1 and hulls.rays is not None:
                # the contour rays in the real pass (in the refinement passes they changed little
                # and cost as much)
                kw["rays"] = hulls.rays
            if res is not None and (opts.refine.warm_start or (fit and p == 1 and passes > 2)):
                # every frame starts from the previous pass's pose: no alignment, no coarse stage
                kw.update(start_poses=res.soft_poses, warm_start=True)
            elif res is not None and start is not None and opts.first_frame.init != "landmarks":
                # the first pass chose the start (its candidates and window): begin where it did
                # (with landmarks every pass begins from the landmarks' start, as their anchors do)
                kw["first_pose"] = res.soft_poses[start["frame"]]
            tracker = Tracker(pts, lab, joints, normals=nrm, joint_weights=jw, options=o,
                              hinges=self.hinges(model), limits=self.limits(model), blend=blend)
            res = tracker.track(hulls.points, hulls.lengths, hulls.normals, centers=hulls.center, **kw)
            start = res.start if start is None else start
        self.tracked_joints = joints
        self._tic("track", t0)
        return res._replace(warnings=warns + list(res.warnings), start=start)

    def joint_weights(self) -> torch.Tensor:
        """(J,) per-joint weights of the soft joints (``track.terms.joint_weights``, default 1)."""
        jw = torch.ones(names.NUM_JOINTS, dtype=self.dtype, device=self.device)
        for j, w in self.config.track.terms.joint_weights.items():
            jw[names.JOINT_INDEX[j]] = float(w)
        return jw

    def subject_record(self, model, selection: dict[str, Any], capture_dir):
        """The run's :class:`~torchmocap.body.subject.Subject`: the shape (fitted, or the selected
        model projected into the shape space), its scale and the joints the last pass tracked with."""
        from .body.subject import Subject

        space = self.shape_space
        fit = selection.get("fit")
        if "subject_coefficients" in selection:  # body.subject: as select_model read it
            beta = torch.tensor(selection["subject_coefficients"], dtype=torch.float64)
            scale = float(selection["subject_scale"])
        elif fit is not None:
            beta, scale = torch.tensor(fit["coefficients"], dtype=torch.float64), float(fit["scale"])
        else:
            scale = float(selection.get("scale", 1.0))
            beta = space.project(model.vertices.double().cpu() / scale, model.joints.double().cpu() / scale)
        m = space.measures(beta, scale)
        return Subject(coefficients=beta.numpy(), scale=scale, joints=self.tracked_joints.detach().cpu().double().numpy(),
                       sex=str(model.sex), stature=m["stature"], volume=m["volume"], hip_width=m["hip_width"],
                       source=str(capture_dir), shape_space=space.source)

    @property
    def shape_space(self):
        if getattr(self, "_shape_space", None) is None:
            from .body.shape_space import load_shape_space

            self._shape_space = load_shape_space(repository=self.repository)
        return self._shape_space

    def fit_shape(self, model, res, hulls: HullSequence, scale: float = 1.0):
        """Fit the subject's shape to ``body.shape.frames`` frames of a tracking pass (``res``) of
        ``model`` (a repository model scaled by ``scale``),
        alternating :func:`~torchmocap.body.shape_fit.shape_step` with re-solving those frames'
        poses for the new body (the first pass's options, warm-started); returns the fitted
        :class:`~torchmocap.body.ArticulatedModel` and its record for report.json (``model.fit``)."""
        from dataclasses import asdict

        from .body.shape_fit import FitData, shape_steps
        from .track import Tracker

        t0 = time.perf_counter()
        b = self.config.body
        sh = b.shape
        space = self.shape_space
        k = min(sh.components, space.num_components)
        valid = (res.valid & hulls.valid).cpu().numpy()
        ids = np.nonzero(valid)[0]
        if len(ids) == 0:
            return model, None
        frames = ids[np.unique(np.linspace(0, len(ids) - 1, min(sh.frames, len(ids))).round().astype(int))]
        # the selected repository model is a point of the space: the fit starts there (and at
        # the scale it was given)
        beta = space.project(model.vertices.double().cpu() / scale, model.joints.double().cpu() / scale, k)
        alpha = scale - 1.0
        prior = space.prior(b.sex, k)
        f_t = torch.as_tensor(frames, device=self.device)
        H, L = hulls.points[f_t], hulls.lengths[f_t]
        N = hulls.normals[f_t]
        data = []
        for t in frames:
            n = int(hulls.lengths[t])
            d = FitData(hulls.points[t, :n].double().cpu(), hulls.normals[t, :n].double().cpu())
            if hulls.rays is not None:
                r = hulls.rays.frame(int(t))
                ok = r.valid[0]
                d.ray_origins, d.ray_dirs, d.ray_outward = (x[0][ok].double().cpu() for x in (r.origins, r.dirs, r.outward))
                d.ray_camera = r.camera[0][ok].cpu()
            data.append(d)
        rays = None
        if hulls.rays is not None:
            from .contours import ContourRays

            rays = ContourRays(*(x[f_t] for x in hulls.rays))
        poses = res.soft_poses[f_t].double().cpu()
        opts = self.config.track
        js = opts.refine.joint_scale if sh.pose_joint_scale is None else sh.pose_joint_scale
        o = replace(opts, terms=replace(opts.terms, w_joint=opts.terms.w_joint * js))
        jw = self.joint_weights()
        history = []
        start = dict(beta=beta.tolist(), scale=1 + alpha, **space.measures(beta, 1 + alpha))
        for rnd in range(max(sh.rounds, 1)):
            beta, alpha, poses, infos = shape_steps(space, beta, alpha, poses, data, sh, prior, sh.steps,
                                                    stature=b.stature, mass=b.mass)
            history += [i.cost for i in infos]
            if rnd == max(sh.rounds, 1) - 1:
                break
            fitted = space.model(beta, 1 + alpha, dtype=self.dtype, device=self.device)
            pts, nrm, lab, blend = self.model_points(fitted)
            tracker = Tracker(pts, lab, fitted.joints.to(self.device, self.dtype), normals=nrm, joint_weights=jw,
                              options=o, hinges=self.hinges(fitted), limits=self.limits(fitted), blend=blend)
            r2 = tracker.track(H, L, N, start_poses=poses.to(self.device, self.dtype), warm_start=True, rays=rays)
            ok = r2.valid.cpu()
            poses = torch.where(ok[:, None, None, None], r2.soft_poses.double().cpu(), poses)
        sex = b.sex or model.sex
        fitted = space.model(beta, 1 + alpha, sex=sex, name=f"fitted ({model.name})", dtype=self.dtype,
                             device=self.device)
        m = space.measures(beta, 1 + alpha)
        record = dict(method="shape", components=k, frames=[int(hulls.frames[t]) for t in frames],
                      coefficients=[float(x) for x in beta], scale=1 + alpha, start=start,
                      prior_sex=b.sex, known=dict(stature=b.stature, mass=b.mass),
                      cost=history[-1] if history else {}, cost_first=history[0] if history else {},
                      seconds=time.perf_counter() - t0, options=asdict(sh), **m)
        return fitted, record

    def angles(self, model, poses: torch.Tensor) -> dict[str, np.ndarray]:
        """Lower-limb joint angles (degrees) of tracked poses (T, S, 4, 4)."""
        from .kinematics import LOWER_LIMB_JOINTS, angles_from_poses

        a = angles_from_poses(poses.double(), model.rest_frames.double().to(poses.device), LOWER_LIMB_JOINTS)
        a = a.cpu().numpy()
        return {j: a[:, k] for k, j in enumerate(LOWER_LIMB_JOINTS)}

    def posed_mesh(self, model, poses: torch.Tensor) -> torch.Tensor:
        """The model's mesh vertices (..., V, 3) at segment poses (..., S, 4, 4) as the tracker
        moves its points: skinned with ``track.terms.skinning``, each vertex rigid with its segment
        without."""
        return model.pose_lbs(poses) if self.config.track.terms.skinning else model.pose_rigid(poses)

    def silhouette_iou(self, model, poses: torch.Tensor, hulls: HullSequence, rig: CameraRig,
                       valid: np.ndarray) -> np.ndarray:
        """IoU (T, C) between the posed model's silhouette and the observed (down-sampled) mask."""
        from .render import silhouette_iou

        if hulls.masks_small is None:
            return np.full((len(valid), len(rig)), np.nan)
        small = rig.with_sizes(hulls.small_sizes).to("cpu", torch.float32)
        verts = self.posed_mesh(model, poses.to(self.device, self.dtype)).cpu().float()
        return silhouette_iou(verts, model.faces.cpu(), hulls.masks_small, small, valid)

    def joint_reprojection(self, joints: np.ndarray, hulls: HullSequence, capture) -> dict[str, Any]:
        """report.json entries comparing the tracked joints, projected, with the segmenter's 2D
        landmarks (:func:`~torchmocap.landmarks.joint_reprojection`); empty without landmarks.

        ``joint_reprojection_px``: camera -> per-frame mean over the landmark joints (pixels);
        ``joint_reprojection_px_mean``: camera -> mean over frames; ``joint_reprojection_px_per_joint``:
        joint -> mean over frames and cameras.
        """
        from .landmarks import LANDMARK_JOINTS, joint_reprojection

        if hulls.landmarks is None:
            return {}
        d = joint_reprojection(torch.as_tensor(joints), hulls.landmarks[0], hulls.landmarks[1],
                               capture.rig).numpy()  # (T, C, L)

        import warnings as _w

        with _w.catch_warnings():
            _w.simplefilter("ignore", RuntimeWarning)  # all-NaN slices (frames not tracked) stay NaN
            per_frame = np.nanmean(d, axis=2)
            per_cam = np.nanmean(d, axis=(0, 2))
            per_joint = np.nanmean(d, axis=(0, 1))
        cams = capture.cameras
        return {
            "joint_reprojection_px": {c: per_frame[:, k].tolist() for k, c in enumerate(cams)},
            "joint_reprojection_px_mean": {c: float(per_cam[k]) for k, c in enumerate(cams)},
            "joint_reprojection_px_per_joint": {j: float(per_joint[k]) for k, j in enumerate(LANDMARK_JOINTS)},
        }

    def _refuse_unmatched(self, flags, T: int, iou: np.ndarray, capture) -> None:
        """Fail when too few frames were tracked with the model matching the masks
        (``quality.min_matched_fraction``): say what to install or set instead of writing garbage."""
        from .quality import matched_fraction

        q = self.config.quality
        frac = matched_fraction(flags, T)
        if q.min_matched_fraction <= 0 or frac >= q.min_matched_fraction:
            return
        method = self.silhouette_method(capture)
        with np.errstate(all="ignore"):
            mean_iou = ", ".join(f"{c} {np.nanmean(iou[:, k]):.2f}" for k, c in enumerate(capture.cameras)
                                 if np.isfinite(iou[:, k]).any())
        hint = {
            "median": ("the capture has no background/ plates, so the masks came from a temporal-median "
                       "background, which fails when the subject stays in place or others move; install the "
                       "learned segmenter (pip install -e \".[mediapipe]\", see the README), which "
                       "silhouettes.method=auto then uses, or set silhouettes.method=mediapipe; or add background/ "
                       "plates or silhouettes/ masks"),
            "plate": "check the background/ plates (taken with the same camera settings, nobody in view)",
            "masks": "check the silhouettes/ masks (non-zero = the person)",
            "mediapipe": "check the masks in report.md's IoU plot and the calibration (torchmocap calib show)",
        }.get(method, "check the silhouettes and the calibration")
        raise TorchmocapError(
            f"{capture.folder}: only {100 * frac:.0f}% of the {T} frames were tracked with the model matching the "
            f"masks (silhouette IoU per camera {mean_iou or 'none'}; silhouettes.method={method}): the result "
            f"would be wrong; {hint}. quality.min_matched_fraction=0 writes such a run anyway")

    # ------------------------------------------------------------------ the whole run
    def run(self, capture_dir: str | Path, out: str | Path | None = None, overwrite: bool = False,
            truth: str | Path | None = None) -> RunResult:
        """Run every stage on a capture folder and write the run folder ``out`` (if given).

        The run folder's files are written into a staging folder inside ``out``
        (:data:`STAGING_FOLDER`) and moved into ``out`` only once every stage and every file has
        succeeded. When a stage or a writer raises, the staging folder is removed, and so is
        ``out`` (with any parent folder) if this call created it, or if it held a run that
        ``overwrite`` cleared and nothing is left in it: a failed run leaves no empty or
        half-written run folder. A folder that existed without a run is left as it was. The error
        is raised unchanged (docs/run_folder.md, "A failed run").

        Args:
            capture_dir: the capture folder.
            out: the run folder; None to only return the result.
            overwrite: replace a run already in ``out``.
            truth: a ground-truth joint-centre CSV to evaluate the run against (report.json's
                ``evaluation``).

        Returns:
            The :class:`RunResult`.
        """
        from .utils import torch_threads

        with torch_threads(self.config.threads or None):
            if out is None:
                return self._run(capture_dir, None, None, truth)
            return self._run_into(capture_dir, Path(out), overwrite, truth)

    def _run_into(self, capture_dir, out: Path, overwrite: bool, truth) -> RunResult:
        """:meth:`_run` into a staging folder, published into ``out`` on success only."""
        import shutil

        from .outputs import RUN_MARKERS, prepare_run_folder, run_record, write_run_complete

        t_start = time.perf_counter()
        created = next((p for p in reversed([out, *out.parents]) if not p.exists()), None)
        held_run = out.is_dir() and any((out / m).exists() for m in RUN_MARKERS)
        out_path = prepare_run_folder(out, overwrite)
        stage = out_path / STAGING_FOLDER
        try:
            shutil.rmtree(stage, ignore_errors=True)  # left by a killed run
            stage.mkdir()
            result = self._run(capture_dir, out_path, stage, truth)
            _publish(stage, out_path)
            write_run_complete(out_path, run_record(result, time.perf_counter() - t_start))  # last
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            if created is not None:
                shutil.rmtree(created, ignore_errors=True)
            elif held_run and out_path.is_dir() and not any(out_path.iterdir()):
                out_path.rmdir()  # the old run was cleared by overwrite, the new one failed
            raise
        return result

    def _run(self, capture_dir, out_path: Path | None, stage: Path | None, truth) -> RunResult:
        """Every stage; the run folder's files go to ``stage`` (result.out says ``out_path``)."""
        from .outputs import write_run_folder

        self.timings = {}
        t_all = time.perf_counter()
        capture = self.open_capture(capture_dir)
        indices = self.frame_indices(capture)
        t0 = time.perf_counter()
        refinement = self.refine_calibration(capture, indices)
        if refinement is not None:
            self._tic("calibration", t0)
        hulls = self.hulls(capture, indices)
        t0 = time.perf_counter()
        model, selection = self.select_model(hulls)
        model = self.scale_model(model, hulls, selection)
        self._tic("select", t0)
        res = self.track(model, hulls, capture.rig, scale=float(selection.get("scale", 1.0)))
        if self.shape_fit is not None:
            model = self.tracked_model
            selection.update(fit=self.shape_fit, selected_name=selection["name"], name=model.name)
        valid = (res.valid & hulls.valid).cpu().numpy()
        t0 = time.perf_counter()
        angles = self.angles(model, res.poses)
        self._tic("kinematics", t0)
        t0 = time.perf_counter()
        from .utils import torch_threads

        with torch_threads(1 if self.device.type == "cpu" else None):
            iou = self.silhouette_iou(model, res.poses, hulls, capture.rig, valid)
        self._tic("iou", t0)
        times = capture.times.cpu().numpy()[indices]
        jc = res.joint_centers.detach().cpu().double().numpy().copy()
        jc[~valid] = np.nan
        for j in angles:
            angles[j] = angles[j].copy()
            angles[j][~valid] = np.nan
        reproj = self.joint_reprojection(jc, hulls, capture)
        warnings = (list(capture.warnings) + (refinement["warnings"] if refinement else []) + hulls.warnings
                    + list(res.warnings))
        from .quality import frame_flags, mask_fault_records, summarize_flags, summarize_mask_faults

        heading = {}
        if res.start is not None and res.start["decided"] == "ambiguous":
            why = (f"front and back not told apart at the start (the facing-away fit only "
                   f"{100 * res.start['margin']:.1f} % worse)")
            heading = {t: why for t in range(res.start["frame"], res.start["frame"] + res.start["window"])}
        flags = frame_flags(indices.tolist(), valid, iou, capture.cameras, angles, jc, times, self.config.quality,
                            hull_cut=hulls.cut, heading=heading)
        faults = mask_fault_records(hulls.faults)
        if faults:
            warnings.append(f"{summarize_mask_faults(faults)}; see mask_faults in report.json")
        if flags:
            warnings.append(f"flagged frames: {summarize_flags(flags, len(indices))}; see frame_flags in report.json")
        self._refuse_unmatched(flags, len(indices), iou, capture)
        self.timings["total"] = time.perf_counter() - t_all
        report = {
            "capture": str(capture_dir),
            "frames": indices.tolist(),
            "times": times.tolist(),
            "cameras": capture.cameras,
            "fps": float(capture.fps),
            "silhouette_method": self.silhouette_method(capture),
            "grid": self.last_volume.summary(),
            "model": selection,
            "calibration_refinement": refinement,
            "valid": valid.tolist(),
            "residual_rms_m": res.rms.cpu().numpy().tolist(),
            "icp_iterations": res.iterations.cpu().numpy().tolist(),
            "start": None if res.start is None else {**res.start, "frame": int(indices[res.start["frame"]])},
            "joint_mismatch_m": {j: res.joint_mismatch[:, k].cpu().numpy().tolist() for k, j in enumerate(names.JOINTS)},
            "hull": {"volume_m3": hulls.volume.cpu().numpy().tolist(), "top_m": hulls.top.cpu().numpy().tolist(),
                     "surface_points": hulls.lengths.cpu().numpy().tolist()},
            "silhouette_iou": {c: iou[:, k].tolist() for k, c in enumerate(capture.cameras)},
            "mask_faults": faults,
            "mask_consistency": None if hulls.consistency is None else
            {c: [round(float(x), 4) for x in hulls.consistency[:, k]] for k, c in enumerate(capture.cameras)},
            "silhouette_iou_mean": {c: float(np.nanmean(iou[:, k])) if np.isfinite(iou[:, k]).any() else None
                                    for k, c in enumerate(capture.cameras)},
            **reproj,
            "warnings": warnings,
            "frame_flags": flags,
            "timings_s": dict(self.timings),
            "device": str(self.device),
        }
        result = RunResult(out_path, times, jc, res.poses.detach().cpu().double().numpy(), angles, valid, report,
                           model.name, res.soft_poses.detach().cpu().double().numpy(),
                           self.tracked_joints.detach().cpu().double().numpy(),
                           subject=self.subject_record(model, selection, capture_dir))
        if stage is not None:
            write_run_folder(stage, result, self.config, capture=capture, model=model, truth=truth,
                             pipeline=self)
            if refinement is not None:
                from .calibration import write_calibration

                write_calibration(capture.rig.to("cpu", torch.float64), stage / "calibration_refined.toml")
        capture.close()
        return result


def _publish(stage: Path, out: Path) -> None:
    """Move every entry of the staging folder into ``out`` (replacing those of the same name) and
    remove the staging folder."""
    import os
    import shutil

    for src in sorted(stage.iterdir()):
        dst = out / src.name
        if dst.is_dir() and not dst.is_symlink():
            shutil.rmtree(dst)
        elif dst.exists() or dst.is_symlink():
            dst.unlink()
        os.replace(src, dst)
    stage.rmdir()


def cli_run(config: str | None, captures: Sequence[str], out: str, overrides: Sequence[str],
            overwrite: bool = False, device: str | None = None, captures_from: str | None = None,
            resume: bool = False) -> int:
    """``torchmocap run``: one capture into ``out``; or a batch (several captures, a
    ``--captures-from`` list, or any capture under torchrun) into ``out/<name>/`` with
    ``out/summary.csv``, each rank of torchrun taking its share (:mod:`torchmocap.batch`).

    Returns:
        0; :data:`~torchmocap.batch.BATCH_FAILED` when a capture of a batch failed.
    """
    from . import batch
    from .outputs import print_summary, read_run_complete

    caps = [Path(c) for c in captures]
    for cap in caps:
        if not cap.is_dir():
            raise TorchmocapError(f"capture folder not found: {cap} (check --capture)")
    if captures_from is not None:
        caps += batch.read_capture_list(captures_from)
    if not caps:
        raise ConfigError("no capture: give --capture FOLDER (repeatable) or --captures-from LIST.txt")
    env = batch.DistEnv.from_env()
    ov = list(overrides)
    cfg = load_config(config, ov)
    dev = device if device is not None else cfg.device
    dev = batch.device_for_rank(dev, env)
    if dev != cfg.device:
        cfg = load_config(config, [*ov, f"device={dev}"])
    if len(caps) == 1 and captures_from is None and not env.distributed:
        if resume and overwrite:
            raise ConfigError("--overwrite and --resume exclude each other: --resume keeps a complete run folder")
        if resume and read_run_complete(out) is not None:
            print(f"torchmocap run: {out} is complete; skipped (--resume)")
            return 0
        res = Pipeline(cfg).run(caps[0], out, overwrite=overwrite or resume)
        print_summary(res)
        return 0
    pipe = Pipeline(cfg, progress=not env.distributed)
    rows = batch.run_many(pipe, caps, out, overwrite=overwrite, resume=resume, env=env)
    failed = [r for r in rows if r["status"] == "failed"]
    if env.rank == 0:
        print(batch.summary_line(rows, out))
        for r in failed:
            print(f"torchmocap run: error: {r['capture']}: {r['error']}", file=sys.stderr)
    return batch.BATCH_FAILED if failed else 0


def cli_subject(config: str | None, capture: str, out: str, run_out: str | None, overrides: Sequence[str],
                overwrite: bool = False, device: str | None = None) -> int:
    """``torchmocap subject``: track a calibration trial (with the shape fit and the joints refined
    from its motion) and write its :class:`~torchmocap.body.subject.Subject` to ``out``."""
    from .body.subject import save_subject

    out_p = Path(out)
    if out_p.suffix != ".npz":
        raise TorchmocapError(f"--out {out}: the subject file must end in .npz")
    if out_p.exists() and not overwrite:
        raise TorchmocapError(f"{out}: exists; pass --overwrite to replace it")
    if not Path(capture).is_dir():
        raise TorchmocapError(f"capture folder not found: {capture} (check --capture)")
    ov = list(overrides)
    if device is not None:
        ov.append(f"device={device}")
    cfg = load_config(config, ov)
    if cfg.body.subject is not None:
        raise ConfigError("torchmocap subject fits the body: body.subject must not be set")
    run_dir = Path(run_out) if run_out is not None else out_p.with_name(out_p.stem + "_run")
    res = Pipeline(cfg).run(capture, run_dir, overwrite=overwrite)
    s = res.subject
    save_subject(out_p, s)
    fit = res.report["model"].get("fit")
    how = "fitted shape" if fit else "selected model (body.fit=none)"
    print(f"subject        : {out_p} ({how}, {len(s.coefficients)} coefficients, scale {s.scale:.3f})")
    print(f"  stature      : {s.stature:.3f} m, volume {1000 * s.volume:.1f} l, hip width {1000 * s.hip_width:.0f} mm,"
          f" sex {s.sex}")
    print(f"  joints       : refined from the trial's motion ({cfg.track.refine.passes} refinement pass(es))")
    print(f"  run folder   : {run_dir}")
    print(f"  use it with  : torchmocap run --capture TRIAL --out RUN --subject {out_p}")
    return 0
