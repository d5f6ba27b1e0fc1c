"""``silhouettes.colour_model`` through the pipeline: a shirt the colour of the wall.

A repository body whose shirt (trunk and upper arms) is exactly the plates' mean wall colour, 4
cameras: plate subtraction loses most of the shirt; with the colour model the pipeline's masks
match the exact rendered masks (``truth/masks``) again.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from torchmocap.config import load_config
from torchmocap.pipeline import Pipeline
from torchmocap.silhouettes import mask_iou
from torchmocap.utils import torch_threads

T, SIZE = 2, (320, 240)


@pytest.fixture(scope="module")
def camouflaged(tmp_path_factory):
    from torchmocap.body import load_repository
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.appearance import Appearance
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import subject_with_own_chain, synthesize

    out = tmp_path_factory.mktemp("camouflage") / "capture"
    subject = subject_with_own_chain(load_repository().model(0).double(), 0.01)
    with torch_threads(1):
        synthesize(out, subject, get_motion("gait", T, 30), ring_rig(4, size=SIZE), write_masks=False,
                   appearance=Appearance(top="wall"), write_truth_masks=True)
    return out


def _masks(capture, overrides):
    p = Pipeline(load_config(None, ["silhouettes.method=plate", *overrides]), progress=False)
    cap = p.open_capture(capture)
    with torch_threads(1):
        state = p.prepare_silhouettes(cap, np.arange(T))
        return p.silhouettes(cap, list(range(T)), state).cpu(), cap.cameras


def _truth(capture, cameras):
    return torch.stack([torch.stack([torch.from_numpy(cv2.imread(str(capture / "truth" / "masks" / c / f"{t:06d}.png"),
                                                                 cv2.IMREAD_GRAYSCALE) > 0) for c in cameras])
                        for t in range(T)])


def test_the_colour_model_recovers_a_shirt_the_colour_of_the_wall(camouflaged):
    plain, cams = _masks(camouflaged, [])
    truth = _truth(camouflaged, cams)
    refined, _ = _masks(camouflaged, ["silhouettes.colour_model=true"])
    iou_plain = mask_iou(plain, truth)
    iou_cm = mask_iou(refined, truth)
    assert float(iou_plain.min()) < 0.85, iou_plain  # the plate loses the shirt
    assert float(iou_cm.min()) >= 0.97, iou_cm
    assert float(iou_cm.mean()) > float(iou_plain.mean()) + 0.1
