"""Fit the subject's shape (the shape space's coefficients and a scale) to a capture.

Given the segment poses of a few frames spread over the trial, one Gauss-Newton step system in the
shape coefficients ``β`` (first ``k`` components of :class:`~torchmocap.body.shape_space.ShapeSpace`)
and the scale ``α`` (the body is ``(1 + α)(μ + Bβ)``) is built from, per frame:

- **contour rays** (the silhouettes of every camera; :class:`~torchmocap.contours.ContourRays`):
  each ray is paired with the most outward of the posed vertices that graze it near it (normal
  within ``ray_max_cos`` of perpendicular to the line of sight, facing the ray's background side,
  within ``ray_window`` of the ray along the contour; :func:`_ray_pairs`); the residual is the
  vertex's signed distance from the ray along the ray's outward direction. A visual hull holds
  phantom volume, most of all with 4 cameras; a contour ray does not: it is the one term that
  knows how thick the body really is;
- **the hull surface**, model to hull: every used vertex to its nearest hull point, point-to-plane
  (hull normal, weight ``w_hull``), and hull to model (nearest vertex, its normal, ``w_hull_back``),
  both gated at ``max_distance`` and by normal agreement;
- **the chain**: each joint predicted by its two segments' poses must agree (the rest joint moves
  with the shape, so this term is what lengthens a segment that the poses stretch);
- a Gaussian **prior** on ``β`` (the space's bodies of the subject's sex when known) and on ``α``;
- what the lab knows: a **stature** (the mesh's height, linearised at the current top and bottom
  vertices) and a **body mass** (volume = mass / :data:`BODY_DENSITY`, linearised).

With ``shift_sd`` > 0 each frame's segments may also shift (nuisance parameters solved with the
shape), so the body can grow about where the data put it. Every term is linear in (β, α) and the
shifts for fixed correspondences: each step is one least-squares solve (normal equations in
float64). The caller alternates these steps with re-solving the frames'
poses for the new body (:meth:`torchmocap.pipeline.Pipeline.fit_shape`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch

from torchmocap import names
from torchmocap.body.model import mesh_volume
from torchmocap.render import vertex_normals

BODY_DENSITY = 1010.0
"""kg/m³ of the whole living body, lungs included (about 1.01-1.06 by body fat; the low end, as
anny's closed surface includes the lungs' volume)."""


@dataclass
class ShapeTerms:
    """Weights of :func:`shape_step` (each term's mean squared residual over σ = 1 cm, times its weight)."""

    components: int = 40
    w_ray: float = 1.0
    w_hull: float = 0.2
    w_hull_back: float = 0.0
    w_joint: float = 1.0
    w_prior: float = 0.005
    scale_sd: float = 0.02
    max_distance: float = 0.05
    ray_max_cos: float = 0.3
    ray_window: float = 0.01
    """metres: a ray's vertices are the grazing ones within this of it along the contour."""
    vertices: int = 3000
    hull_points: int = 3000
    stature_sd: float = 0.005
    mass_sd: float = 0.03
    shift_sd: float = 0.02
    """metres: each frame's segments may also shift in the step (a prior of this SD, at ``w_prior``),
    so the body can grow or shrink about where the data put it; 0: the poses stay fixed."""


@dataclass
class ShapeFitConfig(ShapeTerms):
    """``body.shape`` of the run config: :class:`ShapeTerms` and the alternation's sizes."""

    frames: int = 6
    """Frames spread evenly over the valid frames of the first tracking pass."""
    rounds: int = 3
    """Alternations: shape steps with the poses fixed, then the frames' poses re-solved."""
    steps: int = 2
    """Gauss-Newton steps (correspondences found again each step) per round."""
    pose_joint_scale: Optional[float] = 1.0
    """The soft joints' weight (× ``track.terms.w_joint``) when the frames' poses are re-solved
    between rounds (1: the final pass's joints, so the chain term sees the body's own chain);
    None: ``track.refine.joint_scale`` (the first pass's loose joints)."""
    chain: str = "repass"
    """The joints after the fit, with ``track.refine.passes`` > 0: ``repass``: one more loose pass
    with the fitted body (warm-started from the first pass), whose segments' relative motion then
    refines its joints (:func:`~torchmocap.track.functional_joints`); ``offsets``: the first pass's
    functional correction (minus the selected model's joints) added to the fitted body's joints;
    ``none``: the fitted body's own joints."""


@dataclass
class FitData:
    """One frame's observations: hull points (m, 3) and normals, and contour rays (R, 3) x 3, optional."""

    hull: torch.Tensor
    hull_normals: torch.Tensor
    ray_origins: Optional[torch.Tensor] = None
    ray_dirs: Optional[torch.Tensor] = None
    ray_outward: Optional[torch.Tensor] = None
    ray_camera: Optional[torch.Tensor] = None
    """(R,) camera index of each ray (rays of one camera share their origin)."""


@dataclass
class StepInfo:
    cost: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)
    mean_mm: dict = field(default_factory=dict)
    """Each term's mean residual (mm): a data term biased one way shows here."""
    shifts: Optional[torch.Tensor] = None
    """(F, S, 3) the step's segment shifts (metres) with ``shift_sd`` > 0: add them to the poses'
    translations before the next step."""


