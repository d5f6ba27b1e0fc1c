"""How a synthetic capture looks: clothing colours, texture, floor tone and a lighting change.

:class:`Appearance` is the optional ``appearance=`` of :func:`torchmocap.synthetic.synth.synthesize`
(None keeps the default look, byte for byte). It stresses background subtraction and the visual
hull the way real rooms and clothing do:

- camouflage: the shirt (``top``) or the trousers (``bottom``) take an RGB colour, or exactly
  the mean colour of the background plates' wall pixels (``"wall"``) or floor pixels
  (``"floor"``), so white-on-white and dark-on-dark are exact;
- ``texture_sigma``: per-vertex albedo noise (a printed or creased fabric);
- ``floor_gain``: a darker (or lighter) floor, for dark trousers on a dark floor;
- ``light_change_frame`` / ``light_change_gain``: from that frame on the whole rendered frame
  (room and subject) is multiplied by the gain, while the background plates stay those of the
  first lighting (a cloud, a lamp switched off halfway through a trial).

Convention:
    Colours are RGB in 0..255 (albedo; the rendered colour is the albedo times the Lambertian
    shading factor in [ambient, 1]). The segments of the top are the trunk and both upper arms
    (:data:`TOP_SEGMENTS`), those of the bottom the pelvis, thighs and shanks
    (:data:`BOTTOM_SEGMENTS`): the shirt and trousers of :data:`torchmocap.render.SEGMENT_COLORS`.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Optional, Sequence, Union

import numpy as np
import torch

from .. import render
from ..errors import ConfigError

__all__ = [
    "Appearance",
    "TOP_SEGMENTS",
    "BOTTOM_SEGMENTS",
    "background_mean_colors",
    "resolve_color",
    "appearance_vertex_colors",
    "relight",
]

TOP_SEGMENTS: tuple[str, ...] = ("trunk", "left_upper_arm", "right_upper_arm")
"""Segments dressed by :attr:`Appearance.top` (the shirt)."""
BOTTOM_SEGMENTS: tuple[str, ...] = ("pelvis", "left_thigh", "right_thigh", "left_shank", "right_shank")
"""Segments dressed by :attr:`Appearance.bottom` (the trousers)."""

ColorSpec = Union[None, str, Sequence[float]]
_KEYWORDS = ("wall", "floor")


@dataclass
class Appearance:
    """The look of a synthetic capture (every field's default keeps today's look)."""

    top: ColorSpec = None
    """Shirt colour (trunk, upper arms): None (the segment colours), an RGB triple 0..255, or
    ``"wall"`` / ``"floor"``: the mean colour of the plates' wall / floor pixels."""
    bottom: ColorSpec = None
    """Trousers colour (pelvis, thighs, shanks), as ``top``."""
    texture_sigma: float = 0.0
    """Per-vertex albedo noise, standard deviation in grey levels (0..255), one value per vertex
    and channel, seeded by the capture's seed; 0 = none."""
    floor_gain: float = 1.0
    """The floor's colour is multiplied by this (e.g. 0.35 for a dark floor; 1 = unchanged)."""
    light_change_frame: Optional[int] = None
    """From this frame on the whole rendered frame is multiplied by ``light_change_gain``
    (None = no change); the plates in ``background/`` keep the first lighting."""
    light_change_gain: float = 1.0
    """The brightness factor of the lighting change (e.g. 0.8)."""

    def validate(self) -> None:
        """Raise :class:`~torchmocap.errors.ConfigError` naming the bad field."""
        for key in ("top", "bottom"):
            _check_color(getattr(self, key), f"appearance.{key}")
        if not (math.isfinite(self.texture_sigma) and self.texture_sigma >= 0):
            raise ConfigError(f"appearance.texture_sigma: must be a finite number >= 0, got {self.texture_sigma}")
        if not (math.isfinite(self.floor_gain) and self.floor_gain > 0):
            raise ConfigError(f"appearance.floor_gain: must be a finite number > 0, got {self.floor_gain}")
        if not (math.isfinite(self.light_change_gain) and self.light_change_gain > 0):
            raise ConfigError(f"appearance.light_change_gain: must be a finite number > 0, got "
                              f"{self.light_change_gain}")
        f = self.light_change_frame
        if f is not None and (isinstance(f, bool) or not isinstance(f, (int, np.integer)) or f < 0):
            raise ConfigError(f"appearance.light_change_frame: must be None or an integer >= 0, got {f!r}")

    def changes_light(self, frame: int) -> bool:
        """Whether frame ``frame`` is rendered under the changed lighting."""
        return self.light_change_frame is not None and frame >= self.light_change_frame

    def to_dict(self) -> dict[str, Any]:
        """JSON-able fields (colour triples as lists)."""
        d = asdict(self)
        for key in ("top", "bottom"):
            if d[key] is not None and not isinstance(d[key], str):
                d[key] = [float(v) for v in d[key]]
        return d


