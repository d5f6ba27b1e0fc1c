"""A ``torch.utils.data.Dataset`` over capture folders, for training other models.

Each item is one frame of one capture: its silhouettes, its hull surface points and, when the
capture has been tracked (a run folder) or synthesised (``truth/segment_poses.npz``), the segment
poses. Hulls are carved on demand with the same code and config as :class:`~torchmocap.pipeline.Pipeline`
(so a worker process needs no global state); point clouds vary in size, so use
:func:`collate_frames` to pad them PyTorch3D-style.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from .config import RunConfig, load_config
from .errors import TorchmocapError


class CaptureFrames(Dataset):
    """Frames of one or more capture folders.

    Args:
        captures: capture folders.
        config: the pipeline config (silhouette method, voxel size, bounds...).
        runs: optional run folders, one per capture (None entries allowed), whose
            ``segment_poses.npz`` gives the poses; otherwise ``truth/segment_poses.npz`` of a
            synthetic capture is used when present.

    Items are dicts: ``capture`` (index), ``frame`` (int), ``masks`` (C, H, W) bool,
    ``points`` (N, 3), ``normals`` (N, 3), ``volume`` (), ``poses`` (S, 4, 4) or absent.
    """

    def __init__(self, captures: Sequence[str | Path], config: RunConfig | None = None,
                 runs: Sequence[str | Path | None] | None = None) -> None:
        from .pipeline import Pipeline

        self.config = config or load_config()
        self.pipeline = Pipeline(self.config, progress=False)
        self.captures = [Path(c) for c in captures]
        runs = list(runs) if runs is not None else [None] * len(self.captures)
        if len(runs) != len(self.captures):
            raise TorchmocapError(f"CaptureFrames: {len(runs)} run folders for {len(self.captures)} captures")
        self._caps = [self.pipeline.open_capture(c) for c in self.captures]
        self._state, self._grids, self._poses = [], [], []
        self.index: list[tuple[int, int]] = []
        for k, (cap, run) in enumerate(zip(self._caps, runs)):
            frames = self.pipeline.frame_indices(cap)
            state = self.pipeline.prepare_silhouettes(cap, frames)
            volume, _ = self.pipeline.volume(cap, state, frames)
            self._state.append(state)
            self._grids.append(volume)
            self._poses.append(self._load_poses(self.captures[k], run))
            self.index += [(k, int(f)) for f in frames]

    @staticmethod
    def _load_poses(capture: Path, run: str | Path | None) -> dict[int, np.ndarray] | None:
        path = Path(run) / "segment_poses.npz" if run is not None else Path(capture) / "truth" / "segment_poses.npz"
        if not path.is_file():
            return None
        with np.load(path) as z:
            poses = z["poses"]
            frames = z["frames"] if "frames" in z.files else np.arange(len(poses))
            valid = z["valid"] if "valid" in z.files else np.ones(len(poses), bool)
        return {int(f): poses[i] for i, f in enumerate(frames) if valid[i]}

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, Any]:
        from .hull import hull_stats, surface_points

        k, f = self.index[i]
        cap = self._caps[k]
        masks = self.pipeline.silhouettes(cap, [f], self._state[k])
        carved = self.pipeline.carve_batch(self._grids[k], cap, masks, [f]).carved
        sp = surface_points(carved, max_points=self.config.hull.max_surface_points, dtype=self.pipeline.dtype)
        n = int(sp.lengths[0])
        item = {"capture": k, "frame": f, "masks": masks[0], "points": sp.points[0, :n],
                "normals": sp.normals[0, :n], "volume": hull_stats(carved).volume[0]}
        poses = self._poses[k]
        if poses is not None and f in poses:
            item["poses"] = torch.as_tensor(poses[f], dtype=self.pipeline.dtype)
        return item


def collate_frames(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batch items of :class:`CaptureFrames`: points/normals padded to (B, N, 3) with ``lengths``."""
    B = len(items)
    lengths = torch.tensor([it["points"].shape[0] for it in items])
    N = int(lengths.max()) if B else 0
    pts = torch.zeros(B, N, 3, dtype=items[0]["points"].dtype)
    nrm = torch.zeros_like(pts)
    for b, it in enumerate(items):
        pts[b, : lengths[b]] = it["points"]
        nrm[b, : lengths[b]] = it["normals"]
    out = {"capture": torch.tensor([it["capture"] for it in items]), "frame": torch.tensor([it["frame"] for it in items]),
           "points": pts, "normals": nrm, "lengths": lengths, "volume": torch.stack([it["volume"] for it in items])}
    if all(it["masks"].shape == items[0]["masks"].shape for it in items):
        out["masks"] = torch.stack([it["masks"] for it in items])
    if all("poses" in it for it in items):
        out["poses"] = torch.stack([it["poses"] for it in items])
    return out
