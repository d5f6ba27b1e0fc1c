"""CaptureFrames: a Dataset over capture folders for learning pipelines."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from torchmocap.config import load_config
from torchmocap.dataset import CaptureFrames, collate_frames
from torchmocap.pipeline import Pipeline
from torchmocap.utils import torch_threads


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from torchmocap.body import load_repository
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import synthesize

    out = tmp_path_factory.mktemp("ds") / "capture"
    with torch_threads(1):
        synthesize(out, load_repository().model(10).double(), get_motion("gait", 4, 30), ring_rig(4, size=(160, 120)),
                   write_masks=True)
    return out


def test_items_match_the_pipeline_and_the_truth(capture):
    cfg = load_config(None, ["hull.voxel_size=0.03", "silhouettes.method=masks"])
    with torch_threads(1):
        ds = CaptureFrames([capture], cfg)
        assert len(ds) == 4
        item = ds[2]
        # the same hull points as the pipeline's own hull stage
        h = Pipeline(cfg, progress=False).hulls(Pipeline(cfg).open_capture(capture))
    n = int(h.lengths[2])
    torch.testing.assert_close(item["points"], h.points[2, :n])
    torch.testing.assert_close(item["volume"], h.volume[2])
    assert item["masks"].shape == (4, 120, 160) and item["masks"].dtype == torch.bool
    with np.load(capture / "truth" / "segment_poses.npz") as z:
        np.testing.assert_allclose(item["poses"].double().numpy(), z["poses"][2], atol=1e-6)
    # batches pad the point clouds and keep their lengths
    with torch_threads(1):
        batch = next(iter(DataLoader(ds, batch_size=3, collate_fn=collate_frames)))
    assert batch["points"].shape[0] == 3 and batch["poses"].shape == (3, 15, 4, 4)
    assert int(batch["lengths"][2]) == n and torch.equal(batch["points"][2, :n], item["points"])
    assert (batch["points"][0, int(batch["lengths"][0]):] == 0).all()
