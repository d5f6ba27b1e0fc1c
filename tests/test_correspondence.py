"""Nearest-neighbour backends and correspondence rejection, against scipy's k-d tree."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from torchmocap.track.correspond import NN_BACKENDS, find_correspondences, make_nn
from torchmocap.errors import ConfigError, ShapeError

F64 = torch.float64


def _clouds(seed: int = 0, B: int = 3, N: int = 800, M: int = 300):
    g = torch.Generator().manual_seed(seed)
    hull = torch.rand(B, N, 3, generator=g, dtype=F64) * torch.tensor([0.4, 0.5, 1.0], dtype=F64)
    queries = torch.rand(B, M, 3, generator=g, dtype=F64) * 0.6 - 0.05
    lengths = torch.tensor([N, N // 2, 0][:B])
    return hull, lengths, queries


def _scipy_reference(hull, lengths, queries):
    d_ref = np.full(queries.shape[:2], np.inf)
    i_ref = np.full(queries.shape[:2], -1)
    for b in range(hull.shape[0]):
        n = int(lengths[b])
        if n:
            d_ref[b], i_ref[b] = cKDTree(hull[b, :n].numpy()).query(queries[b].numpy())
    return torch.from_numpy(d_ref), torch.from_numpy(i_ref)


@pytest.mark.parametrize("backend", ["kdtree", "brute"])
def test_exact_backends_match_scipy(backend):
    hull, lengths, queries = _clouds()
    d_ref, i_ref = _scipy_reference(hull, lengths, queries)
    d, i = make_nn(backend).build(hull, lengths).query(queries)
    assert torch.equal(i, i_ref)  # continuous random data: no ties
    torch.testing.assert_close(d, d_ref.to(F64), atol=1e-12, rtol=0)
    assert (i[2] == -1).all() and torch.isinf(d[2]).all()  # empty cloud
    # Two nearest neighbours (used by the ICP's neighbour cache).
    d2, i2 = make_nn(backend).build(hull, lengths).query2(queries)
    for b in range(2):
        dd, ii = cKDTree(hull[b, : int(lengths[b])].numpy()).query(queries[b].numpy(), k=2)
        assert torch.equal(i2[b], torch.from_numpy(ii))
        torch.testing.assert_close(d2[b], torch.from_numpy(dd), atol=1e-12, rtol=0)
    assert (i2[2] == -1).all() and torch.isinf(d2[2]).all()
    one = torch.zeros(1, 1, 3, dtype=F64)  # a one-point cloud has no second neighbour
    d1p, i1p = make_nn(backend).build(one).query2(queries[:1])
    assert (i1p[..., 0] == 0).all() and (i1p[..., 1] == -1).all() and torch.isinf(d1p[..., 1]).all()


def test_voxel_backend_exact_on_the_lattice():
    # Hull points and queries on the voxel centres of one lattice: the grid is exact.
    v = 0.02
    g = torch.Generator().manual_seed(1)
    lattice = torch.stack(torch.meshgrid(*(torch.arange(20, dtype=F64),) * 3, indexing="ij"), -1).reshape(-1, 3)
    pick = torch.randperm(lattice.shape[0], generator=g)
    origin = torch.tensor([0.13, -0.4, 0.05], dtype=F64)
    hull = (origin + v * lattice[pick[:300]])[None]
    queries = (origin + v * lattice[pick[300:1300]])[None]
    d_ref, _ = _scipy_reference(hull, torch.tensor([300]), queries)
    for refine in (False, True):
        d, i = make_nn("voxel", voxel_size=v, refine=refine).build(hull).query(queries)
        # Lattice data has ties, so compare distances (and that each index realises its distance).
        torch.testing.assert_close(d, d_ref, atol=1e-12, rtol=0)
        torch.testing.assert_close((hull[0, i[0]] - queries[0]).norm(dim=-1), d[0], atol=1e-12, rtol=0)


def test_voxel_backend_bound_off_the_lattice():
    hull, lengths, queries = _clouds(seed=2)
    d_ref, i_ref = _scipy_reference(hull, lengths, queries)
    v = 0.01
    for refine in (False, True):
        d, i = make_nn("voxel", voxel_size=v, refine=refine).build(hull, lengths).query(queries)
        ok = i_ref >= 0
        assert torch.equal(i >= 0, ok)
        excess = (d - d_ref)[ok]
        assert excess.min() > -1e-12  # never closer than the true neighbour
        assert excess.max() <= 2 * math.sqrt(3) * v + 1e-12  # the documented bound
        # The distance is the exact distance to the returned point.
        for b in range(2):
            torch.testing.assert_close((hull[b, i[b]] - queries[b]).norm(dim=-1), d[b], atol=1e-12, rtol=0)
        exact = (i == i_ref)[ok].double().mean().item()
        print(f"voxel refine={refine}: exact neighbour for {100 * exact:.1f} % of queries, max excess {excess.max() * 1000:.2f} mm")
        if refine:
            assert exact > 0.95


def test_padding_and_nan_points_never_returned():
    hull, lengths, queries = _clouds(seed=3, B=2)
    hull = hull.clone()
    hull[0, :50] = float("nan")
    hull[1, int(lengths[1]):] = 0.25  # padding that would attract the queries
    for name in NN_BACKENDS:
        d, i = make_nn(name).build(hull, lengths).query(queries)
        assert (i[0] >= 50).all()
        assert (i[1] < lengths[1]).all()
        assert torch.isfinite(d).all()
    d_ref, i_ref = _scipy_reference(hull[:, 50:], lengths - 50, queries)
    d, i = make_nn("kdtree").build(hull, lengths).query(queries)
    assert torch.equal(i[0], i_ref[0] + 50)


def test_make_nn_unknown_name_lists_valid_ones():
    with pytest.raises(ConfigError) as err:
        make_nn("octree")
    for name in ("kdtree", "voxel", "brute"):
        assert name in str(err.value)


def test_shape_errors():
    hull, lengths, queries = _clouds(B=2)
    nn = make_nn("kdtree").build(hull, lengths)
    with pytest.raises(ShapeError, match="queries"):
        nn.query(queries[:1])
    with pytest.raises(ShapeError, match="points"):
        make_nn("brute").build(hull[0])


def test_rejection_by_distance_and_normals():
    g = torch.Generator().manual_seed(4)
    B, N, M = 2, 500, 200
    hull = torch.rand(B, N, 3, generator=g, dtype=F64)
    model = torch.rand(B, M, 3, generator=g, dtype=F64)
    hn = torch.nn.functional.normalize(torch.randn(B, N, 3, generator=g, dtype=F64), dim=-1)
    mn = torch.nn.functional.normalize(torch.randn(B, M, 3, generator=g, dtype=F64), dim=-1)
    nn = make_nn("kdtree").build(hull)
    max_d, cos = 0.05, math.cos(math.radians(60))
    corr = find_correspondences(model, hull, nn, None, mn, hn, max_distance=max_d, min_normal_cos=cos)
    d_ref, i_ref = _scipy_reference(hull, torch.tensor([N, N]), model)
    dots = (mn * hull.new_tensor(np.take_along_axis(hn.numpy(), i_ref.numpy()[..., None], 1))).sum(-1)
    expected = (d_ref <= max_d) & (dots >= cos)
    assert torch.equal(corr.weight.bool(), expected)
    assert 0 < int(expected.sum()) < B * M  # both outcomes occur
    kept = expected
    torch.testing.assert_close(corr.tgt[kept], hull[torch.arange(B)[:, None].expand(B, M)[kept], i_ref[kept]])
    assert (corr.tgt[~kept] == 0).all()


def test_symmetric_pairs():
    hull, lengths, queries = _clouds(seed=5, B=2)
    nn = make_nn("brute").build(hull, lengths)
    corr = find_correspondences(queries, hull, nn, lengths, symmetric=True)
    M, N = queries.shape[1], hull.shape[1]
    assert corr.src.shape == (2, M + N)
    # Hull->model half: each real hull point pairs with its nearest model point.
    for b in range(2):
        n = int(lengths[b])
        _, i_ref = cKDTree(queries[b].numpy()).query(hull[b, :n].numpy())
        assert torch.equal(corr.src[b, M:M + n], torch.from_numpy(i_ref))
        assert (corr.weight[b, M:M + n] == 1).all() and (corr.weight[b, M + n:] == 0).all()
        torch.testing.assert_close(corr.tgt[b, M:M + n], hull[b, :n])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_brute_on_cuda_matches_kdtree():
    hull, lengths, queries = _clouds(seed=6)
    d_ref, i_ref = _scipy_reference(hull, lengths, queries)
    dev = torch.device("cuda")
    d, i = make_nn("brute").build(hull.to(dev), lengths.to(dev)).query(queries.to(dev))
    assert d.device.type == "cuda"
    assert torch.equal(i.cpu(), i_ref)
    torch.testing.assert_close(d.cpu(), d_ref, atol=1e-12, rtol=0)
    dv, iv = make_nn("voxel", voxel_size=0.01).build(hull.to(dev), lengths.to(dev)).query(queries.to(dev))
    assert iv.device.type == "cuda" and (dv.cpu() - d_ref)[i_ref >= 0].max() <= 2 * math.sqrt(3) * 0.01
