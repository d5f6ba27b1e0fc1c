"""The shape fit (torchmocap.body.shape_fit): a body generated from known shape coefficients,
posed and rendered into 8 cameras, is recovered from its silhouettes' contour rays alone (no hull):
coefficients, stature, volume and joints. What the lab knows (stature, mass) constrains it."""
from __future__ import annotations

import pytest
import torch

from torchmocap.body.shape_fit import BODY_DENSITY, FitData, ShapeFitConfig, shape_steps
from torchmocap.body.shape_space import load_shape_space
from torchmocap.cameras import ring_rig
from torchmocap.contours import contour_rays
from torchmocap.render import render_masks
from torchmocap.synthetic.motions import get_motion
from torchmocap.synthetic.synth import pose_sequence

K = 20


@pytest.fixture(scope="module")
def space():
    return load_shape_space()


@pytest.fixture(scope="module")
def scene(space):
    """The true body (coefficients drawn from N(0, 1)), 3 posed frames of a walk, and each frame's
    contour rays from exact masks rendered at 320x240 by 8 cameras."""
    g = torch.Generator().manual_seed(11)
    beta = torch.randn(K, generator=g, dtype=torch.float64)
    body = space.model(beta, 1.0, dtype=torch.float64)
    poses, _ = pose_sequence(body, get_motion("gait", 12, 30.0))
    poses = poses[[0, 4, 8]]
    rig = ring_rig(8, size=(320, 240), radius=3.5)
    data = []
    for P in poses:
        masks = render_masks(body.pose_lbs(P).float(), body.faces, rig.to(dtype=torch.float32))
        rays = contour_rays(masks[None], rig.to(dtype=torch.float64), max_per_camera=150)
        ok = rays.valid[0]
        data.append(FitData(torch.zeros(0, 3, dtype=torch.float64), torch.zeros(0, 3, dtype=torch.float64),
                            rays.origins[0][ok], rays.dirs[0][ok], rays.outward[0][ok], rays.camera[0][ok]))
    return beta, body, poses, data


def _fit(space, scene, steps=8, **kw):
    beta_true, _, poses, data = scene
    terms = ShapeFitConfig(components=K, w_hull=0.0, w_hull_back=0.0, **{"shift_sd": 0.0, **kw.pop("terms", {})})
    beta, alpha = torch.zeros(K, dtype=torch.float64), 0.0  # the population mean
    beta, alpha, _, infos = shape_steps(space, beta, alpha, poses, data, terms, space.prior(None, K), steps, **kw)
    return beta, alpha, infos[-1]


@pytest.mark.parametrize("shift_sd", [0.0, 0.02])
def test_recovered_from_silhouettes(space, scene, shift_sd):
    """With the true poses held (shift_sd 0) and with the segments free to shift as in the
    pipeline (the default 2 cm; the extra freedom costs a little here, where the poses are exact)."""
    beta_true, body, _, _ = scene
    start = space.measures(torch.zeros(K, dtype=torch.float64))
    truth = space.measures(beta_true)
    beta, alpha, info = _fit(space, scene, terms={"shift_sd": shift_sd})
    got = space.measures(beta, 1 + alpha)
    # the start is far from the truth, the fit is close
    assert abs(start["stature"] - truth["stature"]) > 0.02
    assert got["stature"] == pytest.approx(truth["stature"], abs=0.01)
    assert got["volume"] == pytest.approx(truth["volume"], rel=0.03)
    # the hip joints sit deep inside: with the segments free to shift, the rays leave them 11 mm
    # wider (measured; 8 mm with the poses held)
    assert got["hip_width"] == pytest.approx(truth["hip_width"], abs=0.01 if shift_sd == 0 else 0.015)
    joints = space.joints(beta, 1 + alpha)
    err0 = (space.joints(torch.zeros(K, dtype=torch.float64)) - body.joints).norm(dim=-1)
    err = (joints - body.joints).norm(dim=-1)
    tol = 0.006 if shift_sd == 0 else 0.008  # measured 2.9 / 4.6 mm joints, 3.7 / 5.1 mm vertices
    assert float(err.mean()) < tol and float(err.mean()) < 0.25 * float(err0.mean())
    verts = space.vertices(beta, 1 + alpha)
    assert float((verts - body.vertices).norm(dim=-1).mean()) < tol
    if shift_sd == 0:
        # the leading coefficients (the body's main modes) come back; the later ones trade off
        # against each other (bodies that differ by less than the rays resolve)
        assert float((beta[:4] - beta_true[:4]).abs().max()) < 0.3
    assert info.counts["ray"] > 1000 and "hull" not in info.counts


def test_known_stature_and_mass_constrain(space, scene):
    """With no data term at all, the lab's stature and mass alone set the body's height and
    volume (volume = mass / density)."""
    _, _, poses, data = scene
    terms = {"w_ray": 0.0, "w_joint": 0.0}
    beta, alpha, info = _fit(space, scene, terms=terms, stature=1.83, mass=95.0)
    m = space.measures(beta, 1 + alpha)
    assert m["stature"] == pytest.approx(1.83, abs=0.005)
    assert m["volume"] == pytest.approx(95.0 / BODY_DENSITY, rel=0.02)
    assert set(info.cost) >= {"stature", "mass", "prior"}
