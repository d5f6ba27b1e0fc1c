"""Capture folders: calibrated multi-camera videos or image folders, read lazily in batches.

A capture folder holds::

    calibration.toml | *.qca.txt | calibration.yaml/json   one file; camera names match the media
    videos/<cam>.mp4 (or .avi, .mov, .mkv, ...)  or  images/<cam>/<frame>.png|jpg
    background/<cam>.png|jpg        optional empty-scene plates
    silhouettes/<cam>/<frame>.png   optional precomputed masks (non-zero = person)
    capture.json                    optional, ``{"fps": 50}`` for image folders

:meth:`Capture.open` finds the calibration, lists the media, checks every video and matches the
rig to the media (:func:`torchmocap.calibration.match_media`). Nothing is decoded beyond what the
checks need: :meth:`Capture.read_frames` and :meth:`Capture.iter_batches` decode frames on demand,
with one open ``cv2.VideoCapture`` per camera that reads sequentially and seeks only on a jump, so
a long capture is never held in memory.

Convention:
    - Frames are ``(B, C, 3, Hmax, Wmax)`` uint8 **RGB** tensors, camera-major in the order of
      :attr:`Capture.cameras` (= ``rig.names``).
    - Cameras of different sizes are padded with zeros at the right and bottom to the largest
      width ``Wmax`` and height ``Hmax``. Camera ``c`` fills ``[..., :h_c, :w_c]`` with
      ``(w_c, h_c) = sizes[c]`` (= ``rig.sizes[c]``); the rest is padding, not image.
    - ``sizes`` and ``rig.sizes`` are the decoded sizes; when they differ from the calibration's
      (the Pose2Sim demo's 1080x1920 videos of a 1088x1920 calibration),
      :func:`~torchmocap.calibration.match_media` adapts the intrinsics and says so in
      :attr:`Capture.warnings`.
    - Frame ``i`` of every camera is taken to be simultaneous; the time of frame ``i`` is
      ``i / fps`` seconds.
    - Frame numbers in file names: the last run of digits in the file's stem (``frame_0012.png``
      is number 12). For videos the frame number is the 0-based frame index. For image folders,
      frame ``i`` is the ``i``-th file in natural order and its number is the one in its name.
      The mask of frame ``i`` is ``silhouettes/<cam>/<n>.png`` with ``n`` that frame number
      (leading zeros free: ``12.png`` and ``000012.png`` both match).

Frame counts and truncated videos:
    ``CAP_PROP_FRAME_COUNT`` comes from the container and can be wrong (a truncated AVI keeps
    the count of its header). :meth:`Capture.open` decodes each video's first frame and its last
    reported frame; when the last one fails it bisects for the last decodable frame, trims that
    camera to it and records a warning. The last decodable frame of a truncated video is dropped
    too: the file was cut inside it and decoders return it half filled. All cameras are then
    trimmed to their common range (frames ``0 .. min(counts) - 1``) with a warning when the
    counts differ. A frame that still
    fails to decode when read raises :class:`~torchmocap.errors.CaptureError` naming the camera,
    the file and the frame; frames are never silently zero-filled.
"""
from __future__ import annotations

import json
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
import torch

from .cameras import CameraRig
from .errors import CalibrationError, CaptureError
from .frame_sources import (  # noqa: F401 - re-exported: natural_key, read_mask, ... are public here too
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    _ImageSource,
    _media_files,
    _numbered,
    _VideoSource,
    frame_number,
    natural_key,
    read_image_rgb,
    read_mask,
)

#: Frame rate of an image-folder capture when neither ``fps=`` nor ``capture.json`` gives one.
DEFAULT_IMAGE_FPS = 30.0
#: Relative difference of the cameras' frame rates above which :meth:`Capture.open` refuses them.
FPS_TOLERANCE = 0.01


