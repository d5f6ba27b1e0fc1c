"""Capture media: file names, image and mask files, and one camera's frame source.

What :mod:`torchmocap.capture` reads a capture folder's media with (its module docstring gives the
folder layout and the conventions):

    - file names: natural ordering and frame numbers taken from file stems;
    - image and mask files: :func:`read_image_rgb` (H, W, 3) uint8 RGB and :func:`read_mask`
      (H, W) bool, both reading non-ASCII paths;
    - frame sources, one per camera: ``_VideoSource`` (one lazily opened ``cv2.VideoCapture`` that
      reads sequentially and seeks only on a jump, with the frame-count check and trimming of
      truncated videos) and ``_ImageSource`` (an image folder, frame ``i`` its ``i``-th image in
      natural order). Both read frame ``i`` as an (H, W, 3) uint8 RGB array and raise
      :class:`~torchmocap.errors.CaptureError` naming the camera, the file and the frame.
"""
from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .errors import CaptureError

__all__ = [
    "IMAGE_EXTENSIONS",
    "MAX_SEQUENTIAL_SKIP",
    "VIDEO_EXTENSIONS",
    "frame_number",
    "natural_key",
    "read_image_rgb",
    "read_mask",
]

#: Video file suffixes recognised in ``videos/`` (compared in lower case).
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv",
                    ".flv", ".mts", ".m2ts", ".ts", ".mjpeg", ".mjpg")
#: Image file suffixes recognised in ``images/<cam>/``, ``background/`` and ``silhouettes/<cam>/``.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: A forward jump of at most this many frames is decoded through instead of seeking.
MAX_SEQUENTIAL_SKIP = 48

