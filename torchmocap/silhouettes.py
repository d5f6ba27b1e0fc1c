"""Silhouettes: background subtraction, mask cleanup and an optional learned person segmenter.

Everything here is tensor code batched over frames and cameras, so the same call runs on the CPU
in tests and on a GPU for throughput. Colour conversion and blurring come from kornia;
morphology and component labelling from kornia on GPUs and, by default, from OpenCV for CPU
tensors, where kornia's are 5-50× slower (``SilhouetteParams.backend``; both give the same
masks, which the tests check).

Convention:
    - Images are ``(B, C, 3, H, W)`` RGB (B frames, C cameras), either ``uint8`` in [0, 255] or
      floating point in [0, 1]. Any number of leading dimensions is accepted in place of
      ``(B, C)``; all images of one call share one H×W (pad or group cameras of other sizes).
    - Masks are ``(B, C, H, W)`` bool, True on the person.
    - Components are 8-connected, for the foreground and for the background (hole filling).

Pipeline (the seed paper thresholds intensity and colour; shadows and cleanup are ours):

1. :func:`foreground_mask`: a pixel is foreground when its luma differs from the plate by more
   than ``intensity_threshold`` or its chromaticity distortion exceeds ``color_threshold``,
   unless it looks like a shadow: brightness ratio to the plate in
   [``shadow_min_ratio``, ``shadow_max_ratio``] with chromaticity distortion below
   ``shadow_color_threshold``.
2. :func:`clean_masks`: morphological opening then closing with discs (radii in pixels, or
   scaled to the image size), keep the largest connected component (and those at least
   ``component_ratio`` times its area), fill holes (all, or only small ones).

:func:`subtract_background` does both. :func:`median_background` builds a plate from the
sequence itself when none was recorded. :class:`MediaPipeSegmenter` (optional extra
``mediapipe==0.10.14``) replaces step 1 by a learned single-person segmentation.
"""
from __future__ import annotations

import math
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, Optional

import kornia
import numpy as np
import torch

from torchmocap.errors import ConfigError, MissingExtraError, ShapeError, TorchmocapError, check_shape

__all__ = [
    "MEDIAPIPE_INSTALL",
    "MediaPipeSegmenter",
    "MissingExtraError",
    "SilhouetteParams",
    "SilhouetteStage",
    "clean_masks",
    "connected_components",
    "disk_kernel",
    "fill_holes",
    "foreground_mask",
    "keep_large_components",
    "mask_iou",
    "median_background",
    "morphology",
    "scaled_radius",
    "FIDELITY",
    "PIXEL_CLEANUP",
    "subtract_background",
]

#: The pip command that installs the optional learned segmenter.
MEDIAPIPE_INSTALL = (
    "pip install mediapipe==0.10.14 && pip uninstall -y opencv-contrib-python && "
    "pip install --force-reinstall --no-deps opencv-python-headless  (mediapipe pulls in a second OpenCV; "
    "docs/silhouettes.md has the details)"
)

_BACKENDS = ("auto", "kornia", "opencv")
_HAS_UNION_FIND = hasattr(kornia.contrib, "connected_components_union_find")
_MEDIAN_ROWS = 128  # rows per block in median_background


