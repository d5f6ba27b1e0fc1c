"""The shipped shape space against the shipped repository (both built from anny, independently
stored): the repository's models are points of the space, the chain moves with the shape, and the
artefact stays small."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchmocap import names
from torchmocap.body import load_repository, mesh_volume, stature
from torchmocap.body.shape_space import DEFAULT_PATH, hip_width, load_shape_space
from torchmocap.errors import TorchmocapError


@pytest.fixture(scope="module")
def repo():
    return load_repository()


@pytest.fixture(scope="module")
def space(repo):
    return load_shape_space(repository=repo)


def test_artefact_size():
    """The issue's budget: the shipped shape space stays <= 15 MB."""
    assert DEFAULT_PATH.stat().st_size <= 15e6


@pytest.mark.parametrize("i", [0, 31, 57, 88, 119])
def test_repository_models_are_points_of_the_space(repo, space, i):
    """Model i at its stored coefficients: vertices, joints and frames as the repository stores
    them (anny's own, quantised to 0.1 mm), stature and volume as the artefact gives them."""
    c = space.repository_coefficients[i]
    v = space.vertices(c)
    err = (v - torch.from_numpy(repo.vertices(i))).norm(dim=-1)
    assert float(err.max()) < 5e-3 and float(err.pow(2).mean().sqrt()) < 1.5e-3
    j = space.joints(c)
    assert float((j - torch.from_numpy(repo.joints[i])).norm(dim=-1).max()) < 3e-3
    F = space.rest_frames(c)
    assert float((F - torch.from_numpy(repo.rest_frames[i])).abs().max()) < 0.01
    m = space.measures(c)
    assert m["stature"] == pytest.approx(repo.stature[i], abs=2e-3)
    assert m["volume"] == pytest.approx(repo.volume[i], rel=5e-3)
    assert m["hip_width"] == pytest.approx(float(np.linalg.norm(repo.joints[i, names.JOINT_INDEX["left_hip"]]
                                                               - repo.joints[i, names.JOINT_INDEX["right_hip"]])), abs=2e-3)


def test_projection_recovers_coefficients(space):
    """A body made from known coefficients (and its joints) is projected back to them."""
    g = torch.Generator().manual_seed(3)
    beta = torch.randn(25, generator=g, dtype=torch.float64)
    got = space.project(space.vertices(beta), space.joints(beta), k=25)
    torch.testing.assert_close(got, beta, atol=2e-3, rtol=0)


def test_scale_and_frames(space):
    """The scale acts about the floor origin (stature and volume scale as s and s^3); the frames
    stay rigid (orthonormal, right-handed) for any coefficients."""
    beta = torch.linspace(-1.5, 1.5, 20, dtype=torch.float64)
    a, b = space.measures(beta), space.measures(beta, 1.05)
    assert b["stature"] == pytest.approx(1.05 * a["stature"], rel=1e-9)
    assert b["volume"] == pytest.approx(1.05 ** 3 * a["volume"], rel=1e-9)
    v = space.vertices(beta)
    assert float(stature(v[None])[0]) == pytest.approx(a["stature"])
    assert float(mesh_volume(v[None], space.faces)[0]) == pytest.approx(a["volume"])
    assert float(hip_width(space.joints(beta))) == pytest.approx(a["hip_width"])
    R = space.rest_frames(beta)[:, :3, :3]
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-9, rtol=0)
    assert bool((torch.linalg.det(R) > 0).all())


def test_model_and_prior(space):
    """space.model is a consistent ArticulatedModel; the per-sex priors differ along the
    components that separate the sexes (anny's gender is the largest variation)."""
    beta = torch.zeros(10, dtype=torch.float64)
    m = space.model(beta, 1.0, sex="female", dtype=torch.float64)
    assert m.vertices.shape == (space.num_vertices, 3) and m.sex == "female"
    assert float(m.stature) == pytest.approx(space.measures(beta)["stature"])
    mu_m, sd_m = space.prior("male", 10)
    mu_f, sd_f = space.prior("female", 10)
    z = (mu_m - mu_f).abs() / torch.sqrt(0.5 * (sd_m ** 2 + sd_f ** 2))
    assert float(z.max()) > 1.5
    with pytest.raises(TorchmocapError, match="sex"):
        space.prior("other")
    with pytest.raises(TorchmocapError, match="coefficients"):
        space.vertices(torch.zeros(space.num_components + 1))


def test_missing_artefact_names_the_file(tmp_path, repo):
    with pytest.raises(TorchmocapError, match="shape_space.npz: shape space not found"):
        load_shape_space(tmp_path / "shape_space.npz", repository=repo)
