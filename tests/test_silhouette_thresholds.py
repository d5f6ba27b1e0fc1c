"""scripts/silhouette_thresholds.py: only tuning cells, and its IoU / missed / extra fractions."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from torchmocap.synthetic import motions, synth
from torchmocap.cameras import ring_rig
from torchmocap.capture import Capture
from torchmocap.silhouettes import SilhouetteParams, subtract_background

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "silhouette_thresholds.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("silhouette_thresholds", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


def test_renders_only_tuning_cells(script):
    B = script.B
    cells = script.tuning_cells(12, 8, tuple(B.NOISES))
    assert len(cells) == len(B.TUNING_SUBJECTS) * len(B.TUNING_MOTIONS) * len(B.NOISES)
    assert {c.subject for c in cells} == set(B.TUNING_SUBJECTS)
    assert {c.motion for c in cells} == set(B.TUNING_MOTIONS)
    assert not {c.subject for c in cells} & set(B.HELDOUT_SUBJECTS)
    assert not {c.motion for c in cells} & set(B.HELDOUT_MOTIONS)


def test_measure_against_numpy(script, tmp_path):
    out = synth.synthesize(tmp_path / "cap", synth.mannequin(sections=12), motions.squat(2, 30.0),
                           ring_rig(2, size=(160, 120)), seed=3)
    cap = Capture.open(out)
    exact = cap.read_masks([0, 1]).numpy()
    for p in (SilhouetteParams(), SilhouetteParams(intensity_threshold=0.9, color_threshold=0.9,
                                                   shadow_color_threshold=0.0)):
        got = script.measure(out, p)  # (frames * cameras, 3)
        sil = subtract_background(cap.read_frames([0, 1]), cap.background(), p).numpy()
        e, s = exact.reshape(-1, *exact.shape[-2:]), sil.reshape(-1, *sil.shape[-2:])
        area = e.sum((1, 2))
        ref = np.stack([(e & s).sum((1, 2)) / (e | s).sum((1, 2)),
                        (e & ~s).sum((1, 2)) / area, (s & ~e).sum((1, 2)) / area], -1)
        np.testing.assert_allclose(got, ref, rtol=1e-9)
    # the clean render is found (the default thresholds), and near-blind thresholds miss it
    assert script.measure(out, SilhouetteParams())[:, 0].min() > 0.9
    assert got[:, 1].min() > 0.5