@dataclass(frozen=True)
class SilhouetteParams:
    """Thresholds and cleanup options of background subtraction.

    Intensities are in [0, 1] units (a uint8 difference of 25 is 0.098).
    """

    intensity_threshold: float = 0.10
    """Foreground when the luma (ITU-R 601, ``kornia.color.rgb_to_grayscale``) differs from the
    plate's by more than this."""

    color_threshold: float = 0.04
    """Foreground when the chromaticity distortion exceeds this: the RMS over the 3 channels of
    ``F - a·P``, the part of the frame colour F that no brightness scaling a of the plate colour P
    explains (Horprasert et al., 1999). Brightness changes alone leave it near 0. At 0.06 a
    shaded forearm over a grey floor tile (cd 0.060-0.063, luma difference 0.04) was lost in
    one view, so the hull lost the forearm; against exact masks on the accuracy benchmark's
    tuning renders (``scripts/silhouette_thresholds.py``, the default clean-up) 0.06 -> 0.04 took
    the missed pixels from 0.33 to 0.01 % of the mask (worst image 3.24 -> 0.09 %), the extra
    ones from 0.32 to 0.35 %."""

    shadow_min_ratio: float = 0.4
    """α: the darkest brightness ratio a = <F,P>/<P,P> still taken as a shadow."""

    shadow_max_ratio: float = 0.95
    """β: the brightest ratio taken as a shadow (a shadow darkens: β < 1)."""

    shadow_color_threshold: float = 0.04
    """A pixel with a in [α, β] and chromaticity distortion below this is a shadow, hence
    background, whatever its intensity difference."""

    blur_sigma: float = 0.0
    """Gaussian blur (pixels) of frames and plate before differencing; 0 (default) disables it.
    A blur lowers pixel noise but spreads high-contrast edges outwards: σ = 1 grew a synthetic
    silhouette by a one-pixel ring (IoU 0.91 instead of 1.0), so the opening handles noise."""

    opening_radius: int = 1
    """Disc radius (pixels; pixels at ``reference_size`` when that is set) of the morphological
    opening that removes speckle; 0 disables it."""

    closing_radius: int = 3
    """Disc radius (pixels; pixels at ``reference_size`` when that is set) of the closing that
    bridges thin gaps; 0 disables it."""

    reference_size: int = 1920
    """0: the radii above are pixels. Otherwise (default 1920, full HD) they are pixels of an
    image whose longer side has this many pixels, and an image of longer side L uses
    ``round(radius · L / reference_size)`` (half up), so the clean-up covers the same part of
    the body at any resolution: 1920 makes them 0 and 1 at VGA. A closing of 3 px at VGA bridges
    forearm and trunk and fills crotch and armpits (IoU with the exact mask down to 0.973 on
    rendered frames, docs/silhouettes.md)."""

    component_ratio: float = 0.2
    """Keep the largest connected component and every component with at least this fraction of
    its area (1.0: the largest only; 0.0: keep all). Detached hands or feet survive at 0.2."""

    min_component_area: int = 0
    """Drop components smaller than this many pixels, whatever ``component_ratio`` says."""

    fill_holes: bool = True
    """Fill background regions that do not touch the image border."""

    max_hole_fraction: float = 0.002
    """Fill only holes up to this fraction of the image's mask area (default 0.2 %: specks;
    1.0: every hole). Closed loops between limbs are real holes and common: on rendered VGA
    frames of ordinary poses (A-pose arms seen obliquely, a throwing stride, forearms in gait)
    they were 0.7-6 % of the mask and filling them cost up to 8 % IoU; on the Pose2Sim demo the
    loop between the legs was 5.5 %. Background-subtraction holes (clothes that match the
    background) can be as large and then stay open. Until the fifth landing every hole was
    filled with pixel radii (``reference_size`` 0); on the accuracy benchmark's tuning cells
    this clean-up (with ``color_threshold`` 0.04) took 8 cameras from 31.3 to 28.9 mm (clean)
    and 31.4 to 28.1 mm (noisy), 4 cameras from 85.6 to 61.8 mm (clean) and 91.9 to 92.4 mm
    (noisy) (docs/silhouettes.md)."""

    backend: str = "auto"
    """Morphology and component labelling: ``"kornia"`` (``kornia.morphology``,
    ``kornia.contrib.connected_components_union_find``; any device, batched), ``"opencv"``
    (``cv2.morphologyEx`` / ``cv2.connectedComponents`` per image on the CPU) or ``"auto"``:
    OpenCV for CPU tensors, where it is 5-50× faster, kornia on other devices. Both give
    the same masks (docs/silhouettes.md has the timings)."""

    def __post_init__(self) -> None:
        for name in ("intensity_threshold", "color_threshold", "shadow_color_threshold",
                     "blur_sigma", "shadow_min_ratio", "shadow_max_ratio"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"SilhouetteParams.{name}: expected a finite number >= 0, got {value!r}")
        if not self.shadow_min_ratio <= self.shadow_max_ratio:
            raise ConfigError(
                "SilhouetteParams: expected shadow_min_ratio <= shadow_max_ratio, got "
                f"{self.shadow_min_ratio} > {self.shadow_max_ratio}"
            )
        for name in ("opening_radius", "closing_radius", "min_component_area", "reference_size"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
                raise ConfigError(f"SilhouetteParams.{name}: expected an integer >= 0, got {value!r}")
        if not (isinstance(self.max_hole_fraction, (int, float)) and 0.0 <= self.max_hole_fraction <= 1.0):
            raise ConfigError(
                f"SilhouetteParams.max_hole_fraction: expected a number in [0, 1], got {self.max_hole_fraction!r}"
            )
        if not (isinstance(self.component_ratio, (int, float)) and 0.0 <= self.component_ratio <= 1.0):
            raise ConfigError(
                f"SilhouetteParams.component_ratio: expected a number in [0, 1], got {self.component_ratio!r}"
            )
        if self.backend not in _BACKENDS:
            raise ConfigError(f"SilhouetteParams.backend: expected one of {_BACKENDS}, got {self.backend!r}")


@dataclass
class SilhouetteStage:
    """How one capture's silhouettes are cut (:meth:`torchmocap.pipeline.Pipeline.prepare_silhouettes`).

    Attributes:
        method: ``masks``, ``plate``, ``median`` or ``mediapipe``.
        params: the clean-up and threshold parameters.
        plate: (C, H, W, 3) the background plate (``plate``, ``median``), else None.
        segmenter: the :class:`MediaPipeSegmenter` (``mediapipe``), else None.
        landmarks: capture frame -> (pixels (C, 33, 2), visibility (C, 33)), the segmenter's body
            landmarks of the frames cut so far (``mediapipe``; empty otherwise).
        floor: (C, H, W) bool, the pixels that see the floor, where the colour model lets shadows
            fall (``silhouettes.colour_model``), else None.
    """

    method: str
    params: SilhouetteParams
    plate: Optional[torch.Tensor] = None
    segmenter: Any = None
    landmarks: dict = field(default_factory=dict)
    floor: Optional[torch.Tensor] = None

def _params(params: SilhouetteParams | None, overrides: dict) -> SilhouetteParams:
    params = SilhouetteParams() if params is None else params
    if not isinstance(params, SilhouetteParams):
        raise ConfigError(f"params: expected a SilhouetteParams, got {type(params).__name__}")
    if overrides:
        known = {f.name for f in fields(SilhouetteParams)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ConfigError(f"silhouette options: unknown option(s) {unknown}; known: {sorted(known)}")
        params = replace(params, **overrides)
    return params


# --------------------------------------------------------------------------------------------
# images
# --------------------------------------------------------------------------------------------

def _as_float_image(x: torch.Tensor, name: str, dtype: torch.dtype | None) -> torch.Tensor:
    """uint8 [0, 255] or float [0, 1] -> float [0, 1]; ``dtype`` None keeps a float's dtype."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dtype == torch.uint8:
        return x.to(dtype or torch.get_default_dtype()) / 255.0
    if not x.is_floating_point():
        raise TypeError(f"{name}: expected uint8 in [0, 255] or floating point in [0, 1], got {x.dtype}")
    if x.numel() and (x.amin() < -1e-3 or x.amax() > 1.0 + 1e-3):
        raise ValueError(
            f"{name}: floating-point images must lie in [0, 1], got values in "
            f"[{x.amin().item():.3g}, {x.amax().item():.3g}] (divide uint8-range floats by 255)"
        )
    return x if dtype is None else x.to(dtype)


def _blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Gaussian blur of (N, ch, H, W)."""
    if sigma <= 0:
        return x
    k = 2 * math.ceil(3.0 * sigma) + 1
    return kornia.filters.gaussian_blur2d(x, (k, k), (sigma, sigma), border_type="replicate")


def foreground_mask(
    frames: torch.Tensor,
    plate: torch.Tensor,
    params: SilhouetteParams | None = None,
    **overrides: Any,
) -> torch.Tensor:
    """Raw foreground from intensity and colour thresholds with shadow suppression; no cleanup.

    Args:
        frames: ``(B, C, 3, H, W)`` RGB, uint8 or float in [0, 1] (any leading dims for B, C).
        plate: the empty-scene background, broadcastable to ``frames``: ``(C, 3, H, W)`` (one
            plate per camera) or ``(B, C, 3, H, W)``.
        params: thresholds; keyword ``overrides`` replace single fields.

    Returns:
        ``(B, C, H, W)`` bool, True where the pixel differs from the plate and is not a shadow.
    """
    p = _params(params, overrides)
    check_shape(frames, ["*", "3", "H", "W"], "frames")
    check_shape(plate, ["*", "3", "H", "W"], "plate")
    if plate.shape[-2:] != frames.shape[-2:]:
        raise ShapeError(
            f"plate: expected images of {tuple(frames.shape[-2:])} (H, W) like frames, got {tuple(plate.shape[-2:])}"
        )
    try:
        lead = torch.broadcast_shapes(frames.shape[:-3], plate.shape[:-3])
    except RuntimeError:
        raise ShapeError(
            f"plate: expected shape (C, 3, H, W) or (B, C, 3, H, W) broadcastable to frames "
            f"{tuple(frames.shape)}, got {tuple(plate.shape)}"
        ) from None
    if lead != frames.shape[:-3]:
        raise ShapeError(f"plate: shape {tuple(plate.shape)} would enlarge frames {tuple(frames.shape)}")
    dtype = plate.dtype if (frames.dtype == torch.uint8 and plate.is_floating_point()) else None
    f = _as_float_image(frames, "frames", dtype)
    b = _as_float_image(plate, "plate", f.dtype).to(f.device)
    h, w = f.shape[-2:]
    f = _blur(f.reshape(-1, 3, h, w), p.blur_sigma).reshape(f.shape)
    b = _blur(b.reshape(-1, 3, h, w), p.blur_sigma).reshape(b.shape)  # each distinct plate once
    # The plate broadcasts over the frames; per-plate terms are computed once.

    # Intensity (the paper's intensity threshold); luma is linear, so Y(f) - Y(b) = Y(f - b).
    d_int = kornia.color.rgb_to_grayscale(f - b).abs()[..., 0, :, :]
    # Brightness ratio a = <f,b>/<b,b> (least-squares scale of the plate colour) and the
    # chromaticity distortion cd = RMS(f - a·b) = sqrt((<f,f> - 2a<f,b> + a²<b,b>) / 3).
    bb = (b * b).sum(-3)
    fb = (f * b).sum(-3)
    ff = (f * f).sum(-3)
    a = fb / (bb + 1e-6)
    cd = ((ff - 2 * a * fb + a * a * bb) / 3).clamp_min(0).sqrt()
    fg = (d_int > p.intensity_threshold) | (cd > p.color_threshold)
    shadow = (a >= p.shadow_min_ratio) & (a <= p.shadow_max_ratio) & (cd < p.shadow_color_threshold)
    return fg & ~shadow


# --------------------------------------------------------------------------------------------
# masks
# --------------------------------------------------------------------------------------------

def disk_kernel(radius: int, device=None, dtype=None) -> torch.Tensor:
    """A flat disc structuring element.

    Args:
        radius: in pixels, >= 0.

    Returns:
        ``(2r+1, 2r+1)`` tensor, 1 where x² + y² <= r² (offsets from the centre), else 0; in
        ``dtype`` (default: the default float dtype).
    """
    r = int(radius)
    yy, xx = torch.meshgrid(torch.arange(-r, r + 1, device=device), torch.arange(-r, r + 1, device=device),
                            indexing="ij")
    return (xx * xx + yy * yy <= r * r).to(dtype or torch.get_default_dtype())


def _as_mask(masks: torch.Tensor, name: str) -> torch.Tensor:
    if not isinstance(masks, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(masks).__name__}")
    if masks.dim() < 2:
        raise ShapeError(f"{name}: expected shape (B, C, H, W) (any leading dims), got {tuple(masks.shape)}")
    return masks if masks.dtype == torch.bool else masks != 0


def _backend(backend: str, device: torch.device) -> str:
    if backend not in _BACKENDS:
        raise ConfigError(f"silhouette backend: expected one of {_BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "opencv" if device.type == "cpu" or not _HAS_UNION_FIND else "kornia"
    if backend == "kornia" and not _HAS_UNION_FIND:
        raise TorchmocapError(
            f"silhouette backend 'kornia' needs kornia.contrib.connected_components_union_find "
            f"(kornia >= 0.9; installed {kornia.__version__}): pip install -U kornia, or use backend='opencv'"
        )
    return backend


def connected_components(masks: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """Label the 8-connected components of each mask.

    Args:
        masks: ``(N, H, W)`` bool.
        backend: ``"kornia"`` (``kornia.contrib.connected_components_union_find``, on the
            masks' device), ``"opencv"`` (``cv2.connectedComponents`` per image on the CPU) or
            ``"auto"`` (OpenCV for CPU tensors, else kornia).

    Returns:
        ``(N, H, W)`` int64 labels on the masks' device, 0 on the background; labels are
        distinct across the N images but not contiguous.
    """
    masks = _as_mask(masks, "masks")
    check_shape(masks, ["N", "H", "W"], "masks")
    backend = _backend(backend, masks.device)
    if backend == "kornia":
        return kornia.contrib.connected_components_union_find(masks[:, None])[:, 0]
    import cv2

    n, h, w = masks.shape
    arr = masks.detach().to("cpu", torch.uint8).numpy()
    out = np.zeros((n, h, w), dtype=np.int64)
    offset = 0
    for i in range(n):
        count, lab = cv2.connectedComponents(arr[i], connectivity=8, ltype=cv2.CV_32S)
        out[i] = lab
        out[i][lab > 0] += offset
        offset += count
    return torch.from_numpy(out).to(masks.device)


def _per_image_cv(masks: torch.Tensor, fn) -> torch.Tensor:
    """Apply a uint8 (H, W) -> bool (H, W) numpy function to each of (N, H, W) masks."""
    arr = masks.detach().to("cpu", torch.uint8).numpy()
    out = np.stack([fn(a) for a in arr]) if len(arr) else arr.astype(bool)
    return torch.from_numpy(out).to(masks.device)


def _keep_large_cv(mask: np.ndarray, ratio: float, min_area: int) -> np.ndarray:
    import cv2

    _, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
    area = stats[:, cv2.CC_STAT_AREA].astype(np.float64)
    area[0] = 0
    lut = (area > 0) & (area >= ratio * area.max()) & (area >= min_area)
    return lut[lab]


def _fill_holes_cv(mask: np.ndarray, max_fraction: float) -> np.ndarray:
    import cv2

    inv = (mask == 0).astype(np.uint8)
    count, lab, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=8, ltype=cv2.CV_32S)
    outside = np.zeros(count, dtype=bool)
    for edge in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
        outside[edge] = True
    outside[0] = True  # label 0 is the mask itself, not a hole
    if max_fraction < 1.0:
        outside |= stats[:, cv2.CC_STAT_AREA] > max_fraction * int(np.count_nonzero(mask))
    return (mask != 0) | ~outside[lab]


def keep_large_components(
    masks: torch.Tensor, ratio: float = 1.0, min_area: int = 0, backend: str = "auto"
) -> torch.Tensor:
    """Keep, per image, the largest component and those with at least ``ratio`` of its area.

    Args:
        masks: ``(N, H, W)`` bool.
        ratio: in [0, 1]; 1.0 keeps only the largest (all of them on a tie), 0.0 keeps all.
        min_area: components below this many pixels are dropped in any case.
        backend: see :func:`connected_components`.

    Returns:
        ``(N, H, W)`` bool.
    """
    masks = _as_mask(masks, "masks")
    check_shape(masks, ["N", "H", "W"], "masks")
    if _backend(backend, masks.device) == "opencv":
        return _per_image_cv(masks, lambda m: _keep_large_cv(m, ratio, min_area))
    labels = connected_components(masks, "kornia")
    n = labels.shape[0]
    flat = labels.reshape(n, -1)
    counts = torch.bincount(flat.reshape(-1), minlength=1)
    counts[0] = 0
    area = counts[flat]  # (N, HW): area of each pixel's component, 0 on the background
    largest = area.amax(dim=1, keepdim=True)
    keep = (area > 0) & (area.to(torch.float64) >= ratio * largest.to(torch.float64)) & (area >= min_area)
    return keep.reshape(masks.shape)


def fill_holes(masks: torch.Tensor, backend: str = "auto", max_fraction: float = 1.0) -> torch.Tensor:
    """Fill the background regions that do not touch the image border.

    Background components are 8-connected, as ``scipy.ndimage.binary_fill_holes`` with a 3×3
    structure of ones: a hole that touches the outside only at a corner leaks and is not filled.

    Args:
        masks: ``(N, H, W)`` bool.
        backend: see :func:`connected_components`.
        max_fraction: fill only holes of at most this fraction of the image's mask area
            (1.0: all holes).

    Returns:
        ``(N, H, W)`` bool, ``masks`` with its holes set.
    """
    masks = _as_mask(masks, "masks")
    check_shape(masks, ["N", "H", "W"], "masks")
    if _backend(backend, masks.device) == "opencv":
        return _per_image_cv(masks, lambda m: _fill_holes_cv(m, max_fraction))
    inv = ~masks
    labels = connected_components(inv, "kornia")
    border = torch.cat([labels[:, 0, :], labels[:, -1, :], labels[:, :, 0], labels[:, :, -1]], dim=1)
    holes = inv & ~torch.isin(labels, torch.unique(border))
    if max_fraction < 1.0:
        n = labels.shape[0]
        flat = labels.reshape(n, -1)
        area = torch.bincount(flat.reshape(-1))[flat]  # (N, HW): area of each pixel's component
        limit = max_fraction * masks.reshape(n, -1).sum(1, keepdim=True).to(torch.float64)
        holes = holes & (area.to(torch.float64) <= limit).reshape(masks.shape)
    return masks | holes


def morphology(masks: torch.Tensor, radius: int, op: str, backend: str = "auto") -> torch.Tensor:
    """Binary opening or closing with a disc of ``radius`` pixels.

    Pixels outside the image are left out of each window (kornia's ``geodesic`` border,
    OpenCV's default border for erosion and dilation), so a mask touching the border is not
    eroded from there.

    Args:
        masks: ``(N, H, W)`` bool.
        radius: disc radius in pixels (:func:`disk_kernel`); 0 returns the masks unchanged.
        op: ``"opening"`` (erosion then dilation: removes specks) or ``"closing"`` (dilation then
            erosion: bridges gaps).
        backend: ``"kornia"`` (``kornia.morphology``), ``"opencv"`` (``cv2.morphologyEx``) or
            ``"auto"``.

    Returns:
        ``(N, H, W)`` bool.
    """
    masks = _as_mask(masks, "masks")
    check_shape(masks, ["N", "H", "W"], "masks")
    if op not in ("opening", "closing"):
        raise ConfigError(f"morphology: op must be 'opening' or 'closing', got {op!r}")
    if radius <= 0 or masks.numel() == 0:
        return masks
    backend = _backend(backend, masks.device)
    if backend == "kornia":
        x = masks[:, None].to(torch.get_default_dtype())
        kernel = disk_kernel(radius, device=masks.device, dtype=x.dtype)
        fn = kornia.morphology.opening if op == "opening" else kornia.morphology.closing
        return fn(x, kernel, border_type="geodesic")[:, 0] > 0.5
    import cv2

    kernel = disk_kernel(radius, dtype=torch.uint8).numpy()
    cv_op = cv2.MORPH_OPEN if op == "opening" else cv2.MORPH_CLOSE
    arr = masks.detach().to("cpu", torch.uint8).numpy()
    out = np.stack([cv2.morphologyEx(a, cv_op, kernel) for a in arr])
    return torch.from_numpy(out).to(masks.device) > 0


#: Clean-up that keeps the silhouette closest to the true one (radii scaled from full HD, only
#: specks filled): on rendered VGA frames IoU >= 0.989 with the exact masks, against 0.920 for
#: the pixel-radius, fill-every-hole clean-up (:data:`PIXEL_CLEANUP`). The defaults since the
#: fifth landing (docs/silhouettes.md); kept as a name for configs that set it explicitly.
FIDELITY = {"reference_size": 1920, "max_hole_fraction": 0.002}

#: The clean-up defaults until the fifth landing: 1 / 3-pixel radii at any resolution and every
#: hole filled. ``silhouettes.params: {reference_size: 0, max_hole_fraction: 1.0}`` in a run config.
PIXEL_CLEANUP = {"reference_size": 0, "max_hole_fraction": 1.0}


def scaled_radius(radius: int, size: tuple[int, int], reference_size: int = 1920) -> int:
    """A disc radius given at ``reference_size`` pixels, for an image of ``size``.

    Args:
        radius: pixels at an image whose longer side is ``reference_size``.
        size: (H, W) of the image (the order does not matter: the longer side is used).
        reference_size: the longer side the radius refers to; 0 returns ``radius`` unchanged.

    Returns:
        ``floor(radius · max(H, W) / reference_size + 0.5)`` (rounded half up), >= 0.
    """
    if reference_size <= 0 or radius <= 0:
        return int(radius)
    return int(math.floor(radius * max(int(size[0]), int(size[1])) / reference_size + 0.5))


def clean_masks(
    masks: torch.Tensor, params: SilhouetteParams | None = None, **overrides: Any
) -> torch.Tensor:
    """Clean binary masks from any source: opening, closing, large components, hole filling.

    Usable on background-subtraction output, learned-segmenter output or the capture's
    ``silhouettes/`` masks. Only the ``opening_radius``, ``closing_radius``,
    ``reference_size``, ``component_ratio``, ``min_component_area``, ``fill_holes``,
    ``max_hole_fraction`` and ``backend`` fields of ``params`` are used. With a
    ``reference_size`` the disc radii are scaled to the image size by :func:`scaled_radius`.

    Args:
        masks: ``(B, C, H, W)`` (any leading dims), bool or numeric (non-zero = person).
        params: options; keyword ``overrides`` replace single fields.

    Returns:
        ``(B, C, H, W)`` bool on the masks' device. An empty mask stays empty.
    """
    p = _params(params, overrides)
    m = _as_mask(masks, "masks")
    shape = m.shape
    h, w = shape[-2:]
    if m.numel() == 0:
        return m.clone()
    m = m.reshape(-1, h, w)
    m = morphology(m, scaled_radius(p.opening_radius, (h, w), p.reference_size), "opening", p.backend)
    m = morphology(m, scaled_radius(p.closing_radius, (h, w), p.reference_size), "closing", p.backend)
    if p.component_ratio > 0 or p.min_component_area > 0:
        m = keep_large_components(m, p.component_ratio, p.min_component_area, p.backend)
    if p.fill_holes:
        m = fill_holes(m, p.backend, p.max_hole_fraction)
    return m.reshape(shape)


def subtract_background(
    frames: torch.Tensor,
    plate: torch.Tensor,
    params: SilhouetteParams | None = None,
    **overrides: Any,
) -> torch.Tensor:
    """Silhouettes by background subtraction: :func:`foreground_mask` then :func:`clean_masks`.

    Args:
        frames: ``(B, C, 3, H, W)`` RGB, uint8 or float in [0, 1].
        plate: ``(C, 3, H, W)`` or ``(B, C, 3, H, W)`` empty-scene background (a recorded plate or
            :func:`median_background`).
        params: thresholds and cleanup options; keyword ``overrides`` replace single fields,
            e.g. ``subtract_background(frames, plate, intensity_threshold=0.15)``.

    Returns:
        ``(B, C, H, W)`` bool masks, True on the person.
    """
    p = _params(params, overrides)
    return clean_masks(foreground_mask(frames, plate, p), p)


def mask_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Intersection over union of two mask batches.

    Args:
        a: ``(B, C, H, W)`` (any leading dims), bool or numeric (non-zero = person).
        b: same shape as ``a``.

    Returns:
        ``(B, C)`` IoU in the default float dtype; 1.0 where both masks are empty (they agree).
    """
    a = _as_mask(a, "a")
    b = _as_mask(b, "b")
    if a.shape != b.shape:
        raise ShapeError(f"mask_iou: expected masks of equal shape, got a {tuple(a.shape)} and b {tuple(b.shape)}")
    b = b.to(a.device)
    inter = (a & b).flatten(-2).sum(-1)
    union = (a | b).flatten(-2).sum(-1)
    dtype = torch.get_default_dtype()
    return torch.where(union > 0, inter.to(dtype) / union.clamp_min(1).to(dtype), torch.ones((), dtype=dtype,
                                                                                             device=a.device))


# --------------------------------------------------------------------------------------------
# background plate
# --------------------------------------------------------------------------------------------

def median_background(
    frames: torch.Tensor | Iterable[Any], max_frames: int = 50, stride: int = 1
) -> torch.Tensor:
    """Temporal median plate, for captures recorded without an empty-scene plate.

    A pixel's median over time is the background wherever the person covers it in less than
    half of the sampled frames. A subject who stays in place (a treadmill) is not removed: use
    :class:`MediaPipeSegmenter` there.

    Args:
        frames: ``(T, C, 3, H, W)`` tensor, or a sequence / iterable of ``(C, 3, H, W)`` tensors or
            numpy arrays (e.g. a video reader). Tensors and sequences with a length are sampled at
            ``max_frames`` evenly spaced frames; a plain iterator takes every ``stride``-th frame
            until ``max_frames`` are collected.
        max_frames: at most this many frames enter the median.
        stride: step of a plain iterator.

    Returns:
        ``(C, 3, H, W)`` plate, same dtype and device as the frames (the lower median for an even
        count, so uint8 stays exact).
    """
    if not (isinstance(max_frames, int) and max_frames >= 1):
        raise ConfigError(f"median_background: max_frames must be an integer >= 1, got {max_frames!r}")
    if not (isinstance(stride, int) and stride >= 1):
        raise ConfigError(f"median_background: stride must be an integer >= 1, got {stride!r}")
    if isinstance(frames, torch.Tensor):
        check_shape(frames, ["T", "C", "3", "H", "W"], "frames")
        t = frames.shape[0]
        if t == 0:
            raise ShapeError("median_background: frames has no frame (T = 0)")
        idx = torch.linspace(0, t - 1, min(t, max_frames)).round().long().unique()
        stack = frames[idx.to(frames.device)]
    else:
        if hasattr(frames, "__len__") and hasattr(frames, "__getitem__"):
            t = len(frames)
            idx = np.unique(np.linspace(0, t - 1, min(t, max_frames)).round().astype(int)) if t else []
            chosen = [frames[int(i)] for i in idx]
        else:
            chosen = []
            for i, fr in enumerate(frames):
                if i % stride == 0:
                    chosen.append(fr)
                    if len(chosen) >= max_frames:
                        break
        if not chosen:
            raise ShapeError("median_background: frames has no frame")
        chosen = [c if isinstance(c, torch.Tensor) else torch.as_tensor(np.asarray(c)) for c in chosen]
        for i, c in enumerate(chosen):
            check_shape(c, ["C", "3", "H", "W"], f"frames[{i}]")
            if c.shape != chosen[0].shape:
                raise ShapeError(
                    f"median_background: frame {i} has shape {tuple(c.shape)}, frame 0 {tuple(chosen[0].shape)}"
                )
        stack = torch.stack([c.to(chosen[0].device) for c in chosen])
    # Row blocks bound the sort's working memory (full-HD video: T×C×3×H×W bytes per copy).
    out = torch.empty(stack.shape[1:], dtype=stack.dtype, device=stack.device)
    step = _MEDIAN_ROWS
    for r in range(0, stack.shape[-2], step):
        out[..., r:r + step, :] = stack[..., r:r + step, :].median(dim=0).values
    return out


# --------------------------------------------------------------------------------------------
# learned segmenter (optional extra)
# --------------------------------------------------------------------------------------------

def _import_mediapipe(who: str = "MediaPipeSegmenter"):
    try:
        import mediapipe  # noqa: F401
        from mediapipe.python.solutions import pose as mp_pose
    except ImportError as exc:  # mediapipe missing, or a broken cv2/protobuf beside it
        raise MissingExtraError(
            f"{who} needs the optional extra mediapipe==0.10.14 ({exc}). Install it with: "
            f"{MEDIAPIPE_INSTALL}"
        ) from exc
    return mp_pose


def landmark_pixels(pose_landmarks, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """MediaPipe's normalised pose landmarks as OpenCV pixels (33, 2) (pixel centres at integers)
    and their visibility (33,), for an image of ``width`` x ``height``."""
    lms = pose_landmarks.landmark
    xy = np.array([(lm.x * width - 0.5, lm.y * height - 0.5) for lm in lms], dtype=np.float64)
    return xy, np.array([lm.visibility for lm in lms], dtype=np.float64)


class MediaPipeSegmenter:
    """Single-person segmentation with MediaPipe's legacy Pose solution (BlazePose + mask).

    mediapipe 0.10.14 ships its pose and segmentation models inside the wheel, so this works
    offline. The pose model follows one person, so a second person in the background is not
    segmented. One tracker per camera keeps temporal smoothing per video stream: feed each
    camera's frames in time order, and call :meth:`reset` between sequences. Runs on the CPU;
    masks come back on the frames' device.

    Args:
        model_complexity: 1 (BlazePose "full", the one model that ships in the 0.10.14 wheel);
            0 (lite) and 2 (heavy) are downloaded by MediaPipe on first use, which needs internet.
        threshold: the segmentation probability above which a pixel is the person.
        static_image_mode: treat every frame independently (no tracking); slower.
        smooth_segmentation: temporal smoothing of the mask (video mode only).
        min_detection_confidence: MediaPipe's person-detection confidence.

    Raises:
        MissingExtraError: mediapipe is not installed (the message names the pip command).
    """

    def __init__(
        self,
        model_complexity: int = 1,
        threshold: float = 0.5,
        static_image_mode: bool = False,
        smooth_segmentation: bool = True,
        min_detection_confidence: float = 0.5,
    ) -> None:
        self._mp_pose = _import_mediapipe()
        if model_complexity not in (0, 1, 2):
            raise ConfigError(f"MediaPipeSegmenter: model_complexity must be 0, 1 or 2, got {model_complexity!r}")
        if not 0.0 < threshold < 1.0:
            raise ConfigError(f"MediaPipeSegmenter: threshold must be in (0, 1), got {threshold!r}")
        self.model_complexity = model_complexity
        self.threshold = float(threshold)
        self.static_image_mode = bool(static_image_mode)
        self.smooth_segmentation = bool(smooth_segmentation)
        self.min_detection_confidence = float(min_detection_confidence)
        self._trackers: dict = {}
        self.last_landmarks: tuple[torch.Tensor, torch.Tensor] | None = None

    def _tracker(self, camera: Hashable):
        if camera not in self._trackers:
            self._trackers[camera] = self._mp_pose.Pose(
                static_image_mode=self.static_image_mode,
                model_complexity=self.model_complexity,
                smooth_landmarks=True,
                enable_segmentation=True,
                smooth_segmentation=self.smooth_segmentation,
                min_detection_confidence=self.min_detection_confidence,
            )
        return self._trackers[camera]

    def probabilities(self, frames: torch.Tensor, cameras: Sequence[Hashable] | None = None) -> torch.Tensor:
        """Person probability per pixel.

        Args:
            frames: ``(B, C, 3, H, W)`` RGB, uint8 or float in [0, 1], frames in time order along B.
            cameras: C keys naming the video streams (e.g. camera names), one tracker per key;
                default ``range(C)``. Pass them when cameras of different sizes go through
                separate calls, so that each stream keeps its own tracker.

        Returns:
            ``(B, C, H, W)`` probabilities in [0, 1] (0 where no person was found), float in the
            frames' float dtype (the default dtype for uint8), on the frames' device.

        The pose model's 33 BlazePose landmarks of the same frames are kept in
        ``last_landmarks``: pixels ``(B, C, 33, 2)`` float64 (OpenCV pixel centres) and
        visibility ``(B, C, 33)`` in [0, 1] (0 where no person was found), on the CPU; see
        :mod:`torchmocap.track.init_pose` for their use.
        """
        check_shape(frames, ["B", "C", "3", "H", "W"], "frames")
        dtype = frames.dtype if frames.is_floating_point() else torch.get_default_dtype()
        if frames.dtype == torch.uint8:
            u8 = frames
        else:
            u8 = (_as_float_image(frames, "frames", None) * 255.0).round().clamp(0, 255).to(torch.uint8)
        arr = u8.detach().cpu().permute(0, 1, 3, 4, 2).contiguous().numpy()  # (B, C, H, W, 3)
        b, c, h, w, _ = arr.shape
        keys = list(range(c)) if cameras is None else list(cameras)
        if len(keys) != c:
            raise ShapeError(f"MediaPipeSegmenter: {len(keys)} camera keys for {c} cameras in frames")
        out = np.zeros((b, c, h, w), dtype=np.float32)
        px = np.zeros((b, c, 33, 2))
        vis = np.zeros((b, c, 33))
        for i in range(b):
            for j in range(c):
                result = self._tracker(keys[j]).process(arr[i, j])
                if result.segmentation_mask is not None:
                    out[i, j] = result.segmentation_mask
                if result.pose_landmarks is not None:
                    px[i, j], vis[i, j] = landmark_pixels(result.pose_landmarks, w, h)
        self.last_landmarks = (torch.from_numpy(px), torch.from_numpy(vis))
        return torch.from_numpy(out).to(device=frames.device, dtype=dtype)

    def __call__(self, frames: torch.Tensor, cameras: Sequence[Hashable] | None = None) -> torch.Tensor:
        """Person masks.

        Args:
            frames: ``(B, C, 3, H, W)`` RGB, uint8 or float in [0, 1], frames in time order.
            cameras: C keys of the video streams (see :meth:`probabilities`).

        Returns:
            ``(B, C, H, W)`` bool, True where the probability exceeds ``threshold``. Pass it
            through :func:`clean_masks` to keep one component and fill holes.
        """
        return self.probabilities(frames, cameras) > self.threshold

    def reset(self) -> None:
        """Forget the trackers (start of a new sequence)."""
        self.close()

    def close(self) -> None:
        """Release the MediaPipe graphs."""
        for tracker in self._trackers.values():
            tracker.close()
        self._trackers = {}

    def __enter__(self) -> MediaPipeSegmenter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
