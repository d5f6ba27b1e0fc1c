"""Nearest-neighbour correspondences between a posed body model and hull points.

Three interchangeable nearest-neighbour backends share one API (:class:`NearestNeighbor`):

- ``"kdtree"``: :class:`scipy.spatial.cKDTree`, on the CPU (tensors are moved to the CPU and the
  results moved back to the queries' device).
- ``"voxel"``: a closest-point voxel grid. The hull points are dropped into a voxel grid and
  :func:`scipy.ndimage.distance_transform_edt` (``return_indices=True``) gives, for every cell,
  the nearest occupied cell and so one hull point. The lookup is a pure torch gather.
- ``"brute"``: chunked brute force with :func:`torch.cdist`, on any device (GPU included).

The exact backends (``kdtree``, ``brute``) also answer ``query2`` / ``queryk``: the two (k) nearest
points, which the ICP uses to skip re-queries that provably cannot change the neighbour.

Convention:
    Point clouds are padded batches in the PyTorch3D style: ``points`` (B, N, 3) with
    ``lengths`` (B,). Padded entries and non-finite points are never returned as neighbours. A
    query without a neighbour (empty cloud, padded query) gets index ``-1`` and distance
    ``inf``.

Approximation of the voxel backend:
    The grid answer is the hull point of the occupied cell nearest to the *centre of the query's
    cell* (each occupied cell keeps the one hull point nearest to its centre). It is exact when
    the hull points and the queries lie on voxel centres (points of a voxel-carved hull queried at
    voxel centres of the same lattice). A query off the lattice is up to half a voxel diagonal
    (``sqrt(3)/2 * voxel_size``) from its cell centre, so the returned distance exceeds the true
    nearest distance by at most ``sqrt(3) * voxel_size`` for hull points on the lattice and
    ``2 * sqrt(3) * voxel_size`` for hull points anywhere. The returned distance is always the
    exact distance to the returned point. Refinement (default) compares the candidates of the 8
    cell centres around the query (the corners of the lattice cube that holds it) by exact
    distance and keeps the nearest: on random data at 1 cm voxels it returns the exact neighbour
    for about 99 % of the queries. Queries farther
    than ``margin`` outside the hull's bounding box are clamped to the border cells, where the
    bound no longer holds.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import numpy as np
import torch

from ..contours import ContourRays
from ..errors import ConfigError, ShapeError, check_shape

__all__ = [
    "NearestNeighbor",
    "KDTreeNN",
    "VoxelGridNN",
    "BruteForceNN",
    "NN_BACKENDS",
    "make_nn",
    "Correspondences",
    "find_correspondences",
    "valid_mask",
    "NNCache",
    "locality_order",
    "RayGroup",
    "ray_groups",
    "ray_correspondences",
]


def _gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x[b, idx[b, p]]`` for x (B, N, C) and idx (B, P), via :func:`torch.gather`."""
    return torch.gather(x, 1, idx[..., None].expand(*idx.shape, x.shape[-1]))


def valid_mask(points: torch.Tensor, lengths: torch.Tensor | None) -> torch.Tensor:
    """Mask of the real (not padded) and finite points of a padded batch.

    Args:
        points: (B, N, 3) padded point clouds.
        lengths: (B,) number of real points per cloud, or None when all N are real.

    Returns:
        (B, N) bool mask.
    """
    check_shape(points, ["B", "N", "3"], "points")
    B, N, _ = points.shape
    mask = torch.isfinite(points).all(dim=-1)
    if lengths is not None:
        check_shape(lengths, ["B"], "lengths")
        if lengths.shape[0] != B:
            raise ShapeError(f"lengths: expected shape ({B},) to match points, got {tuple(lengths.shape)}")
        ar = torch.arange(N, device=points.device)
        mask = mask & (ar[None, :] < lengths.to(points.device)[:, None])
    return mask