def _blend(poses: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(F, V, 3, 3) blended rotations and (F, V, 3) translations of linear blend skinning."""
    b = torch.einsum("vs,fsij->fvij", weights, poses[..., :3, :])
    return b[..., :3], b[..., 3]


def _nearest(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.spatial import cKDTree

    d, i = cKDTree(b).query(a)
    return d, i


def _ray_pairs(posed: torch.Tensor, normals: torch.Tensor, origin: torch.Tensor, dirs: torch.Tensor,
               outward: torch.Tensor, terms: ShapeTerms, k: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """Pair one camera's contour rays (origin (3,), dirs and outward (R, 3)) with posed vertices
    (V, 3) that graze them: among the vertices whose normal is within ``ray_max_cos`` of
    perpendicular to their line of sight, the ``k`` nearest each ray in angle (a k-d tree over the
    unit directions from the camera); of those facing the ray's background side, within
    ``max_distance`` of the ray and within ``ray_window`` of it along the contour, the most outward
    one. Returns (vertex indices, ray indices)."""
    from scipy.spatial import cKDTree

    rel = posed - origin
    dist = rel.norm(dim=-1, keepdim=True)
    e = rel / dist
    graze = torch.nonzero((normals * e).sum(-1).abs() < terms.ray_max_cos).flatten()
    if len(graze) == 0:
        return graze, graze
    kk = min(k, len(graze))
    _, nb = cKDTree(e[graze].numpy()).query(dirs.numpy(), k=kk)
    nb = torch.from_numpy(np.asarray(nb).reshape(len(dirs), kk))
    cand = graze[nb]  # (R, kk) nearest first
    rp = posed[cand] - origin  # (R, kk, 3)
    perp = (rp - (rp * dirs[:, None]).sum(-1, keepdim=True) * dirs[:, None]).norm(dim=-1)
    out = (rp * outward[:, None]).sum(-1)  # signed distance outwards of the ray
    along = (rp * torch.linalg.cross(dirs, outward, dim=-1)[:, None]).sum(-1).abs()  # along the contour
    ok = (((normals[cand] * outward[:, None]).sum(-1) > 0) & (perp < terms.max_distance)
          & (along < terms.ray_window))
    # the contour generator is the extremal one: the most outward of the ray's near grazing
    # vertices (the nearest alone is biased inwards: a vertex just inside the contour can be
    # nearer the ray than the contour vertices beside it)
    best = torch.where(ok, out, torch.full_like(out, -float("inf"))).argmax(1)
    ri = torch.nonzero(ok.any(1)).flatten()
    return cand[ri, best[ri]], ri


def shape_step(space, beta: torch.Tensor, alpha: float, poses: torch.Tensor, data: Sequence[FitData],
               terms: ShapeTerms, prior: tuple[torch.Tensor, torch.Tensor], stature: Optional[float] = None,
               mass: Optional[float] = None) -> tuple[torch.Tensor, float, StepInfo]:
    """One Gauss-Newton step in (β, α) (and, with ``shift_sd`` > 0, the segments' shifts) at the
    poses (F, S, 4, 4) of the frames ``data``.

    Returns:
        the new β (k,), the new α and the step's costs per term (before the step) and shifts.
    """
    k = beta.shape[0]
    P = poses.to(torch.float64)
    F = P.shape[0]
    V = space.num_vertices
    B = space.components[:k]
    Bv = B[:, : 3 * V].reshape(k, V, 3)
    Bj = B[:, 3 * V: 3 * V + 3 * names.NUM_JOINTS].reshape(k, names.NUM_JOINTS, 3)
    rest = space.vertices(beta)  # unscaled
    s = 1.0 + alpha
    x = s * rest
    stride = max(1, V // max(terms.vertices, 1))
    idx = torch.arange(0, V, stride)
    A, b = _blend(P, space.skin_weights)
    posed = (A @ x[None, :, :, None]).squeeze(-1) + b  # (F, V, 3)
    normals = vertex_normals(posed, space.faces)
    rows: dict[str, list] = {"ray": [], "hull": [], "hull_back": [], "joint": []}
    res: dict[str, list] = {key: [] for key in rows}
    trows: dict[str, list] = {key: [] for key in rows}  # (frame, (n, S*3) or None) d residual / d shifts
    S = P.shape[1]
    W = space.skin_weights
    free = terms.shift_sd > 0  # each frame's segments may shift too (nuisance parameters)

    def tjac(vi, direction):  # (n, S*3): a segment shift moves a vertex by its skin weight
        return (W[vi][:, :, None] * direction[:, None, :]).reshape(len(vi), S * 3) if free else None

    pr = torch.tensor(names.JOINT_PAIRS)
    Jrest = space.joints(beta)  # unscaled
    jt = None  # d (proximal - distal prediction) / d shifts: +1 on the proximal, -1 on the distal
    if free:
        jt = torch.zeros(len(pr), 3, S, 3, dtype=torch.float64)
        ax = torch.arange(3)
        for jj in range(len(pr)):
            jt[jj, ax, int(pr[jj, 0]), ax] += 1.0
            jt[jj, ax, int(pr[jj, 1]), ax] -= 1.0
        jt = jt.reshape(-1, S * 3)

    def jac(f, vi):  # (n, 3, k+1) d posed / d (β, α) of vertices vi in frame f
        Af = A[f, vi]  # (n, 3, 3)
        jb = s * torch.einsum("nij,knj->nik", Af, Bv[:, vi])
        ja = (Af @ rest[vi, :, None])
        return torch.cat([jb, ja], -1)

    for f, d in enumerate(data):
        pv, nv = posed[f, idx], normals[f, idx]
        q, nq = d.hull.to(torch.float64), d.hull_normals.to(torch.float64)
        if len(q) > terms.hull_points:
            q, nq = q[:: len(q) // terms.hull_points + 1], nq[:: len(q) // terms.hull_points + 1]
        if len(q):
            dist, j = _nearest(pv.numpy(), q.numpy())
            j = torch.from_numpy(j)
            ok = torch.from_numpy(dist < terms.max_distance) & ((nv * nq[j]).sum(-1) > 0.3)
            vi = idx[ok]
            n = nq[j[ok]]
            res["hull"].append((n * (posed[f, vi] - q[j[ok]])).sum(-1))
            rows["hull"].append(torch.einsum("ni,nik->nk", n, jac(f, vi)))
            trows["hull"].append((f, tjac(vi, n)))
            dist, i = _nearest(q.numpy(), pv.numpy())
            i = torch.from_numpy(i)
            ok = torch.from_numpy(dist < terms.max_distance) & ((nv[i] * nq).sum(-1) > 0.3)
            vi = idx[i[ok]]
            n = normals[f, vi]
            res["hull_back"].append((n * (posed[f, vi] - q[ok])).sum(-1))
            rows["hull_back"].append(torch.einsum("ni,nik->nk", n, jac(f, vi)))
            trows["hull_back"].append((f, tjac(vi, n)))
        if d.ray_origins is not None and len(d.ray_origins):
            o, dr, u = (t.to(torch.float64) for t in (d.ray_origins, d.ray_dirs, d.ray_outward))
            cams = d.ray_camera if d.ray_camera is not None else torch.zeros(len(o), dtype=torch.long)
            for c in torch.unique(cams).tolist():
                sel = torch.nonzero(cams == c).flatten()
                vi, ri = _ray_pairs(posed[f], normals[f], o[sel[0]], dr[sel], u[sel], terms)
                if len(vi) == 0:
                    continue
                uu = u[sel[ri]]
                res["ray"].append((uu * (posed[f, vi] - o[sel[ri]])).sum(-1))
                rows["ray"].append(torch.einsum("ni,nik->nk", uu, jac(f, vi)))
                trows["ray"].append((f, tjac(vi, uu)))
        # the chain: the joint as its proximal and distal segments place it
        Rp, Rd = P[f, pr[:, 0], :3, :3], P[f, pr[:, 1], :3, :3]
        tp, td = P[f, pr[:, 0], :3, 3], P[f, pr[:, 1], :3, 3]
        dR = Rp - Rd
        r = (dR @ (s * Jrest)[..., None]).squeeze(-1) + tp - td  # (J, 3)
        jb = s * torch.einsum("jab,kjb->jak", dR, Bj)
        ja = (dR @ Jrest[..., None])
        res["joint"].append(r.reshape(-1))
        rows["joint"].append(torch.cat([jb, ja], -1).reshape(-1, k + 1))
        trows["joint"].append((f, jt))
    sigma2 = 0.01 ** 2
    K1 = k + 1
    D = K1 + (F * S * 3 if free else 0)
    H = torch.zeros(D, D, dtype=torch.float64)
    g = torch.zeros(D, dtype=torch.float64)
    info = StepInfo()
    weights = {"ray": terms.w_ray, "hull": terms.w_hull, "hull_back": terms.w_hull_back, "joint": terms.w_joint}
    for key, w in weights.items():
        if not res[key] or w <= 0:
            continue
        r_all = torch.cat(res[key])
        if len(r_all) == 0:
            continue
        c = w / (len(r_all) * sigma2)
        for r, Jm, (f, Jt) in zip(res[key], rows[key], trows[key]):
            H[:K1, :K1] += c * Jm.T @ Jm
            g[:K1] += c * Jm.T @ r
            if free:
                o = slice(K1 + f * S * 3, K1 + (f + 1) * S * 3)
                H[:K1, o] += c * Jm.T @ Jt
                H[o, :K1] += c * Jt.T @ Jm
                H[o, o] += c * Jt.T @ Jt
                g[o] += c * Jt.T @ r
        info.cost[key] = float(w * (r_all ** 2).mean() / sigma2)
        info.counts[key] = int(len(r_all))
        info.mean_mm[key] = float(1000 * r_all.mean())
    if free:
        H[K1:, K1:] += terms.w_prior / terms.shift_sd ** 2 * torch.eye(D - K1, dtype=torch.float64)
    # priors
    mu, sd = prior
    z = (beta - mu[:k]) / sd[:k]
    H[:k, :k] += terms.w_prior * torch.diag(1.0 / sd[:k] ** 2)
    g[:k] += terms.w_prior * z / sd[:k]
    H[k, k] += terms.w_prior / terms.scale_sd ** 2
    g[k] += terms.w_prior * alpha / terms.scale_sd ** 2
    info.cost["prior"] = float(terms.w_prior * ((z ** 2).sum() + (alpha / terms.scale_sd) ** 2))
    if stature is not None:
        top, bot = int(rest[:, 2].argmax()), int(rest[:, 2].argmin())
        h = s * (rest[top, 2] - rest[bot, 2])
        jrow = torch.cat([s * (Bv[:, top, 2] - Bv[:, bot, 2]), (rest[top, 2] - rest[bot, 2])[None]])
        r = h - stature
        H[:K1, :K1] += torch.outer(jrow, jrow) / terms.stature_sd ** 2
        g[:K1] += jrow * r / terms.stature_sd ** 2
        info.cost["stature"] = float((r / terms.stature_sd) ** 2)
    if mass is not None:
        th = torch.cat([beta, torch.tensor([alpha], dtype=torch.float64)]).requires_grad_(True)
        vol = mesh_volume((1 + th[k]) * space.vertices(th[:k])[None], space.faces)[0]
        (grad,) = torch.autograd.grad(vol, th)
        target = mass / BODY_DENSITY
        rs = float(vol.detach() - target) / (terms.mass_sd * target)
        jrow = grad / (terms.mass_sd * target)
        H[:K1, :K1] += torch.outer(jrow, jrow)
        g[:K1] += jrow * rs
        info.cost["mass"] = rs ** 2
    step = -torch.linalg.solve(H, g)
    if free:
        info.shifts = step[K1:].reshape(F, S, 3)
    return beta + step[:k], float(alpha + step[k]), info


def shape_steps(space, beta: torch.Tensor, alpha: float, poses: torch.Tensor, data: Sequence[FitData],
                terms: ShapeTerms, prior: tuple[torch.Tensor, torch.Tensor], steps: int,
                stature: Optional[float] = None, mass: Optional[float] = None
                ) -> tuple[torch.Tensor, float, torch.Tensor, list[StepInfo]]:
    """``steps`` :func:`shape_step` calls, the segments' shifts of each added to the poses' translations.

    Returns:
        β, α, the shifted poses (F, S, 4, 4) and each step's :class:`StepInfo`.
    """
    infos = []
    poses = poses.to(torch.float64).clone()
    for _ in range(steps):
        beta, alpha, info = shape_step(space, beta, alpha, poses, data, terms, prior, stature=stature, mass=mass)
        if info.shifts is not None:
            poses[..., :3, 3] += info.shifts
        infos.append(info)
    return beta, alpha, poses, infos