def _check_color(spec: ColorSpec, what: str) -> None:
    if spec is None:
        return
    if isinstance(spec, str):
        if spec not in _KEYWORDS:
            raise ConfigError(f"{what}: expected None, an RGB triple 0..255, 'wall' or 'floor', got {spec!r}")
        return
    try:
        v = [float(x) for x in spec]
    except (TypeError, ValueError):
        raise ConfigError(f"{what}: expected None, an RGB triple 0..255, 'wall' or 'floor', got {spec!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) and 0 <= x <= 255 for x in v):
        raise ConfigError(f"{what}: an RGB triple needs 3 numbers in 0..255, got {spec!r}")


def background_mean_colors(plates: torch.Tensor | np.ndarray, floor_xy: torch.Tensor | np.ndarray) -> dict[str, np.ndarray]:
    """Mean RGB (0..255, float64) of the plates' wall pixels and floor pixels, over all cameras.

    Args:
        plates: (C, H, W, 3) uint8 background plates (:attr:`torchmocap.synthetic.scene.Scene.plates`).
        floor_xy: (C, H, W, 2) the floor point each pixel sees, NaN where it sees a wall.

    Returns:
        ``{"wall": (3,), "floor": (3,)}``; a kind no pixel sees is NaN.
    """
    p = np.asarray(plates, dtype=np.float64).reshape(-1, 3)
    on_floor = np.isfinite(np.asarray(floor_xy)[..., 0]).reshape(-1)
    out = {}
    for key, sel in (("floor", on_floor), ("wall", ~on_floor)):
        out[key] = p[sel].mean(0) if sel.any() else np.full(3, np.nan)
    return out


def resolve_color(spec: ColorSpec, means: dict[str, np.ndarray]) -> Optional[tuple[float, float, float]]:
    """The RGB triple (0..255) of a colour spec: None stays None, ``"wall"``/``"floor"`` is the
    mean of :func:`background_mean_colors`, a triple is returned as floats."""
    _check_color(spec, "colour")
    if spec is None:
        return None
    if isinstance(spec, str):
        v = means[spec]
        if not np.isfinite(v).all():
            raise ConfigError(f"appearance: no camera pixel sees the {spec}, so its mean colour is undefined")
        return tuple(float(x) for x in v)
    return tuple(float(x) for x in spec)


def appearance_vertex_colors(
    labels: torch.Tensor,
    appearance: Appearance,
    means: dict[str, np.ndarray],
    seed: int = 0,
) -> tuple[torch.Tensor, dict[str, Optional[tuple[float, float, float]]]]:
    """Per-vertex albedo of a dressed body.

    Args:
        labels: (V,) segment index per vertex (:data:`torchmocap.names.SEGMENTS` order).
        appearance: the clothing colours and texture.
        means: :func:`background_mean_colors` of the capture's plates (for ``"wall"``/``"floor"``).
        seed: seeds the texture noise.

    Returns:
        (V, 3) float64 albedo in [0, 1] on the device of ``labels``, and the resolved
        ``{"top": rgb or None, "bottom": rgb or None}``.
    """
    top = resolve_color(appearance.top, means)
    bottom = resolve_color(appearance.bottom, means)
    colors = dict(render.SEGMENT_COLORS)
    for segs, rgb in ((TOP_SEGMENTS, top), (BOTTOM_SEGMENTS, bottom)):
        if rgb is not None:
            for s in segs:
                colors[s] = rgb
    albedo = render.segment_vertex_colors(labels, colors)
    if appearance.texture_sigma > 0:
        gen = torch.Generator().manual_seed(int(seed) * 1_000_003 + 0x7E47)
        n = torch.randn(albedo.shape, generator=gen, dtype=torch.float64) * (appearance.texture_sigma / 255.0)
        albedo = (albedo + n.to(albedo.device)).clamp(0, 1)
    return albedo, {"top": top, "bottom": bottom}


def relight(frames: np.ndarray, gain: float) -> np.ndarray:
    """Frames (..., 3) uint8 multiplied by ``gain``, rounded and clipped to 0..255."""
    if gain == 1.0:
        return frames
    return np.clip(np.rint(frames.astype(np.float32) * np.float32(gain)), 0, 255).astype(np.uint8)