_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key that orders digit runs by value: ``cam2 < cam10``, ``9.png < 10.png``."""
    parts = _DIGITS.split(name)
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p.lower()) for p in parts)


def frame_number(stem: str) -> int | None:
    """The last run of digits in a file stem (``"frame_0012"`` -> 12), or None."""
    runs = _DIGITS.findall(stem)
    return int(runs[-1]) if runs else None


def _imread(path: Path, flags: int) -> np.ndarray | None:
    """``cv2.imread`` that also reads non-ASCII paths; None when unreadable."""
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    return cv2.imdecode(data, flags)


def read_image_rgb(path: str | Path) -> np.ndarray | None:
    """An image file as an (H, W, 3) uint8 RGB array (grey and 16-bit images converted), or None."""
    img = _imread(Path(path), cv2.IMREAD_COLOR)
    if img is None:
        return None
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: str | Path) -> np.ndarray | None:
    """A mask file as an (H, W) bool array, or None when unreadable.

    A pixel is ``True`` (person) where any colour channel is non-zero; an alpha channel is
    ignored.
    """
    img = _imread(Path(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    if img.ndim == 2:
        return img != 0
    return (img[..., :3] != 0).any(axis=-1)


def _media_files(folder: Path, extensions: Sequence[str]) -> list[Path]:
    """Files in ``folder`` with one of the suffixes, in natural order (no hidden files)."""
    if not folder.is_dir():
        return []
    files = [p for p in folder.iterdir()
             if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in extensions]
    return sorted(files, key=lambda p: natural_key(p.name))


def _numbered(files: Sequence[Path], where: str) -> dict[int, Path]:
    """Map frame number -> file; raises when two files share a number."""
    out: dict[int, Path] = {}
    for p in files:
        n = frame_number(p.stem)
        if n is None:
            continue
        if n in out:
            raise CaptureError(f"{where}: files {out[n].name!r} and {p.name!r} both have frame number {n}")
        out[n] = p
    return out


# ---------------------------------------------------------------------------------- sources
class _VideoSource:
    """One camera's video, decoded with one ``cv2.VideoCapture`` opened lazily.

    ``_pos`` is the index of the frame the next ``cap.read()`` returns (None: unknown).
    """

    kind = "video"

    def __init__(self, name: str, path: Path) -> None:
        self.name = name
        self.path = path
        self._cap: cv2.VideoCapture | None = None
        self._pos: int | None = None
        cap = self._open()
        ok, frame = cap.read()
        if not ok or frame is None:
            self.close()
            raise CaptureError(
                f"camera {name!r}: {path}: the video opens but its first frame cannot be decoded "
                "(corrupt file or unsupported codec)"
            )
        self._pos = 1
        self.size = (int(frame.shape[1]), int(frame.shape[0]))  # (w, h) as decoded
        self.reported_frames = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if math.isfinite(fps) and fps > 0 else None
        self.num_frames = self.reported_frames

    def _where(self) -> str:
        return f"camera {self.name!r}: {self.path}"

    def _open(self) -> cv2.VideoCapture:
        if self._cap is None:
            cap = cv2.VideoCapture(str(self.path))
            if not cap.isOpened():
                cap.release()
                raise CaptureError(
                    f"{self._where()}: cannot open the video (unreadable, corrupt, truncated before "
                    "its index, or an unsupported codec)"
                )
            self._cap = cap
            self._pos = 0
        return self._cap

    def _try_read_at(self, i: int) -> np.ndarray | None:
        """Decode frame ``i`` (seeking if needed); None when it cannot be decoded."""
        cap = self._open()
        if self._pos is None or i < self._pos or i > self._pos + MAX_SEQUENTIAL_SKIP:
            ok = cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            at = int(round(cap.get(cv2.CAP_PROP_POS_FRAMES))) if ok else -1
            if ok and 0 <= at <= i:  # at < i: the seek stopped short (end of stream); decode on
                self._pos = at
            else:  # not seekable, or an inexact seek: decode from the start (slow, but right)
                self.close()
                cap = self._open()
        while self._pos < i:  # short forward jump: decode through
            if not cap.grab():
                self._pos = None
                return None
            self._pos += 1
        ok, frame = cap.read()
        if not ok or frame is None:
            self._pos = None
            return None
        self._pos = i + 1
        return frame

    def verify(self) -> list[str]:
        """Check the reported frame count by decoding the last frame; trim to what decodes.

        Returns:
            warnings (a trimmed or counted frame count).
        """
        where = self._where()
        n = self.reported_frames
        if n <= 0:  # unknown count: decode through the stream
            cap = self._open()
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            count = 0
            while cap.grab():
                count += 1
            self._pos = None
            self.num_frames = max(count, 1)
            return [f"{where}: the video reports no frame count; {self.num_frames} frames decode"]
        if n == 1 or self._try_read_at(n - 1) is not None:
            self.num_frames = n
            return []
        lo, hi = 0, n - 1  # frame lo decodes, frame hi does not
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self._try_read_at(mid) is not None:
                lo = mid
            else:
                hi = mid
        # frame lo is the one the file was cut in: decoders return it half filled, so drop it
        self.num_frames = lo
        if lo == 0:
            raise CaptureError(f"{where}: the video reports {n} frames but only frame 0 decodes (truncated?)")
        return [f"{where}: the video reports {n} frames but only {lo + 1} decode (truncated?); "
                f"using frames 0..{lo - 1} (the last decodable frame, where the file ends, is dropped)"]

    def read(self, i: int) -> np.ndarray:
        """Frame ``i`` as an (H, W, 3) uint8 RGB array; raises :class:`CaptureError` on failure."""
        frame = self._try_read_at(i)
        if frame is None:
            raise CaptureError(
                f"{self._where()}: frame {i} cannot be decoded (the video reports "
                f"{self.reported_frames} frames; it may be truncated or corrupt)"
            )
        if (frame.shape[1], frame.shape[0]) != self.size:
            raise CaptureError(
                f"{self._where()}: frame {i} decodes as {frame.shape[1]}x{frame.shape[0]}, "
                f"expected {self.size[0]}x{self.size[1]} like frame 0"
            )
        return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)

    def frame_number(self, i: int) -> int:
        return i

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap = None
        self._pos = None

    def __getstate__(self) -> dict:  # picklable: the VideoCapture reopens on the next read
        state = dict(self.__dict__)
        state["_cap"] = None
        state["_pos"] = None
        return state


class _ImageSource:
    """One camera's image folder: frame ``i`` is the ``i``-th image in natural order."""

    kind = "images"
    fps = None

    def __init__(self, name: str, folder: Path) -> None:
        self.name = name
        self.path = folder
        self.files = _media_files(folder, IMAGE_EXTENSIONS)
        if not self.files:
            raise CaptureError(f"camera {name!r}: {folder}: no images ({', '.join(IMAGE_EXTENSIONS)})")
        numbers = [frame_number(p.stem) for p in self.files]
        self.numbers: list[int | None] = numbers
        if all(n is not None for n in numbers) and len(numbers) > 1:
            _numbered(self.files, f"camera {name!r}: {folder}")  # duplicates
            steps = np.diff(np.asarray(numbers))
            step = int(steps[0])
            bad = np.nonzero(steps != step)[0]
            if step <= 0 or bad.size:
                k = int(bad[0]) if bad.size else 0
                raise CaptureError(
                    f"camera {name!r}: {folder}: frame numbers jump from {numbers[k]} "
                    f"({self.files[k].name}) to {numbers[k + 1]} ({self.files[k + 1].name}) while "
                    f"the first step is {step}; a frame is missing, and every camera needs every frame"
                )
        first = read_image_rgb(self.files[0])
        if first is None:
            raise CaptureError(f"camera {name!r}: {self.files[0]}: the image cannot be decoded")
        self.size = (int(first.shape[1]), int(first.shape[0]))
        self.num_frames = len(self.files)
        self.reported_frames = self.num_frames

    def verify(self) -> list[str]:
        return []

    def read(self, i: int) -> np.ndarray:
        path = self.files[i]
        img = read_image_rgb(path)
        if img is None:
            raise CaptureError(f"camera {self.name!r}: {path}: frame {i} cannot be decoded")
        if (img.shape[1], img.shape[0]) != self.size:
            raise CaptureError(
                f"camera {self.name!r}: {path}: frame {i} is {img.shape[1]}x{img.shape[0]}, "
                f"expected {self.size[0]}x{self.size[1]} like {self.files[0].name}"
            )
        return img

    def frame_number(self, i: int) -> int:
        n = self.numbers[i]
        return i if n is None else n

    def close(self) -> None:
        pass
