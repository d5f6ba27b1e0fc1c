"""The carving volume: where each batch of frames is carved, so that the volume never cuts the subject.

One box for a whole trial, clipped to a maximum size, cut off the head of a jumping subject and the
soles of a long walk's feet. Instead (:class:`VolumeTracker`):

1. **A coarse pass** (:func:`coarse_boxes`) carves evenly spaced frames (``hull.coarse_frames``,
   and at least one every ``hull.coarse_every`` frames) at
   ``hull.coarse_voxel_size`` over the cameras' region (:func:`camera_region`) and keeps each
   frame's largest connected blob: where the subject is at those moments.
2. **Per batch**, the box is the union of the batch's frames' boxes, each interpolated linearly
   between the coarse boxes of the coarse frames around it, padded by ``hull.margin``; a batch whose
   box would exceed ``hull.max_extent`` (a fast subject) is split into shorter runs
   (:meth:`VolumeTracker.split`). The floor (z = 0) is always inside. (A box seeded by the fine
   hull of the previous batch grew with the phantom blobs that stick to a 4-camera hull.)
3. **Grow and re-carve**: a batch whose subject (the largest blob of a frame's hull, not a phantom
   blob elsewhere) touches a face of its box is carved again with that face moved out by
   ``hull.margin``, up to ``hull.max_extent`` per axis and the cameras' region. A frame still cut
   after that is reported (:attr:`CarvedBatch.cut`), and the run flags it (``hull_cut``).

With ``hull.bounds`` set the volume is the user's, fixed; a subject that touches its faces is
reported, never silently kept.

Convention: world frame Z up, metres, floor z = 0; boxes are ``(lo (3,), hi (3,))`` float lists.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from .cameras import CameraRig
from .hull import VoxelGrid, carve_dense, hull_stats

__all__ = ["camera_region", "coarse_boxes", "subject_faces", "VolumeTracker", "CarvedBatch", "FACE_NAMES"]

#: The faces of a box, in the order of :func:`subject_faces`.
FACE_NAMES = ("-x", "+x", "-y", "+y", "-z", "+z")

Box = tuple[list[float], list[float]]


def camera_region(rig: CameraRig, top: float) -> Box:
    """The region a subject can be in: the cameras' horizontal bounding box, from the floor to ``top``.

    Args:
        rig: the cameras.
        top: the region's height, metres.
    """
    c = rig.centers.detach().to("cpu", torch.float64)
    lo, hi = c.amin(0).tolist(), c.amax(0).tolist()
    return [lo[0], lo[1], 0.0], [hi[0], hi[1], float(top)]


def _largest_blob(occ: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    lab, n = ndimage.label(occ)
    if n <= 1:
        return occ
    sizes = ndimage.sum_labels(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    return lab == (1 + int(np.argmax(sizes)))


def coarse_boxes(masks: torch.Tensor, rig: CameraRig, region: Box, voxel_size: float,
                 min_views: int) -> list[Box | None]:
    """Each frame's subject box from a coarse carve over ``region``: the bounding box of the largest
    connected blob (phantom blobs, seen by only some cameras, lie elsewhere), or None (empty hull).

    Args:
        masks: (B, C, H, W) bool silhouettes.
        rig: the C cameras.
        region: the box to carve, e.g. :func:`camera_region`.
        voxel_size: the coarse voxel edge, metres.
        min_views: the cameras that must see a kept voxel.
    """
    grid = VoxelGrid.from_bounds(region[0], region[1], voxel_size)
    carved = carve_dense(masks, rig, grid, min_views=min(min_views, len(rig)))
    occ = carved.occupancy.cpu().numpy()
    out: list[Box | None] = []
    lo = np.asarray(grid.bounds_min)
    for b in range(occ.shape[0]):
        if not occ[b].any():
            out.append(None)
            continue
        blob = _largest_blob(occ[b])
        idx = np.argwhere(blob)
        out.append(((lo + idx.min(0) * voxel_size).tolist(), (lo + (idx.max(0) + 1) * voxel_size).tolist()))
    return out


def subject_faces(occupancy: torch.Tensor, pool: int = 3) -> torch.Tensor:
    """Which faces of its grid each frame's subject touches: (B, 6) bool in :data:`FACE_NAMES` order.

    A frame touches a face when a kept voxel lies on it; then its occupancy is max-pooled by
    ``pool`` and labelled, and only a face that the largest blob touches counts (a phantom blob at
    a face is not the subject).
    """
    occ = occupancy
    faces = torch.stack([occ[:, 0].flatten(1).any(1), occ[:, -1].flatten(1).any(1),
                         occ[:, :, 0].flatten(1).any(1), occ[:, :, -1].flatten(1).any(1),
                         occ[:, :, :, 0].flatten(1).any(1), occ[:, :, :, -1].flatten(1).any(1)], 1).cpu()
    for b in torch.nonzero(faces.any(1)).flatten().tolist():
        o = occ[b:b + 1].to(torch.float32).unsqueeze(1)
        small = torch.nn.functional.max_pool3d(o, pool, stride=pool, ceil_mode=True)[0, 0] > 0
        blob = torch.from_numpy(_largest_blob(small.cpu().numpy()))
        blob_faces = torch.stack([blob[0].any(), blob[-1].any(), blob[:, 0].any(), blob[:, -1].any(),
                                  blob[:, :, 0].any(), blob[:, :, -1].any()])
        faces[b] &= blob_faces
    return faces


@dataclass
class CarvedBatch:
    """One batch carved by :meth:`VolumeTracker.carve`.

    Attributes:
        carved: the carved :class:`~torchmocap.hull.VoxelGrid` (its final box).
        cut: frame (capture index) -> the faces (of :data:`FACE_NAMES`) at which the subject is still
            cut off, for the frames where growing the box did not help.
        regrown: how many times the batch was carved again in a larger box.
        faults: frame -> (camera, share of the hull it alone calls background) for frames whose
            hull kept what one camera at fault vetoed (set by the pipeline's fault check).
        consistency: (B, C) each camera's share of vetoed hull voxels, or None.
    """

    carved: VoxelGrid
    cut: dict[int, list[str]] = field(default_factory=dict)
    regrown: int = 0
    faults: dict[int, tuple[str, float]] = field(default_factory=dict)
    consistency: Optional[torch.Tensor] = None


class VolumeTracker:
    """Carving volumes that follow the subject batch by batch (see the module).

    Args:
        voxel_size: the fine voxel edge, metres.
        margin: padding around the subject's box and the growth step, metres.
        max_extent: (3,) the largest box per axis, metres.
        region: the cameras' region (:func:`camera_region`); boxes never leave it.
        coarse: capture frame -> its coarse subject box (:func:`coarse_boxes`), or None.
        fixed: a user's box (``hull.bounds``): every batch is carved in it, nothing grows.
        max_regrow: the most re-carves per batch.
    """

    def __init__(self, voxel_size: float, margin: float, max_extent: Sequence[float], region: Box,
                 coarse: dict[int, Box | None] | None = None, fixed: Box | None = None,
                 max_regrow: int = 3) -> None:
        self.voxel_size = float(voxel_size)
        self.margin = float(margin)
        self.max_extent = np.asarray(max_extent, dtype=np.float64)
        self.region = (np.asarray(region[0], np.float64), np.asarray(region[1], np.float64))
        self.coarse = {int(k): v for k, v in (coarse or {}).items() if v is not None}
        self.fixed = fixed
        self.max_regrow = int(max_regrow)
        self.union: Box | None = None
        self.batches = 0
        self.regrown = 0

    # ------------------------------------------------------------------ boxes
    def frame_box(self, frame: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The subject's box at a capture frame, interpolated linearly between the coarse boxes of
        the coarse frames around it (the nearest one outside them); None without coarse boxes."""
        if not self.coarse:
            return None
        keys = np.array(sorted(self.coarse))
        f = float(frame)
        if f <= keys[0] or f >= keys[-1]:
            k = int(keys[0] if f <= keys[0] else keys[-1])
            return np.asarray(self.coarse[k][0], np.float64), np.asarray(self.coarse[k][1], np.float64)
        j = int(np.searchsorted(keys, f))
        k0, k1 = int(keys[j - 1]), int(keys[j])
        w = (f - k0) / (k1 - k0)
        lo = (1 - w) * np.asarray(self.coarse[k0][0]) + w * np.asarray(self.coarse[k1][0])
        hi = (1 - w) * np.asarray(self.coarse[k0][1]) + w * np.asarray(self.coarse[k1][1])
        return lo, hi

    def _seed(self, frames: Sequence[int]) -> tuple[np.ndarray, np.ndarray] | None:
        boxes = [b for b in (self.frame_box(f) for f in frames) if b is not None]
        if not boxes:
            return None
        lo = np.min([b[0] for b in boxes], axis=0) - self.margin
        hi = np.max([b[1] for b in boxes], axis=0) + self.margin
        return lo, hi

    def split(self, frames: Sequence[int]) -> list[list[int]]:
        """The batch cut into runs of consecutive frames whose seed boxes fit ``max_extent`` (a fast
        subject covers more ground in one batch than one box may span)."""
        frames = [int(f) for f in frames]
        seed = None if self.fixed is not None else self._seed(frames)
        if len(frames) < 2 or seed is None or bool(((seed[1] - seed[0]) <= self.max_extent + 1e-9).all()):
            return [frames]
        h = len(frames) // 2
        return self.split(frames[:h]) + self.split(frames[h:])

    def _fit(self, lo: np.ndarray, hi: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clip a box to the region and to ``max_extent`` around ``centre``; the floor stays inside."""
        rlo, rhi = self.region
        lo = np.maximum(lo, np.minimum(rlo, centre))
        hi = np.minimum(hi, np.maximum(rhi, centre))
        over = (hi - lo) > self.max_extent
        lo = np.where(over, np.maximum(lo, centre - self.max_extent / 2), lo)
        hi = np.where(over, np.minimum(hi, centre + self.max_extent / 2), hi)
        lo[2] = min(0.0, lo[2])
        hi[2] = min(hi[2], lo[2] + self.max_extent[2])
        return lo, hi

    def _grid(self, lo: np.ndarray, hi: np.ndarray) -> VoxelGrid:
        """The grid of a box, its corners snapped outwards to the world lattice of ``voxel_size``:
        every box's voxels are the same world voxels, so a frame carves the same wherever its box
        lies."""
        v = self.voxel_size
        k0 = np.floor(np.asarray(lo) / v + 1e-9)
        k1 = np.ceil(np.asarray(hi) / v - 1e-9)
        shape = np.maximum(k1 - k0, 1).astype(int)
        return VoxelGrid(tuple(float(x) for x in k0 * v), v, tuple(int(n) for n in shape))

    def box(self, frames: Sequence[int]) -> VoxelGrid:
        """The grid a batch of capture frames is first carved in."""
        if self.fixed is not None:
            return VoxelGrid.from_bounds(self.fixed[0], self.fixed[1], self.voxel_size)
        seed = self._seed(frames)
        if seed is None:  # nothing known: the default volume around the origin, floor included
            ext = self.max_extent
            lo, hi = np.array([-ext[0] / 2, -ext[1] / 2, 0.0]), np.array([ext[0] / 2, ext[1] / 2, ext[2]])
        else:
            lo, hi = self._fit(*seed, centre=(seed[0] + seed[1]) / 2)
        return self._grid(lo, hi)

    # ------------------------------------------------------------------ carve
    def carve(self, carve: Callable[[VoxelGrid], VoxelGrid], frames: Sequence[int]) -> CarvedBatch:
        """Carve a batch (``carve(grid)`` carves its masks into ``grid``; a batch from
        :meth:`split`), growing the box while the subject touches its faces."""
        frames = [int(f) for f in frames]
        grid = self.box(frames)
        carved = carve(grid)
        regrown = 0
        faces = subject_faces(carved.occupancy)
        if self.fixed is None:
            faces[:, 4] &= torch.tensor(grid.bounds_min[2] > 0.0)  # the floor face at z <= 0 is the floor
            while bool(faces.any()) and regrown < self.max_regrow:
                lo, hi = np.array(grid.bounds_min), np.array(grid.bounds_max)
                touch = faces.any(0).numpy()
                centre = (lo + hi) / 2
                nlo = np.where(touch[0::2], lo - self.margin, lo)
                nhi = np.where(touch[1::2], hi + self.margin, hi)
                nlo, nhi = self._fit(nlo, nhi, centre)
                if np.allclose(nlo, lo) and np.allclose(nhi, hi):
                    break  # at the region's or max_extent's limit
                grid = self._grid(nlo, nhi)
                carved = carve(grid)
                regrown += 1
                faces = subject_faces(carved.occupancy)
                faces[:, 4] &= torch.tensor(grid.bounds_min[2] > 0.0)
        else:
            faces[:, 4] &= torch.tensor(grid.bounds_min[2] > 0.0)
        cut = {frames[b]: [FACE_NAMES[i] for i in range(6) if bool(faces[b, i])]
               for b in torch.nonzero(faces.any(1)).flatten().tolist()}
        st = hull_stats(carved, dtype=torch.float64)
        v = st.valid.cpu()
        if bool(v.any()):
            lo = st.bbox_min[v].amin(0).cpu().numpy()
            hi = st.bbox_max[v].amax(0).cpu().numpy()
            if self.union is None:
                self.union = (lo.tolist(), hi.tolist())
            else:
                self.union = (np.minimum(self.union[0], lo).tolist(), np.maximum(self.union[1], hi).tolist())
        self.batches += 1
        self.regrown += regrown
        return CarvedBatch(carved, cut, regrown)

    def summary(self) -> dict:
        """For ``report.json``: the union of the subject's boxes, the voxel size, batches and re-carves."""
        u = self.union
        return {"subject_bounds_min": None if u is None else [round(x, 3) for x in u[0]],
                "subject_bounds_max": None if u is None else [round(x, 3) for x in u[1]],
                "voxel_size": self.voxel_size, "batches": self.batches, "regrown": self.regrown,
                "fixed_bounds": None if self.fixed is None else [list(self.fixed[0]), list(self.fixed[1])]}