# ---------------------------------------------------------------------------------- capture
class Capture:
    """A calibrated multi-camera capture whose frames are decoded on demand.

    Build it with :meth:`Capture.open`. It keeps one open decoder per camera; use it as a
    context manager or call :meth:`close`. It pickles (decoders reopen lazily), so it can feed
    ``torch.utils.data.DataLoader`` workers; ``len(capture)`` is T and ``capture[i]`` is frame
    ``i`` as (C, 3, Hmax, Wmax).

    Attributes:
        folder: the capture folder.
        calibration_path: the calibration file read (None when a rig was given).
    """

    def __init__(
        self,
        folder: Path,
        rig: CameraRig,
        sources: list,
        fps: float,
        num_frames: int,
        warnings: list[str],
        calibration_path: Path | None = None,
        num_workers: int | None = None,
    ) -> None:
        self.folder = Path(folder)
        self.calibration_path = calibration_path
        self._rig = rig
        self._sources = sources
        self._fps = float(fps)
        self._num_frames = int(num_frames)
        self._warnings = list(warnings)
        self._num_workers = num_workers or max(1, min(len(sources), os.cpu_count() or 1))
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()  # one reader of the decoders at a time
        self._pool_lock = threading.Lock()
        self._background: torch.Tensor | None = None
        self._mask_index: list[dict[int, Path]] | None = None
        self._mask_missing = [s.name for s in sources if not (self.folder / "silhouettes" / s.name).is_dir()]
        if (self.folder / "silhouettes").is_dir() and 0 < len(self._mask_missing) < len(sources):
            self._warnings.append(
                f"{self.folder / 'silhouettes'}: no mask folder for cameras {self._mask_missing}; "
                "masks are unavailable"
            )

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(
        cls,
        folder: str | Path,
        fps: float | None = None,
        cameras: Sequence[str] | None = None,
        calibration: str | Path | CameraRig | None = None,
        verify: bool = True,
        num_workers: int | None = None,
        aspect: str = "letterbox",
        camera_names: dict[str, str] | None = None,
    ) -> "Capture":
        """Open a capture folder (layout in the module docstring).

        Args:
            folder: the capture folder.
            fps: frame rate in Hz. Default: ``capture.json``'s ``"fps"`` if present, else the
                videos' own rate, else :data:`DEFAULT_IMAGE_FPS` (with a warning) for image folders.
            cameras: the camera names to use, in this order; default all media, in natural order.
            calibration: a calibration file or a :class:`CameraRig` to use instead of the one
                found in ``folder``.
            verify: decode each video's last reported frame (and bisect when it fails) to get a
                true frame count. Costs one seek per camera.
            num_workers: threads decoding cameras in parallel; default min(C, CPU count).
            aspect: how a video whose aspect ratio differs from its calibration was made,
                passed to :func:`torchmocap.calibration.match_media` (``"letterbox"``, ``"crop"``,
                ``"stretch"`` or ``"error"``).
            camera_names: calibration camera name -> media name, for a calibration whose cameras
                are named otherwise than the videos or image folders (``{"cam01": "Camera_1"}``).

        Returns:
            the capture; its ``warnings`` list what was trimmed or assumed.

        Raises:
            CaptureError: no media, ambiguous media, unreadable or corrupt videos or images, frame
                rates that disagree, unknown ``cameras``.
            CalibrationError: no or bad calibration, camera names that do not match the media.
        """
        from .calibration import find_calibration, match_media, read_calibration

        folder = Path(folder)
        if not folder.is_dir():
            raise CaptureError(f"{folder}: capture folder does not exist")
        media = _list_media(folder)
        if cameras is not None:
            cameras = [str(c) for c in cameras]
            unknown = [c for c in cameras if c not in media]
            if unknown or not cameras:
                raise CaptureError(
                    f"{folder}: cameras {unknown or cameras} requested, but the media are {list(media)}"
                )
            if len(set(cameras)) != len(cameras):
                raise CaptureError(f"{folder}: cameras {cameras} lists a camera twice")
            media = {c: media[c] for c in cameras}

        # calibration first (cheap), then the media (decodes a frame or two per camera)
        calibration_path: Path | None = None
        if isinstance(calibration, CameraRig):
            rig, source = calibration, "the given camera rig"
        else:
            calibration_path = Path(calibration) if calibration is not None else find_calibration(folder)
            rig, source = read_calibration(calibration_path), str(calibration_path)
        if camera_names:
            rig = rig.renamed(camera_names, source)
        if cameras is not None:
            missing = [c for c in cameras if c not in set(rig.names)]
            if missing:
                raise CalibrationError(
                    f"{source}: no calibration for cameras {missing}; the calibration has {rig.names}"
                )
            rig = rig.select(cameras)

        read_warnings = list(rig.meta.get("warnings", []))  # the reader's own (size guessed, ...)
        sources, warnings = _open_sources(media, verify, num_workers)
        warnings = read_warnings + warnings
        try:
            # names check, media order, size reconciliation
            rig, match_warnings = match_media(rig, {s.name: s.size for s in sources}, source, aspect=aspect)
            warnings += list(match_warnings)
            if list(rig.names) != [s.name for s in sources]:
                rig = rig.select([s.name for s in sources])

            firsts = {s.name: s.numbers[0] for s in sources if s.kind == "images" and s.numbers[0] is not None}
            if len(set(firsts.values())) > 1:
                warnings.append(
                    f"{folder}: the cameras' first image numbers differ ({firsts}); frames are matched "
                    "by position in each folder (frame i = i-th image)"
                )
            fps_value, fps_warnings = _resolve_fps(folder, fps, sources)
            warnings += fps_warnings

            counts = [s.num_frames for s in sources]
            num_frames = min(counts)
            if len(set(counts)) > 1:
                detail = ", ".join(f"{s.name}={s.num_frames}" for s in sources)
                warnings.append(
                    f"{folder}: cameras have different frame counts ({detail}); using the common "
                    f"range 0..{num_frames - 1}"
                )
            if num_frames <= 0:
                raise CaptureError(f"{folder}: no frames")
        except BaseException:
            for s in sources:
                s.close()
            raise
        return cls(folder, rig, sources, fps_value, num_frames, warnings, calibration_path, num_workers)

    # ------------------------------------------------------------------ properties
    @property
    def rig(self) -> CameraRig:
        """The calibrated cameras, in the order of :attr:`cameras`, sized to the media."""
        return self._rig

    @rig.setter
    def rig(self, rig: CameraRig) -> None:
        """Replace the cameras (e.g. by refined ones): same names, order and image sizes."""
        if list(rig.names) != list(self._rig.names):
            raise CaptureError(f"{self.folder}: the new rig's cameras {list(rig.names)} are not the "
                               f"capture's {list(self._rig.names)}")
        if not torch.equal(rig.sizes.cpu(), self._rig.sizes.cpu()):
            raise CaptureError(f"{self.folder}: the new rig's image sizes {rig.sizes.tolist()} are not "
                               f"the media's {self._rig.sizes.tolist()}")
        self._rig = rig

    @property
    def cameras(self) -> list[str]:
        """The C camera names."""
        return [s.name for s in self._sources]

    @property
    def num_frames(self) -> int:
        """T, the number of frames every camera has."""
        return self._num_frames

    @property
    def fps(self) -> float:
        """Frame rate in Hz."""
        return self._fps

    @property
    def times(self) -> torch.Tensor:
        """(T,) float64 time of every frame in seconds, ``i / fps``."""
        return torch.arange(self._num_frames, dtype=torch.float64) / self._fps

    @property
    def sizes(self) -> torch.Tensor:
        """(C, 2) long image sizes as (width, height), the valid area of each padded frame."""
        return torch.tensor([s.size for s in self._sources], dtype=torch.long)

    @property
    def frame_shape(self) -> tuple[int, int]:
        """(Hmax, Wmax): the padded frame size."""
        return (max(s.size[1] for s in self._sources), max(s.size[0] for s in self._sources))

    @property
    def media_kind(self) -> str:
        """``"video"`` or ``"images"``."""
        return self._sources[0].kind

    @property
    def media_paths(self) -> list[Path]:
        """One video file or image folder per camera."""
        return [s.path for s in self._sources]

    @property
    def warnings(self) -> list[str]:
        """Non-fatal findings of :meth:`open`: the calibration reader's, trimmed frames, an assumed
        frame rate, and :func:`~torchmocap.calibration.match_media`'s size reconciliation."""
        return list(self._warnings)

    def __len__(self) -> int:
        return self._num_frames

    def __getitem__(self, i: int) -> torch.Tensor:
        """Frame ``i`` of every camera, (C, 3, Hmax, Wmax) uint8 RGB."""
        return self.read_frames([i])[0]

    # ------------------------------------------------------------------ frames
    def _indices(self, indices: int | Iterable[int] | torch.Tensor) -> list[int]:
        if isinstance(indices, torch.Tensor):
            idx = [int(i) for i in indices.reshape(-1).tolist()]
        elif isinstance(indices, (int, np.integer)):
            idx = [int(indices)]
        else:
            idx = [int(i) for i in indices]
        T = self._num_frames
        bad = [i for i in idx if not 0 <= i < T]
        if bad:
            raise IndexError(
                f"{self.folder}: frame indices {bad[:5]} out of range; the capture has {T} frames (0..{T - 1})"
            )
        return idx

    def _map(self, fn, items: Sequence) -> None:
        """Run ``fn`` over ``items`` (cameras) on the worker threads; re-raise the first error."""
        if self._num_workers <= 1 or len(items) <= 1:
            for it in items:
                fn(it)
            return
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=self._num_workers, thread_name_prefix="capture")
        for fut in [self._pool.submit(fn, it) for it in items]:
            fut.result()

    def read_frames(self, indices: int | Iterable[int] | torch.Tensor) -> torch.Tensor:
        """Decode frames of every camera.

        Each camera reads its frames in increasing order (sequential decoding, a seek only on a
        backward or long forward jump); cameras decode in parallel threads.

        Args:
            indices: B frame indices in ``[0, T)`` (int, sequence or (B,) tensor), any order,
                repeats allowed.

        Returns:
            (B, C, 3, Hmax, Wmax) uint8 RGB. Camera ``c`` fills ``[:, c, :, :h_c, :w_c]`` with
            ``(w_c, h_c) = sizes[c]``; the rest is zero padding.

        Raises:
            IndexError: an index outside ``[0, T)``.
            CaptureError: a frame that cannot be decoded, naming the camera, file and frame.
        """
        idx = self._indices(indices)
        B, C = len(idx), len(self._sources)
        H, W = self.frame_shape
        out = np.zeros((B, C, 3, H, W), dtype=np.uint8)
        slots: dict[int, list[int]] = {}
        for b, i in enumerate(idx):
            slots.setdefault(i, []).append(b)
        order = sorted(slots)

        def work(c: int) -> None:
            src = self._sources[c]
            w, h = src.size
            for i in order:
                img = src.read(i).transpose(2, 0, 1)
                for b in slots[i]:
                    out[b, c, :, :h, :w] = img

        with self._lock:
            self._map(work, range(C))
        return torch.from_numpy(out)

    def iter_batches(
        self, batch_size: int, start: int = 0, stop: int | None = None, prefetch: bool = True
    ) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """Stream consecutive frames in batches, in order.

        Args:
            batch_size: frames per batch B (the last batch may be shorter).
            start: first frame.
            stop: one past the last frame; default T.
            prefetch: decode the next batch in a background thread while the caller works on
                the current one (two batches in memory at most).

        Yields:
            ``(frame_indices, frames)``: (B,) long indices and (B, C, 3, Hmax, Wmax) uint8 RGB
            as from :meth:`read_frames`.
        """
        T = self._num_frames
        stop = T if stop is None else int(stop)
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not (0 <= int(start) <= stop <= T):
            raise IndexError(f"{self.folder}: need 0 <= start <= stop <= {T}, got start={start}, stop={stop}")
        chunks = [list(range(s, min(s + int(batch_size), stop))) for s in range(int(start), stop, int(batch_size))]
        if not prefetch or len(chunks) <= 1:
            for ch in chunks:
                yield torch.tensor(ch, dtype=torch.long), self.read_frames(ch)
            return
        runner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="capture-prefetch")
        pending = runner.submit(self.read_frames, chunks[0])
        try:
            for k, ch in enumerate(chunks):
                frames = pending.result()
                pending = runner.submit(self.read_frames, chunks[k + 1]) if k + 1 < len(chunks) else None
                yield torch.tensor(ch, dtype=torch.long), frames
        finally:
            if pending is not None:
                pending.cancel()
                try:
                    pending.result()
                except BaseException:  # noqa: BLE001 - the caller stopped; a prefetch error is moot
                    pass
            runner.shutdown(wait=True)

    # ------------------------------------------------------------------ plates and masks
    @property
    def has_background(self) -> bool:
        """Whether ``background/`` holds a plate for at least one camera."""
        return any(_plate_path(self.folder, n) is not None for n in self.cameras)

    def background(self) -> torch.Tensor | None:
        """The empty-scene plates, (C, 3, Hmax, Wmax) uint8 RGB padded like frames, or None.

        Returns None when ``background/`` has no plate at all.

        Raises:
            CaptureError: plates for only some cameras (names the others), an unreadable plate,
                or a plate whose size differs from its camera's frames.
        """
        if self._background is not None:
            return self._background.clone()
        paths = [_plate_path(self.folder, n) for n in self.cameras]
        if all(p is None for p in paths):
            return None
        missing = [n for n, p in zip(self.cameras, paths) if p is None]
        if missing:
            raise CaptureError(
                f"{self.folder / 'background'}: no plate for cameras {missing} "
                f"(expected background/<camera>.png or .jpg for every camera)"
            )
        H, W = self.frame_shape
        out = torch.zeros(len(paths), 3, H, W, dtype=torch.uint8)
        for c, (src, p) in enumerate(zip(self._sources, paths)):
            img = read_image_rgb(p)
            if img is None:
                raise CaptureError(f"camera {src.name!r}: {p}: the background plate cannot be decoded")
            w, h = src.size
            if (img.shape[1], img.shape[0]) != (w, h):
                raise CaptureError(
                    f"camera {src.name!r}: {p}: background plate is {img.shape[1]}x{img.shape[0]}, "
                    f"expected {w}x{h} like the camera's frames"
                )
            out[c, :, :h, :w] = torch.from_numpy(img).permute(2, 0, 1)
        self._background = out
        return out.clone()

    @property
    def has_masks(self) -> bool:
        """Whether ``silhouettes/`` has a mask folder for every camera."""
        return (self.folder / "silhouettes").is_dir() and not self._mask_missing

    def _masks(self) -> list[dict[int, Path]]:
        if self._mask_index is None:
            if not self.has_masks:
                raise CaptureError(
                    f"{self.folder / 'silhouettes'}: no precomputed masks for cameras "
                    f"{self._mask_missing or self.cameras} (expected silhouettes/<camera>/<frame>.png)"
                )
            root = self.folder / "silhouettes"
            self._mask_index = [
                _numbered(_media_files(root / n, IMAGE_EXTENSIONS), f"camera {n!r}: {root / n}")
                for n in self.cameras
            ]
        return self._mask_index

    def read_masks(self, indices: int | Iterable[int] | torch.Tensor) -> torch.Tensor:
        """Read precomputed masks from ``silhouettes/`` (non-zero pixel = person).

        Args:
            indices: B frame indices in ``[0, T)``.

        Returns:
            (B, C, Hmax, Wmax) bool, padded with False like :meth:`read_frames`.

        Raises:
            CaptureError: no masks, a missing mask file (names the camera and the frame), an
                unreadable mask or one whose size differs from the camera's (names the file).
        """
        idx = self._indices(indices)
        index = self._masks()
        B, C = len(idx), len(self._sources)
        H, W = self.frame_shape
        out = np.zeros((B, C, H, W), dtype=bool)

        def work(c: int) -> None:
            src = self._sources[c]
            w, h = src.size
            for b, i in enumerate(idx):
                n = src.frame_number(i)
                p = index[c].get(n)
                if p is None:
                    raise CaptureError(
                        f"camera {src.name!r}: no mask for frame {i} (expected "
                        f"{self.folder / 'silhouettes' / src.name}/{n:06d}.png or any name numbered {n})"
                    )
                m = read_mask(p)
                if m is None:
                    raise CaptureError(f"camera {src.name!r}: {p}: the mask of frame {i} cannot be decoded")
                if (m.shape[1], m.shape[0]) != (w, h):
                    raise CaptureError(
                        f"camera {src.name!r}: {p}: mask is {m.shape[1]}x{m.shape[0]}, expected "
                        f"{w}x{h} like the camera's frames"
                    )
                out[b, c, :h, :w] = m

        self._map(work, range(C))
        return torch.from_numpy(out)

    # ------------------------------------------------------------------ housekeeping
    def close(self) -> None:
        """Release the decoders and worker threads (they reopen on the next read)."""
        with self._lock:
            for s in self._sources:
                s.close()
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None

    def __enter__(self) -> "Capture":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_pool"] = None
        state["_lock"] = None
        state["_pool_lock"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()
        self._pool_lock = threading.Lock()

    def __repr__(self) -> str:
        cams = ", ".join(f"{s.name} {s.size[0]}x{s.size[1]}" for s in self._sources)
        T = self._num_frames
        extras = []
        if self.has_background:
            extras.append("background")
        if self.has_masks:
            extras.append("masks")
        return (
            f"Capture({str(self.folder)!r}, {len(self._sources)} cameras from {self.media_kind} [{cams}], "
            f"{T} frames at {self._fps:g} fps ({T / self._fps:.2f} s)"
            + (f", {' + '.join(extras)}" if extras else "")
            + f", {len(self._warnings)} warnings)"
        )


# ---------------------------------------------------------------------------------- helpers
def _list_media(folder: Path) -> dict[str, Path]:
    """Camera name -> video file or image folder, in natural order of the names."""
    videos = _media_files(folder / "videos", VIDEO_EXTENSIONS)
    image_dirs = []
    if (folder / "images").is_dir():
        image_dirs = sorted(
            (p for p in (folder / "images").iterdir()
             if p.is_dir() and not p.name.startswith(".") and _media_files(p, IMAGE_EXTENSIONS)),
            key=lambda p: natural_key(p.name),
        )
    if videos and image_dirs:
        raise CaptureError(
            f"{folder}: holds both videos/ ({len(videos)} videos) and images/ ({len(image_dirs)} "
            "camera folders); keep one of them"
        )
    if not videos and not image_dirs:
        raise CaptureError(
            f"{folder}: no media; expected videos/<camera>{{{','.join(VIDEO_EXTENSIONS[:4])},...}} "
            "or images/<camera>/<frame>.png|jpg"
        )
    media: dict[str, Path] = {}
    for p in videos or image_dirs:
        name = p.stem if p.is_file() else p.name
        if name in media:
            raise CaptureError(f"{folder}: camera {name!r} has two videos, {media[name].name} and {p.name}")
        media[name] = p
    return media


def _open_sources(media: dict[str, Path], verify: bool, num_workers: int | None) -> tuple[list, list[str]]:
    """Open (and verify) every camera's media, cameras in parallel threads.

    Raises the first camera's error (in camera order) after closing whatever was opened.
    """
    def one(item: tuple[str, Path]):
        name, path = item
        src = _VideoSource(name, path) if path.is_file() else _ImageSource(name, path)
        try:
            warns = src.verify() if verify else []
        except BaseException:
            src.close()
            raise
        return src, warns

    items = list(media.items())
    workers = num_workers or max(1, min(len(items), os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="capture-open") as pool:
        futures = [pool.submit(one, it) for it in items]
    results, error = [], None
    for fut in futures:
        try:
            results.append(fut.result())
        except BaseException as e:  # noqa: BLE001 - re-raised below, after closing the others
            error = error or e
    if error is not None:
        for src, _ in results:
            src.close()
        raise error
    return [r[0] for r in results], [w for r in results for w in r[1]]


def _plate_path(folder: Path, name: str) -> Path | None:
    for p in _media_files(folder / "background", IMAGE_EXTENSIONS):
        if p.stem == name:
            return p
    return None


def _resolve_fps(folder: Path, fps: float | None, sources: list) -> tuple[float, list[str]]:
    """Frame rate from the argument, ``capture.json``, the videos or the default; plus warnings."""
    warnings: list[str] = []
    video_fps = {s.name: s.fps for s in sources if s.fps is not None}
    where = "fps="
    if fps is None and (folder / "capture.json").is_file():
        path = folder / "capture.json"
        try:
            meta = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise CaptureError(f"{path}: not valid JSON ({e})") from None
        if isinstance(meta, dict) and "fps" in meta:
            fps, where = meta["fps"], f"{path}: fps"
    if fps is not None:
        try:
            value = float(fps)
        except (TypeError, ValueError):
            raise CaptureError(f"{where} must be a positive number, got {fps!r}") from None
        if not (math.isfinite(value) and value > 0):
            raise CaptureError(f"{where} must be a positive number, got {fps!r}")
        off = {n: f for n, f in video_fps.items() if abs(f - value) > FPS_TOLERANCE * value}
        if off:
            warnings.append(f"{folder}: using {value:g} fps ({where}) although the videos report {off}")
        return value, warnings
    if video_fps:
        values = np.array(list(video_fps.values()))
        ref = float(np.median(values))
        if (np.abs(values - ref) > FPS_TOLERANCE * ref).any():
            raise CaptureError(
                f"{folder}: the videos' frame rates disagree ({video_fps}); frames cannot be matched "
                "by index. Pass fps= to force one rate"
            )
        if len(video_fps) < len(sources):
            missing = [s.name for s in sources if s.name not in video_fps]
            warnings.append(f"{folder}: cameras {missing} report no frame rate; using {ref:g} fps")
        return ref, warnings
    warnings.append(
        f"{folder}: no frame rate given (fps= or capture.json {{\"fps\": ...}}); assuming {DEFAULT_IMAGE_FPS:g} fps"
    )
    return DEFAULT_IMAGE_FPS, warnings


__all__ = [
    "Capture",
    "CaptureError",
    "DEFAULT_IMAGE_FPS",
    "IMAGE_EXTENSIONS",
    "VIDEO_EXTENSIONS",
    "frame_number",
    "natural_key",
    "read_image_rgb",
    "read_mask",
]