class NearestNeighbor(Protocol):
    """What every backend provides: index a padded cloud once, query it many times."""

    name: str

    def build(self, points: torch.Tensor, lengths: torch.Tensor | None = None) -> "NearestNeighbor":
        """Index the clouds ``points`` (B, N, 3) with ``lengths`` (B,); returns self."""

    def query(
        self, queries: torch.Tensor, lengths: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest indexed point of each query.

        Args:
            queries: (B, M, 3) query points, one set per indexed cloud.
            lengths: (B,) number of real queries, or None.

        Returns:
            dist (B, M) Euclidean distances (``inf`` for no neighbour) and idx (B, M) long indices
            into the indexed cloud (``-1`` for no neighbour).
        """


def _empty_result(queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    B, M, _ = queries.shape
    dist = torch.full((B, M), math.inf, dtype=queries.dtype, device=queries.device)
    idx = torch.full((B, M), -1, dtype=torch.long, device=queries.device)
    return dist, idx


def _check_batch(queries: torch.Tensor, batch: int, backend: str) -> None:
    check_shape(queries, ["B", "M", "3"], "queries")
    if queries.shape[0] != batch:
        raise ShapeError(
            f"{backend}: queries batch {queries.shape[0]} does not match the indexed batch {batch}"
        )


class KDTreeNN:
    """Exact nearest neighbours with one :class:`scipy.spatial.cKDTree` per cloud (CPU)."""

    name = "kdtree"

    def __init__(self, workers: int = 1) -> None:
        self.workers = workers
        self._trees: list = []
        self._maps: list[np.ndarray] = []
        self._batch = 0

    def build(self, points: torch.Tensor, lengths: torch.Tensor | None = None) -> "KDTreeNN":
        from scipy.spatial import cKDTree

        mask = valid_mask(points, lengths).cpu().numpy()
        pts = points.detach().cpu().double().numpy()
        self._trees, self._maps = [], []
        for b in range(points.shape[0]):
            keep = np.nonzero(mask[b])[0]
            self._maps.append(keep)
            # sliding-midpoint splits: a third faster to build than median splits, same answers
            self._trees.append(cKDTree(pts[b, keep], balanced_tree=False) if keep.size else None)
        self._batch = points.shape[0]
        return self

    def query(self, queries: torch.Tensor, lengths: torch.Tensor | None = None):
        _check_batch(queries, self._batch, self.name)
        dist, idx = _empty_result(queries)
        qmask = valid_mask(queries, lengths).cpu().numpy()
        q = queries.detach().cpu().double().numpy()
        d_np = np.full(qmask.shape, np.inf)
        i_np = np.full(qmask.shape, -1, dtype=np.int64)
        for b, tree in enumerate(self._trees):
            sel = np.nonzero(qmask[b])[0]
            if tree is None or sel.size == 0:
                continue
            d, i = tree.query(q[b, sel], k=1, workers=self.workers)
            d_np[b, sel] = d
            i_np[b, sel] = self._maps[b][i]
        dist = torch.from_numpy(d_np).to(device=queries.device, dtype=queries.dtype)
        idx = torch.from_numpy(i_np).to(queries.device)
        return dist, idx


    def query2(self, queries: torch.Tensor, lengths: torch.Tensor | None = None):
        """The two nearest points: dist (B, M, 2) and idx (B, M, 2) (``inf`` / ``-1`` if absent)."""
        return self.queryk(queries, lengths, 2)

    def queryk(self, queries: torch.Tensor, lengths: torch.Tensor | None = None, k: int = 2):
        """The k nearest points, nearest first: dist (B, M, k) and idx (B, M, k) (``inf`` / ``-1``
        if absent)."""
        _check_batch(queries, self._batch, self.name)
        qmask = valid_mask(queries, lengths).cpu().numpy()
        q = queries.detach().cpu().double().numpy()
        d_np = np.full(qmask.shape + (k,), np.inf)
        i_np = np.full(qmask.shape + (k,), -1, dtype=np.int64)
        for b, tree in enumerate(self._trees):
            sel = np.nonzero(qmask[b])[0]
            if tree is None or sel.size == 0:
                continue
            d_np[b, sel], i_np[b, sel] = self._query_tree(b, q[b, sel], k)
        dist = torch.from_numpy(d_np).to(device=queries.device, dtype=queries.dtype)
        idx = torch.from_numpy(i_np).to(queries.device)
        return dist, idx

    def _query_tree(self, b: int, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        d, i = self._trees[b].query(q, k=k, workers=self.workers)
        d, i = d.reshape(q.shape[0], k), i.reshape(q.shape[0], k)
        found = np.isfinite(d)
        return d, np.where(found, self._maps[b][np.minimum(i, len(self._maps[b]) - 1)], -1)

    def queryk_packed(self, queries: torch.Tensor, counts: torch.Tensor, k: int = 2):
        """:meth:`queryk` of packed queries: ``queries`` (K, 3) holds ``counts[b]`` (B,) queries
        of cloud b after each other (b ascending). Returns dist (K, k) and idx (K, k)."""
        q = queries.detach().cpu().double().numpy()
        ends = np.cumsum(counts.cpu().numpy())
        if ends.shape[0] != self._batch or (ends.shape[0] and ends[-1] != q.shape[0]):
            raise ShapeError(f"{self.name}: counts {counts.tolist()} do not match {q.shape[0]} queries of batch {self._batch}")
        d_np = np.full((q.shape[0], k), np.inf)
        i_np = np.full((q.shape[0], k), -1, dtype=np.int64)
        start = 0
        for b, tree in enumerate(self._trees):
            end = int(ends[b])
            if tree is not None and end > start:
                fin = np.isfinite(q[start:end]).all(1)
                sel = slice(start, end) if fin.all() else start + np.nonzero(fin)[0]
                d_np[sel], i_np[sel] = self._query_tree(b, q[sel], k)
            start = end
        dist = torch.from_numpy(d_np).to(device=queries.device, dtype=queries.dtype)
        return dist, torch.from_numpy(i_np).to(queries.device)


class BruteForceNN:
    """Exact nearest neighbours by chunked :func:`torch.cdist`; runs on the inputs' device.

    Args:
        chunk: number of queries per chunk (memory is B * chunk * N distances); default 256 on
            the CPU (cache-sized) and up to 2^26 distances per chunk on a GPU.
        use_mm: let :func:`torch.cdist` use the matrix-product formula ``|a|^2 + |b|^2 - 2ab``
            to pick the neighbour (default; 10x faster on the CPU), then return the exact
            distance to it. Its rounding (relative ``eps * |x|^2``) can only swap neighbours
            whose squared distances differ by less than that: never at float64, below about
            0.1 mm at float32 and metre-scale coordinates. False uses the exact formula.
    """

    name = "brute"

    def __init__(self, chunk: int | None = None, use_mm: bool = True) -> None:
        self.chunk = chunk
        self.use_mm = use_mm
        self._points: torch.Tensor | None = None
        self._mask: torch.Tensor | None = None

    def build(self, points: torch.Tensor, lengths: torch.Tensor | None = None) -> "BruteForceNN":
        self._mask = valid_mask(points, lengths)
        self._points = torch.where(self._mask[..., None], points, torch.zeros_like(points)).detach()
        return self

    def query(self, queries: torch.Tensor, lengths: torch.Tensor | None = None):
        d, i = self._query(queries, lengths, 1)
        return d[..., 0], i[..., 0]

    def query2(self, queries: torch.Tensor, lengths: torch.Tensor | None = None):
        """The two nearest points: dist (B, M, 2) and idx (B, M, 2) (``inf`` / ``-1`` if absent)."""
        return self._query(queries, lengths, 2)

    def queryk(self, queries: torch.Tensor, lengths: torch.Tensor | None = None, k: int = 2):
        """The k nearest points, nearest first: dist (B, M, k) and idx (B, M, k) (``inf`` / ``-1``
        if absent)."""
        return self._query(queries, lengths, k)

    def _query(self, queries: torch.Tensor, lengths: torch.Tensor | None, k: int):
        if self._points is None:
            raise RuntimeError("brute: query() called before build()")
        _check_batch(queries, self._points.shape[0], self.name)
        B, M, _ = queries.shape
        dist = torch.full((B, M, k), math.inf, dtype=queries.dtype, device=queries.device)
        idx = torch.full((B, M, k), -1, dtype=torch.long, device=queries.device)
        if self._points.shape[1] == 0 or M == 0:
            return dist, idx
        qmask = valid_mask(queries, lengths)
        q = torch.where(qmask[..., None], queries, torch.zeros_like(queries)).detach()
        pts = self._points.to(q.dtype)
        mode = "use_mm_for_euclid_dist" if self.use_mm else "donot_use_mm_for_euclid_dist"
        chunk = self.chunk
        if chunk is None:
            chunk = 256 if q.device.type == "cpu" else max(1, 2**26 // max(1, B * pts.shape[1]))
        kk = min(k, pts.shape[1])
        for s in range(0, M, chunk):
            d = torch.cdist(q[:, s:s + chunk], pts, compute_mode=mode)  # (B, m, N)
            d = d.masked_fill(~self._mask[:, None, :], math.inf)
            if kk == 1:
                dmin, imin = d.min(dim=-1, keepdim=True)
            else:
                dmin, imin = d.topk(kk, dim=-1, largest=False, sorted=True)
            dist[:, s:s + chunk, :kk] = dmin
            idx[:, s:s + chunk, :kk] = imin
        if self.use_mm:  # exact distances to the chosen points
            near = torch.gather(pts, 1, idx.clamp(min=0).reshape(B, -1, 1).expand(-1, -1, 3)).reshape(B, M, k, 3)
            dist = torch.where(torch.isinf(dist), dist, (near - q[:, :, None, :]).norm(dim=-1))
        none = ~qmask[..., None] | torch.isinf(dist)
        dist = dist.masked_fill(none, math.inf)
        idx = idx.masked_fill(none, -1)
        return dist, idx


class VoxelGridNN:
    """Approximate-then-refined nearest neighbours from a closest-point voxel grid.

    See the module docstring for the approximation. Building costs one Euclidean distance
    transform per cloud (scipy, CPU); queries are torch gathers on the queries' device.

    Args:
        voxel_size: edge of a cubic voxel, metres.
        margin: the grid extends this far (metres) beyond the cloud's bounding box.
        refine: compare the candidates of the 8 cell centres around the query by exact distance
            (True, default) or return the query cell's candidate only.
    """

    name = "voxel"

    def __init__(self, voxel_size: float = 0.01, margin: float = 0.1, refine: bool = True) -> None:
        if not voxel_size > 0:
            raise ConfigError(f"voxel nn: voxel_size must be > 0, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.margin = float(margin)
        self.refine = refine
        self._grids: list[dict | None] = []

    def build(self, points: torch.Tensor, lengths: torch.Tensor | None = None) -> "VoxelGridNN":
        from scipy.ndimage import distance_transform_edt

        mask = valid_mask(points, lengths).cpu().numpy()
        pts = points.detach().cpu().double().numpy()
        v = self.voxel_size
        self._grids = []
        self._points = points.detach()
        for b in range(points.shape[0]):
            keep = np.nonzero(mask[b])[0]
            if keep.size == 0:
                self._grids.append(None)
                continue
            p = pts[b, keep]
            lo = p.min(axis=0) - self.margin
            # Grid origin on a voxel centre of the cloud's own lattice: a cloud already on a
            # lattice of spacing v (a voxel-carved hull) keeps its points on the cell centres.
            pmin = p.min(axis=0)
            lo = pmin - np.ceil((pmin - lo) / v - 1e-9) * v
            shape = np.floor((p.max(axis=0) + self.margin - lo) / v + 0.5).astype(np.int64) + 1
            cell = np.clip(np.floor((p - lo) / v + 0.5).astype(np.int64), 0, shape - 1)
            flat = np.ravel_multi_index(cell.T, shape)
            # One hull point per occupied cell: the one closest to the cell centre.
            centre = lo + cell * v
            off = ((p - centre) ** 2).sum(axis=1)
            order = np.lexsort((off, flat))
            first = np.ones(order.size, dtype=bool)
            first[1:] = flat[order][1:] != flat[order][:-1]
            owner = np.full(int(np.prod(shape)), -1, dtype=np.int64)
            owner[flat[order][first]] = keep[order][first]
            empty = (owner < 0).reshape(tuple(shape))
            ind = distance_transform_edt(empty, return_distances=False, return_indices=True)
            near_flat = np.ravel_multi_index(tuple(ind.reshape(3, -1)), shape)
            cell_point = owner[near_flat]
            self._grids.append(
                {
                    "lo": torch.as_tensor(lo, device=points.device),
                    "shape": torch.as_tensor(shape, device=points.device),
                    "cell_point": torch.from_numpy(cell_point.astype(np.int32)).to(points.device),
                }
            )
        return self

    def query(self, queries: torch.Tensor, lengths: torch.Tensor | None = None):
        _check_batch(queries, len(self._grids), self.name)
        dist, idx = _empty_result(queries)
        qmask = valid_mask(queries, lengths)
        # Refinement looks at the 8 cell centres around the query (the corners of the lattice
        # cube holding it); without it, at the one nearest cell centre.
        offsets = torch.stack(
            torch.meshgrid(*(torch.arange(0, 2, device=queries.device),) * 3, indexing="ij"), -1
        ).reshape(-1, 3)
        for b, g in enumerate(self._grids):
            if g is None:
                continue
            sel = torch.nonzero(qmask[b]).squeeze(1)
            if sel.numel() == 0:
                continue
            q = queries[b, sel].detach()
            lo, shape = g["lo"].to(q.dtype), g["shape"]
            if self.refine:
                cell = torch.floor((q - lo) / self.voxel_size).long()
                cand_cells = cell[:, None, :] + offsets[None]
            else:
                cand_cells = torch.floor((q - lo) / self.voxel_size + 0.5).long()[:, None, :]
            cand_cells = cand_cells.clamp(min=torch.zeros_like(shape), max=shape - 1)
            flat = (cand_cells[..., 0] * shape[1] + cand_cells[..., 1]) * shape[2] + cand_cells[..., 2]
            cand = g["cell_point"][flat].long()  # (m, K) hull indices
            cp = self._points[b].to(q.dtype)[cand]  # (m, K, 3)
            d = (cp - q[:, None, :]).pow(2).sum(-1)
            # Among equal distances keep the smallest index (as a stable tie-break).
            dmin = d.min(dim=1, keepdim=True).values
            big = torch.iinfo(torch.long).max
            best = torch.where(d == dmin, cand, torch.full_like(cand, big)).min(dim=1).values
            dist[b, sel] = dmin.squeeze(1).sqrt()
            idx[b, sel] = best
        return dist, idx


NN_BACKENDS: dict[str, type] = {"kdtree": KDTreeNN, "voxel": VoxelGridNN, "brute": BruteForceNN}
"""Backend name -> class."""


def make_nn(backend: str, **kwargs) -> NearestNeighbor:
    """Create a nearest-neighbour backend by name.

    Args:
        backend: one of ``"kdtree"``, ``"voxel"``, ``"brute"``.
        **kwargs: passed to the backend's constructor (e.g. ``voxel_size`` for ``"voxel"``).

    Raises:
        ConfigError: for an unknown name; the message lists the valid ones.
    """
    if backend not in NN_BACKENDS:
        raise ConfigError(
            f"unknown nearest-neighbour backend {backend!r}; valid: {', '.join(sorted(NN_BACKENDS))}"
        )
    return NN_BACKENDS[backend](**kwargs)


class Correspondences(NamedTuple):
    """Pairs (model point, hull point) for the fit, both directions concatenated (P pairs).

    Attributes:
        src: (B, P) long index of the model point of each pair.
        tgt: (B, P, 3) target (hull) point of each pair.
        weight: (B, P) 1 for a kept pair, 0 for a rejected or missing one.
        dist: (B, P) distance model->hull at the time of matching (``inf`` when missing).
    """

    src: torch.Tensor
    tgt: torch.Tensor
    weight: torch.Tensor
    dist: torch.Tensor


def find_correspondences(
    model: torch.Tensor,
    hull: torch.Tensor,
    hull_nn: NearestNeighbor,
    hull_lengths: torch.Tensor | None = None,
    model_normals: torch.Tensor | None = None,
    hull_normals: torch.Tensor | None = None,
    max_distance: float = math.inf,
    min_normal_cos: float | None = None,
    symmetric: bool = False,
    model_nn: NearestNeighbor | None = None,
    m2h: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> Correspondences:
    """Match posed model points to hull points (and optionally hull points to model points).

    Args:
        model: (B, M, 3) posed model points.
        hull: (B, N, 3) padded hull points (already indexed by ``hull_nn``).
        hull_nn: backend built on ``hull`` / ``hull_lengths``.
        hull_lengths: (B,) number of real hull points, or None.
        model_normals: (B, M, 3) posed model normals, or None.
        hull_normals: (B, N, 3) hull normals, or None. Normal rejection needs both.
        max_distance: pairs farther apart than this (metres) are rejected.
        min_normal_cos: pairs whose normals have a dot product below this are rejected
            (cos of the largest admitted angle); None disables the test.
        symmetric: also match every hull point to its nearest model point.
        model_nn: backend used for the hull->model direction (rebuilt on ``model`` here);
            defaults to a k-d tree on the CPU and brute force elsewhere.
        m2h: the model->hull neighbours already known, dist (B, M) and idx (B, M); skips
            that query.

    Returns:
        :class:`Correspondences` with P = M (or M + N when ``symmetric``).
    """
    check_shape(model, ["B", "M", "3"], "model")
    check_shape(hull, ["B", "N", "3"], "hull")
    B, M, _ = model.shape
    dist, idx = hull_nn.query(model) if m2h is None else m2h
    ok = idx >= 0
    safe = idx.clamp(min=0)
    tgt = _gather_rows(hull, safe).to(model.dtype)
    ok = ok & (dist <= max_distance)
    if min_normal_cos is not None and model_normals is not None and hull_normals is not None:
        cos = (model_normals * _gather_rows(hull_normals, safe).to(model.dtype)).sum(-1)
        ok = ok & (cos >= min_normal_cos)
    src = torch.arange(M, device=model.device).expand(B, M)
    srcs, tgts, oks, dists = [src], [tgt], [ok], [dist]
    if symmetric and hull.shape[1] > 0:
        if model_nn is None:
            model_nn = KDTreeNN() if model.device.type == "cpu" else BruteForceNN()
        model_nn.build(model)
        d2, i2 = model_nn.query(hull, hull_lengths)
        ok2 = (i2 >= 0) & (d2 <= max_distance)
        safe2 = i2.clamp(min=0)
        if min_normal_cos is not None and model_normals is not None and hull_normals is not None:
            cos2 = (_gather_rows(model_normals, safe2) * hull_normals.to(model.dtype)).sum(-1)
            ok2 = ok2 & (cos2 >= min_normal_cos)
        srcs.append(safe2)
        tgts.append(hull.to(model.dtype).nan_to_num(0.0))
        oks.append(ok2)
        dists.append(d2)
    if len(srcs) > 1:
        src, ok, tgt, dist = torch.cat(srcs, 1), torch.cat(oks, 1), torch.cat(tgts, 1), torch.cat(dists, 1)
    tgt = tgt.masked_fill(~ok[..., None], 0.0)
    return Correspondences(src, tgt, ok.to(model.dtype), dist)


# --------------------------------------------------------------------------------------------
# Neighbours kept between iterations, and the silhouette contour rays
# --------------------------------------------------------------------------------------------


def locality_order(points: torch.Tensor, labels: torch.Tensor, cell: float = 0.03) -> torch.Tensor:
    """A permutation (M,) sorting points by segment, then by a 3 cm grid cell (x, y, z)."""
    if points.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=points.device)
    c = torch.floor((points - points.min(0).values) / cell).long()
    g = int(c.max()) + 1
    key = ((labels * g + c[:, 0]) * g + c[:, 1]) * g + c[:, 2]
    return torch.argsort(key, stable=True)


class NNCache:
    """Model->hull neighbours kept between ICP iterations (exact; see ``track.solve.cache_nn``).

    After a three-nearest query at position ``y0`` (neighbours ``n1``, ``n2``, third distance
    ``d3``), every hull point but ``n1`` and ``n2`` is at least ``d3 - m`` from a point now at
    ``y`` with ``|y - y0| = m``. So ``n1`` stays the nearest while ``|y - n1| < |y - n2|`` and
    ``|y - n1| < d3 - m``, and ``n2`` has become the nearest while ``|y - n2| < |y - n1|`` and
    ``|y - n2| < d3 - m`` (both less a rounding margin). Only the other points are queried again.
    """

    def __init__(self) -> None:
        self.pos: torch.Tensor | None = None  # (B, M, 3) positions of the last queries
        self.nb: torch.Tensor | None = None  # (B, 2, M) the two nearest hull points there (-1: none)
        self.third: torch.Tensor | None = None  # (B, M) d3 there (inf: no third point; nan: no neighbour)
        self.queries = 0  # points queried, for benchmarks

    def lookup(self, nn, q: torch.Tensor, hull: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, M, _ = q.shape
        N = hull.shape[1]
        h = hull.to(q.dtype).reshape(-1, 3)
        if self.pos is None:
            self.ones3 = torch.ones(3, dtype=q.dtype, device=q.device)

        def norm(v):  # row norms of (..., 3); a product is faster than a reduction over 3
            return ((v * v) @ self.ones3).sqrt()

        if self.pos is None:
            self.pos = q.clone()
            self.nb = torch.full((B, 2, M), -1, dtype=torch.long, device=q.device)
            self.third = torch.full((B, M), math.nan, dtype=q.dtype, device=q.device)
            self.base = (torch.arange(B, device=q.device) * N)[:, None, None]
            dist = torch.full((B, M), math.inf, dtype=q.dtype, device=q.device)
            need = torch.ones(B, M, dtype=torch.bool, device=q.device)
        else:
            near = h.index_select(0, (self.nb.clamp(min=0) + self.base).reshape(-1)).reshape(B, 2, M, 3)
            d12 = norm(near - q[:, None])  # (B, 2, M)
            if self.missing:
                d12 = torch.where(self.nb >= 0, d12, math.inf)
            a, b = d12[:, 0], d12[:, 1]
            lo, hi = torch.minimum(a, b), torch.maximum(a, b)  # nan propagates (and then compares false)
            # rounding of the distances
            tol = 16 * torch.finfo(q.dtype).eps * ((float(q.abs().amax()) if q.numel() else 0.0) + 1)
            bound = self.third - norm(q - self.pos) - tol
            # the nearer of n1, n2 is the nearest hull point (n2: the pair swaps)
            ok = (hi - lo > tol) & (lo < bound)  # nan / inf compare false
            swap = ok & (b < a)
            if bool(swap.any()):
                self.nb = torch.where(swap[:, None], self.nb.flip(1), self.nb)
            dist = lo
            need = ~ok
        flat = need.reshape(-1).nonzero()[:, 0]  # (K,) row-major: grouped by sample
        K = flat.shape[0]
        if K == 0:
            return dist, self.nb[:, 0]
        self.queries += K
        qf = q.reshape(-1, 3).index_select(0, flat)
        if hasattr(nn, "queryk_packed"):
            d3, i3 = nn.queryk_packed(qf, need.sum(1), 3)  # (K, 3)
        else:  # padded: the points to re-query compacted to the front of each row (stable order)
            counts = need.sum(1)
            m = int(counts.max())
            sel = torch.argsort((~need).to(torch.int8), dim=1, stable=True)[:, :m]
            d3, i3 = nn.queryk(_gather_rows(q, sel), counts, 3)
            real = torch.arange(m, device=q.device)[None] < counts[:, None]
            d3, i3 = d3[real], i3[real]  # (K, 3), row-major like ``flat``
        found = i3[:, 0] >= 0
        bm = torch.div(flat, M, rounding_mode="floor")
        self.pos.view(-1, 3).index_copy_(0, flat, qf)
        nb = self.nb.view(B, 2 * M)  # n1 of the sample's points, then n2
        nb.index_put_((bm, flat - bm * M), i3[:, 0])
        nb.index_put_((bm, flat - bm * M + M), i3[:, 1])
        self.missing = bool((self.nb < 0).any())
        self.third.view(-1).index_copy_(0, flat, torch.where(found, d3[:, 2].to(q.dtype), math.nan))
        near = h.index_select(0, i3[:, 0].clamp(min=0) + bm * N)
        dist = dist.contiguous()
        dist.view(-1).index_copy_(0, flat, torch.where(found, norm(near - qf), math.inf))
        return dist, self.nb[:, 0]


class RayGroup(NamedTuple):
    """One camera's rays of a batch, gathered once for every correspondence search of a solve
    (:func:`ray_groups`): ``slots`` (r,) their indices in the batch's R, ``origin`` (B, 3),
    ``dirs`` (B, r, 3) and ``dirs32`` / ``outward32`` (B, r, 3) float32."""

    slots: torch.Tensor
    origin: torch.Tensor
    dirs: torch.Tensor
    dirs32: torch.Tensor
    outward32: torch.Tensor


def ray_groups(rays: ContourRays, dtype: torch.dtype) -> list[RayGroup]:
    """The rays of a batch grouped by camera (one host sync), in ``dtype`` and float32."""
    out = []
    for c in torch.unique(rays.camera[rays.valid]).tolist():
        sel = (rays.camera == c).any(0).nonzero().flatten()
        d = rays.dirs[:, sel]
        out.append(RayGroup(sel, rays.origins[:, sel[0]].to(dtype), d.to(dtype), d.to(torch.float32),
                            rays.outward[:, sel].to(torch.float32)))
    return out


def ray_correspondences(points: torch.Tensor, normals: torch.Tensor, rays: ContourRays,
                        max_distance: float = float("inf"), min_cos: float = 0.5,
                        rim_cos: float = 0.5, groups: list[RayGroup] | None = None) -> Correspondences:
    """Pair every contour ray with the posed model point that grazes it.

    For each ray, among the model points that lie in front of its camera, whose normal is within
    ``acos(min_cos)`` of the ray's outward direction and that are rim candidates of that camera
    (``|n · v| < rim_cos`` for the unit view direction v: seen nearly edge-on), the point
    nearest to the ray line (perpendicular distance) is chosen; the target is the foot of that
    perpendicular on the ray. The search is brute force over the candidates, in float32 in
    coordinates centred on the camera (about 1 µm at 4 m).

    Args:
        points: (B, M, 3) posed model points.
        normals: (B, M, 3) their unit normals.
        rays: :class:`ContourRays` with batch B (one frame's rays expanded over a batch).
        max_distance: pairs farther than this (metres) get weight 0.
        min_cos: the outward normal test above.
        rim_cos: the edge-on test above.
        groups: :func:`ray_groups` of ``rays`` in the points' dtype, when several searches share
            them (every iteration of a solve); default computed here.

    Returns:
        :class:`~torchmocap.track.correspond.Correspondences` with P = R pairs (weight 0 on
        padding, rejected and unmatched rays; ``dist`` inf where unmatched).
    """
    B, M = points.shape[:2]
    R = rays.dirs.shape[1]
    dev = points.device
    dt = points.dtype
    f32 = torch.float32
    src = torch.zeros(B, R, dtype=torch.long, device=dev)
    tgt = torch.zeros(B, R, 3, dtype=dt, device=dev)
    dist = torch.full((B, R), float("inf"), dtype=dt, device=dev)
    inf = torch.tensor(float("inf"), dtype=f32, device=dev)
    n32 = normals.to(f32)
    for sel, o, d64, d, w in (ray_groups(rays, dt) if groups is None else groups):
        q = (points - o[:, None, :]).to(f32)  # (B, M, 3), centred on the camera (one per group)
        qq = (q * q).sum(-1)
        rim = (q * n32).sum(-1).abs() < rim_cos * qq.sqrt()  # (B, M) seen edge-on
        cand = rim.any(0).nonzero().flatten()
        if cand.numel() == 0:
            continue
        qc, nc, rc = q[:, cand], n32[:, cand], rim[:, cand]
        along = d @ qc.transpose(1, 2)  # (B, r, m)
        d2 = qq[:, cand][:, None, :] - along * along
        ok = (w @ nc.transpose(1, 2) > min_cos) & (along > 0) & rc[:, None, :]
        best, k = torch.where(ok, d2, inf).min(-1)  # (B, r)
        # the chosen pairs again in the points' dtype (float32's |q|^2 - along^2 loses ~1 mm)
        i = cand[k]
        v = torch.gather(points, 1, i[..., None].expand(-1, -1, 3)) - o[:, None, :]
        a = (v * d64).sum(-1, keepdim=True)
        src[:, sel] = i
        tgt[:, sel] = o[:, None, :] + d64 * a
        dist[:, sel] = torch.where(torch.isfinite(best), (v - d64 * a).norm(dim=-1),
                                   torch.full_like(a[..., 0], float("inf")))
    weight = (rays.valid.to(dev) & torch.isfinite(dist) & (dist <= max_distance)).to(dt)
    return Correspondences(src, tgt, weight, dist)
