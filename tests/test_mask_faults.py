"""One camera's mask with a hole in the torso (a shirt the colour of the wall in that view).

The strict visual hull loses the torso behind the hole in every camera; with
``hull.max_background_views: auto`` the pipeline carves 1-of-n, finds the one camera that vetoes a
large share of the hull alone, keeps the torso in those frames and names the camera in
``report.json``'s ``mask_faults``. On the intact masks it keeps exactly the strict hull.
"""
from __future__ import annotations

import shutil

import cv2
import pytest
import torch

from torchmocap.config import load_config
from torchmocap.pipeline import Pipeline
from torchmocap.quality import mask_fault_records, summarize_mask_faults
from torchmocap.synthetic.synth import read_ground_truth
from torchmocap.utils import torch_threads

T, CAMERAS, SIZE = 3, 6, (320, 240)
BASE = ["silhouettes.method=masks", "hull.voxel_size=0.02", "batch_size=3"]


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    from torchmocap.body import load_repository
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import subject_with_own_chain, synthesize

    root = tmp_path_factory.mktemp("faults")
    clean = root / "clean"
    subject = subject_with_own_chain(load_repository().model(0).double(), 0.01)
    rig = ring_rig(CAMERAS, size=SIZE)
    with torch_threads(1):
        synthesize(clean, subject, get_motion("gait", T, 30), rig, write_masks=True)
    holed = root / "holed"
    shutil.copytree(clean, holed)
    joints, _ = read_ground_truth(clean / "ground_truth.csv")
    cam = rig.names[0]
    for t in range(T):
        torso = (joints[t, 0] + 0.5 * (joints[t, 8] + joints[t, 11])) / 2  # between lumbar and hips
        uv, _ = rig.select([0]).project(torso[None].to(rig.dtype))
        u, v = (int(round(float(x))) for x in uv[0, 0])
        path = holed / "silhouettes" / cam / f"{t:06d}.png"
        m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        m[v - 10:v + 10, u - 8:u + 8] = 0
        cv2.imwrite(str(path), m)
    return clean, holed, joints, cam


def _hull_of(capture, overrides):
    cfg = load_config(None, BASE + overrides)
    p = Pipeline(cfg, progress=False)
    with torch_threads(1):
        cap = p.open_capture(capture)
        (idx, masks, batch), = list(p.carved_batches(cap))
    return batch


def _inside(carved, b, point) -> bool:
    ijk = torch.floor((point - torch.tensor(carved.bounds_min, dtype=torch.float64)) / carved.voxel_size).long()
    if bool((ijk < 0).any()) or bool((ijk >= torch.tensor(carved.shape)).any()):
        return False
    return bool(carved.occupancy[b, ijk[0], ijk[1], ijk[2]])


def test_one_camera_hole_is_overruled_and_named(captures):
    clean, holed, joints, cam = captures
    torso = [(joints[t, 0] + 0.5 * (joints[t, 8] + joints[t, 11])) / 2 for t in range(T)]
    strict = _hull_of(holed, ["hull.max_background_views=0"])
    auto = _hull_of(holed, [])
    for t in range(T):
        assert not _inside(strict.carved, t, torso[t])  # the hole carves the torso away in every camera
        assert _inside(auto.carved, t, torso[t])
    assert sorted(auto.faults) == list(range(T)) and {c for c, _ in auto.faults.values()} == {cam}
    share = auto.consistency  # (T, C)
    assert bool((share[:, 0] >= 0.06).all()) and bool((share[:, 0] >= 2 * share[:, 1:].amax(1)).all())
    records = mask_fault_records(auto.faults)
    assert [r["frame"] for r in records] == list(range(T)) and all(r["camera"] == cam for r in records)
    assert all(abs(r["share"] - float(share[r["frame"], 0])) < 1e-4 for r in records)
    assert summarize_mask_faults(records) == f"the hull overruled one camera's mask in {T} frame(s) ({cam}: {T})"


def test_intact_masks_keep_exactly_the_strict_hull(captures):
    clean, _, _, _ = captures
    strict = _hull_of(clean, ["hull.max_background_views=0"])
    auto = _hull_of(clean, [])
    assert auto.faults == {}
    assert torch.equal(auto.carved.occupancy, strict.carved.occupancy)
    assert float(auto.consistency.max()) < 0.06
