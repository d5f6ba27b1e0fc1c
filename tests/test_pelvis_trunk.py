"""Pelvis and trunk angles against analytic rotations, with the signs the report prints."""
from __future__ import annotations

import math

import numpy as np
import torch

from torchmocap.kinematics import pelvis_trunk_angles


def _r(axis: str, deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    m = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]], "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
         "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]
    return torch.tensor(m, dtype=torch.float64)


def test_known_pelvis_and_trunk_rotations():
    heading = _r("z", 30.0)
    pel = torch.stack([heading @ _r("y", 10.0) @ _r("x", 5.0) @ _r("z", -7.0),
                       heading @ _r("y", -4.0) @ _r("x", -3.0) @ _r("z", 12.0)])
    tru = pel @ torch.stack([_r("y", 12.0) @ _r("x", -4.0) @ _r("z", 6.0), torch.eye(3, dtype=torch.float64)])
    a = pelvis_trunk_angles(pel, tru, heading=math.radians(30.0))
    np.testing.assert_allclose(a["pelvis"].numpy(), [[10, 5, -7], [-4, -3, 12]], atol=1e-9)
    np.testing.assert_allclose(a["trunk"].numpy(), [[12, -4, 6], [0, 0, 0]], atol=1e-9)
    # without a heading: the mean of the pelvis's horizontal anterior axis. A pelvis that swings
    # +-10 deg about 30 deg (as in a walk) has its rotation read +-10 about that mean
    swing = torch.stack([heading @ _r("z", 10.0), heading @ _r("z", -10.0)])
    np.testing.assert_allclose(pelvis_trunk_angles(swing, swing)["pelvis"].numpy(), [[0, 0, 10], [0, 0, -10]],
                               atol=1e-9)


def test_the_signs_mean_what_the_report_says():
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    fwd, left = torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0, 1.0, 0], dtype=torch.float64)
    tilt = _r("y", 10.0)  # + tilt: the proximal axis leans forwards
    assert float((tilt @ up) @ fwd) > 0 and pelvis_trunk_angles(tilt[None], tilt[None], 0.0)["pelvis"][0, 0] > 9.9
    obl = _r("x", 5.0)  # + obliquity: the proximal axis leans to the right, so the left side is up
    assert float((obl @ up) @ left) < 0 and float((obl @ left) @ up) > 0
    assert pelvis_trunk_angles(obl[None], obl[None], 0.0)["pelvis"][0, 1] > 4.9
    rot = _r("z", 8.0)  # + rotation: facing left of the progression
    assert float((rot @ fwd) @ left) > 0 and pelvis_trunk_angles(rot[None], rot[None], 0.0)["pelvis"][0, 2] > 7.9
    gap = torch.full((1, 3, 3), float("nan"), dtype=torch.float64)
    a = pelvis_trunk_angles(torch.cat([tilt[None], gap]), torch.cat([tilt[None], gap]))
    assert torch.isnan(a["pelvis"][1]).all() and torch.isfinite(a["pelvis"][0]).all()
