"""Match a calibration to a capture's media: camera names, camera order and image sizes.

Rules (documented in ``docs/calibration.md``):
    - **Names.** Every media (video or image folder) must have a calibrated camera of the same
      name; otherwise :class:`CalibrationError` lists the media with no camera and the cameras
      with no media. Calibrated cameras without media are allowed (a capture may use a subset
      of a lab's cameras); they are dropped with a warning.
    - **Order.** The returned rig follows the media order.
    - **Sizes.** When a decoded image size differs from the calibration's:
        * same aspect ratio (within one pixel over the long side): the video is a resampled copy;
          K is scaled with :meth:`CameraRig.with_sizes` and a warning is given;
        * different aspect ratio: by default (``aspect="letterbox"``) the video is the
          calibration image scaled uniformly to fit and centred with padding bars (what
          ``ffmpeg scale=...:force_original_aspect_ratio=decrease,pad=...`` writes). The Pose2Sim
          demo's 1080x1920 videos of a 1088x1920 calibration are exactly that: 7 black rows at the
          top and bottom, the content 1906 rows high = 1920 * 1080 / 1088. Other rules:
          ``"crop"`` (a centred crop, same focal length), ``"stretch"`` (independent x/y scaling)
          or ``"error"``. A warning is given in every case;
        * a size equal to the calibration's transposed size is an error (a rotated video, or
          sizes given as (height, width));
        * cameras whose file held no size (EasyMocap, some OpenCV files) take the media size
          without touching K, with a warning.
"""
from __future__ import annotations

from typing import Mapping

import torch

from ..cameras import CameraRig
from ..errors import CalibrationError

ASPECT_RULES = ("letterbox", "crop", "stretch", "error")


def _affine_intrinsics(K: torch.Tensor, scale: tuple[float, float], offset: tuple[float, float]) -> torch.Tensor:
    """Intrinsics (3, 3) after the image map ``x1 = scale * x0 + offset`` in pixel-edge coordinates.

    With integer pixel centres, a pixel centre u maps to ``scale * (u + 0.5) + offset - 0.5``.
    """
    sx, sy = scale
    ox, oy = offset
    K = K.clone()
    K[0, 0] = K[0, 0] * sx
    K[0, 1] = K[0, 1] * sx
    K[1, 1] = K[1, 1] * sy
    K[0, 2] = (K[0, 2] + 0.5) * sx + ox - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy + oy - 0.5
    return K


def letterbox_intrinsics(K: torch.Tensor, calib_size: tuple[int, int], media_size: tuple[int, int]) -> torch.Tensor:
    """Intrinsics (3, 3) of an image scaled uniformly to fit ``media_size`` and centred with bars.

    Args:
        K: (3, 3) intrinsics at ``calib_size`` (width, height).
        calib_size: the calibration's (width, height).
        media_size: the decoded (width, height).
    """
    (w0, h0), (w1, h1) = calib_size, media_size
    s = min(w1 / w0, h1 / h0)
    return _affine_intrinsics(K, (s, s), ((w1 - s * w0) / 2, (h1 - s * h0) / 2))


def crop_intrinsics(K: torch.Tensor, calib_size: tuple[int, int], media_size: tuple[int, int]) -> torch.Tensor:
    """Intrinsics (3, 3) of a centred crop (or centred padding) of the calibration image, same focal."""
    (w0, h0), (w1, h1) = calib_size, media_size
    return _affine_intrinsics(K, (1.0, 1.0), ((w1 - w0) / 2, (h1 - h0) / 2))


def same_aspect(calib_size: tuple[int, int], media_size: tuple[int, int]) -> bool:
    """Whether scaling ``calib_size`` to ``media_size`` is uniform to within one pixel over the long side."""
    (w0, h0), (w1, h1) = calib_size, media_size
    return abs(w1 / w0 - h1 / h0) * max(w1, h1) < 1.0


