"""Carving volumes that follow the subject (torchmocap.volume), on exact masks of analytic shapes.

A "walker" is a vertical cylinder (r = 0.18 m) standing on the floor that walks 3.2 m along x and
rises from 1.6 to 2.4 m tall and back (a jump with the arms up), seen by 8 ring cameras. The old
volume, one box for the whole trial clipped to 2.5 x 2.5 x 2.2 m, cut its head and its ends of the
walk off.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from test_hull import SIZE, Cylinder, render

from torchmocap.cameras import ring_rig
from torchmocap.hull import VoxelGrid, carve_coarse_to_fine
from torchmocap.utils import torch_threads
from torchmocap.volume import VolumeTracker, camera_region, coarse_boxes, subject_faces

T = 10
X = np.linspace(-1.6, 1.6, T)
TOP = 1.6 + 0.8 * np.sin(np.pi * np.arange(T) / (T - 1))
VOXEL = 0.04


@pytest.fixture(scope="module")
def walk():
    rig = ring_rig(8, radius=5.5, height=1.8, target_height=1.1, size=SIZE, fov_deg=70.0, dtype=torch.float64)
    shapes = [Cylinder((float(X[t]), 0.1), 0.18, 0.0, float(TOP[t])) for t in range(T)]
    with torch_threads(1):
        masks = render(rig, shapes)
    return rig, shapes, masks


def _axis_inside(carved: VoxelGrid, b: int, shape: Cylinder) -> float:
    """The fraction of points on the cylinder's axis (2 cm above the floor to 2 cm below its top)
    that fall in kept voxels of frame b."""
    z = torch.arange(0.02, shape.z1 - 0.02, 0.01, dtype=torch.float64)
    p = torch.stack([torch.full_like(z, float(shape.cxy[0])), torch.full_like(z, float(shape.cxy[1])), z], -1)
    ijk = torch.floor((p - torch.tensor(carved.bounds_min, dtype=torch.float64)) / carved.voxel_size).long()
    dims = torch.tensor(carved.shape)
    ok = ((ijk >= 0) & (ijk < dims)).all(-1)
    inside = torch.zeros(len(z), dtype=torch.bool)
    i = ijk[ok]
    inside[ok] = carved.occupancy[b, i[:, 0], i[:, 1], i[:, 2]]
    return float(inside.double().mean())


def _carve_all(tracker, rig, masks, batch=3):
    out = []
    for s in range(0, T, batch):
        for idx in tracker.split(list(range(s, min(T, s + batch)))):
            res = tracker.carve(lambda g: carve_coarse_to_fine(masks[idx], rig, g, min_views=2), idx)
            out.append((idx, res))
    return out


def test_a_long_walk_and_a_jump_are_never_cut(walk):
    rig, shapes, masks = walk
    region = camera_region(rig, 3.0)
    pick = [0, T - 1]  # the coarse pass sees only the first and last frames
    boxes = coarse_boxes(masks[pick], rig, region, 0.1, 6)
    assert all(b is not None for b in boxes)
    tracker = VolumeTracker(VOXEL, 0.25, [3.0, 3.0, 3.0], region, coarse=dict(zip(pick, boxes)))
    grew = 0
    for idx, res in _carve_all(tracker, rig, masks):
        assert res.cut == {}, (idx, res.cut)
        assert res.carved.bounds_min[2] <= 0.0  # the floor is inside
        grew += res.regrown
        for b, t in enumerate(idx):
            assert _axis_inside(res.carved, b, shapes[t]) == 1.0, t
            assert not bool(subject_faces(res.carved.occupancy[b:b + 1])[0, [0, 1, 2, 3, 5]].any())  # -z: the floor
    assert grew >= 1  # the subject outgrew a seed box (interpolated between frames 0 and 9, it rises 0.8 m)
    s = tracker.summary()
    assert s["subject_bounds_min"][0] < X[0] - 0.1 and s["subject_bounds_max"][0] > X[-1] + 0.1
    assert s["subject_bounds_max"][2] >= TOP[-1] - VOXEL


def test_a_fixed_volume_that_cuts_the_subject_is_reported(walk):
    rig, shapes, masks = walk
    fixed = ([-1.25, -1.25, 0.0], [1.25, 1.25, 2.2])  # the old default volume
    tracker = VolumeTracker(VOXEL, 0.25, [3.0, 3.0, 3.0], camera_region(rig, 3.0), fixed=fixed)
    cut, empty = {}, set()
    for idx, res in _carve_all(tracker, rig, masks):
        cut.update(res.cut)
        empty |= {t for b, t in enumerate(idx) if not bool(res.carved.valid[b])}
        assert res.regrown == 0 and res.carved.bounds_max[2] == pytest.approx(2.2)
    # the walk's ends leave the box (those hulls are empty: not tracked), the frames that straddle
    # its x faces or rise above its top are cut
    assert empty == {t for t in range(T) if abs(X[t]) - 0.18 > 1.25}
    expect = {t for t in range(T) if t not in empty and (abs(X[t]) + 0.18 > 1.25 or TOP[t] > 2.2)}
    assert set(cut) == expect and len(expect) >= 3
    assert cut[1] == ["-x"] and cut[T - 2] == ["+x"] and cut[T // 2] == ["+z"]


def test_a_batch_that_covers_too_much_ground_is_split(walk):
    """All 10 frames in one batch span 3.2 m + margins: more than a 3 m box; the batch is cut into
    runs of consecutive frames whose boxes fit, and none of them is cut."""
    rig, shapes, masks = walk
    region = camera_region(rig, 3.0)
    pick = list(range(0, T, 3))
    boxes = coarse_boxes(masks[pick], rig, region, 0.1, 6)
    tracker = VolumeTracker(VOXEL, 0.25, [3.0, 3.0, 3.0], region, coarse=dict(zip(pick, boxes)))
    runs = tracker.split(list(range(T)))
    assert len(runs) >= 2 and sum(runs, []) == list(range(T))
    for idx in runs:
        g = tracker.box(idx)
        assert (np.array(g.bounds_max) - np.array(g.bounds_min) <= 3.0 + VOXEL).all()
        res = tracker.carve(lambda g: carve_coarse_to_fine(masks[idx], rig, g, min_views=2), idx)
        assert res.cut == {}
        for b, t in enumerate(idx):
            assert _axis_inside(res.carved, b, shapes[t]) == 1.0, t


def test_the_floor_is_inside_every_box_and_phantoms_do_not_grow_it(walk):
    rig, shapes, masks = walk
    region = camera_region(rig, 3.0)
    # a coarse pass that lost the feet: its box starts 0.5 m above the floor
    lifted = {0: ([X[0] - 0.2, -0.1, 0.5], [X[0] + 0.2, 0.3, 1.6])}
    tracker = VolumeTracker(VOXEL, 0.25, [3.0, 3.0, 3.0], region, coarse=lifted)
    g = tracker.box([0, 1])
    assert g.bounds_min[2] <= 0.0
    # a phantom blob on a face of the grid does not count as the subject touching it
    occ = torch.zeros(1, 40, 40, 40, dtype=torch.bool)
    occ[0, 10:30, 10:30, 5:35] = True  # the subject, inside
    occ[0, 0:2, 0:2, 0:2] = True  # a small phantom blob at a corner
    assert not bool(subject_faces(occ).any())
    occ[0, 10:30, 10:30, 35:] = True  # the subject reaching the top
    assert subject_faces(occ)[0].tolist() == [False, False, False, False, False, True]