def match_media(
    rig: CameraRig,
    media_sizes: Mapping[str, tuple[int, int]],
    source: str,
    aspect: str = "letterbox",
) -> tuple[CameraRig, list[str]]:
    """Check a rig against a capture's media and reconcile names, order and image sizes.

    Args:
        rig: the calibration (C cameras).
        media_sizes: decoded image size (width, height) of each media, by media name, in the
            capture's media order (M media).
        source: name of the calibration file (for messages).
        aspect: what a media of another aspect ratio is taken to be: ``"letterbox"`` (default),
            ``"crop"``, ``"stretch"`` or ``"error"``.

    Returns:
        a rig of M cameras in the media order with intrinsics at the media sizes, and the list
        of warnings (also appended to ``rig.meta["warnings"]``). ``rig.meta["media_maps"][name]``
        records how the media maps the calibration image: ``rule`` (``same``, ``scale``,
        ``letterbox``, ``crop``, ``size_from_media``) and ``scale``/``offset`` (x, y) with
        ``x_media = scale * x_calib + offset`` in pixel-edge coordinates (a letterbox's bars
        are the media pixels outside the mapped calibration image).

    Raises:
        CalibrationError: naming ``source``, for media with no camera (listing the cameras with no
            media too), transposed sizes, or a different aspect ratio when ``aspect="error"``.
    """
    if aspect not in ASPECT_RULES:
        raise CalibrationError(f"aspect rule must be one of {ASPECT_RULES}, got {aspect!r}")
    media = [str(m) for m in media_sizes]
    if not media:
        raise CalibrationError(f"{source}: the capture has no media to match the cameras {rig.names} with")
    cams = set(rig.names)
    no_camera = [m for m in media if m not in cams]
    no_media = [n for n in rig.names if n not in set(media)]
    if no_camera:
        raise CalibrationError(
            f"{source}: camera names do not match the media: media with no camera {no_camera}; "
            f"cameras with no media {no_media} (calibration cameras: {rig.names}; media: {media})"
        )
    warnings: list[str] = []
    if no_media:
        warnings.append(f"{source}: cameras {no_media} have no media and are not used")
    out = rig.select(media)
    guessed = set(rig.meta.get("sizes_guessed", []))

    sizes = [tuple(int(v) for v in out.sizes[c].tolist()) for c in range(len(out))]
    new_sizes = []
    for c, name in enumerate(out.names):
        try:
            w1, h1 = (int(v) for v in media_sizes[name])
        except (TypeError, ValueError):
            raise CalibrationError(f"{source}: media {name!r}: size must be (width, height), got {media_sizes[name]!r}") from None
        if w1 <= 0 or h1 <= 0:
            raise CalibrationError(f"{source}: media {name!r}: image size must be positive, got {w1}x{h1}")
        new_sizes.append((w1, h1))
    # same-aspect (and guessed-size) cameras first, through CameraRig.with_sizes
    scaled_sizes = []
    for c, name in enumerate(out.names):
        (w0, h0), (w1, h1) = sizes[c], new_sizes[c]
        where = f"{source}: camera {name!r}"
        if (w0, h0) == (w1, h1):
            scaled_sizes.append((w0, h0))
        elif name in guessed:
            warnings.append(f"{where}: image size {w1}x{h1} taken from the media (the file holds none)")
            scaled_sizes.append((w0, h0))
        elif (w0, h0) == (h1, w1):
            raise CalibrationError(
                f"{where}: calibrated for {w0}x{h0} but the media is {w1}x{h1}, the transposed size "
                "(a rotated video, or a size given as (height, width))"
            )
        elif same_aspect((w0, h0), (w1, h1)) or aspect == "stretch":
            what = "same aspect ratio" if same_aspect((w0, h0), (w1, h1)) else "aspect differs; stretched (capture.aspect=stretch)"
            warnings.append(f"{where}: calibrated for {w0}x{h0}, media is {w1}x{h1} ({what}): intrinsics scaled")
            scaled_sizes.append((w1, h1))
        elif aspect == "error":
            raise CalibrationError(
                f"{where}: calibrated for {w0}x{h0} but the media is {w1}x{h1}, another aspect ratio"
            )
        else:
            scaled_sizes.append((w0, h0))
    # how each media maps the calibration image: x_media = scale * x_calib + offset (pixel edges)
    maps: dict[str, dict] = {}
    for c, name in enumerate(out.names):
        (w0, h0), (w1, h1) = sizes[c], scaled_sizes[c]
        maps[name] = {"rule": "same" if (w0, h0) == (w1, h1) else "scale",
                      "scale": (w1 / w0, h1 / h0), "offset": (0.0, 0.0)}
        if name in guessed and sizes[c] != new_sizes[c]:
            maps[name]["rule"] = "size_from_media"
    out = out.with_sizes(scaled_sizes)
    K = out.K.clone()
    for c, name in enumerate(out.names):
        (w0, h0), (w1, h1) = scaled_sizes[c], new_sizes[c]
        if (w0, h0) == (w1, h1) or name in guessed:
            continue
        where = f"{source}: camera {name!r}"
        if aspect == "letterbox":
            K[c] = letterbox_intrinsics(K[c], (w0, h0), (w1, h1))
            s = min(w1 / w0, h1 / h0)
            maps[name] = {"rule": "letterbox", "scale": (s, s), "offset": ((w1 - s * w0) / 2, (h1 - s * h0) / 2)}
            warnings.append(
                f"{where}: calibrated for {w0}x{h0}, media is {w1}x{h1} (another aspect ratio): taken as "
                f"letterboxed (uniform scale {s:.5f}, centred, padding {w1 - s * w0:.1f} px in x and "
                f"{h1 - s * h0:.1f} px in y in all); set capture.aspect=crop or stretch (Capture.open(aspect=...)) if the video was made otherwise"
            )
        else:  # crop
            K[c] = crop_intrinsics(K[c], (w0, h0), (w1, h1))
            maps[name] = {"rule": "crop", "scale": (1.0, 1.0), "offset": ((w1 - w0) / 2, (h1 - h0) / 2)}
            warnings.append(
                f"{where}: calibrated for {w0}x{h0}, media is {w1}x{h1} (another aspect ratio): taken as a "
                "centred crop (same focal length, principal point shifted)"
            )
    result = CameraRig(list(out.names), K, out.R, out.t, out.dist, torch.tensor(new_sizes, device=out.device),
                       dict(out.meta))
    result.meta["warnings"] = list(rig.meta.get("warnings", [])) + warnings
    result.meta["sizes_guessed"] = []
    result.meta["media_maps"] = maps
    return result, warnings
