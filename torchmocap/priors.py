"""Soft hinges: priors on the relative rotation of two segments, for the articulated ICP.

A knee turns mostly about one axis (flexion), but the surface of a thigh and a shank, nearly
cylinders, says little about their twist about the long axis: a tracker left alone turns the shank
against the thigh (spurious axial rotation) and that leaks into the frontal-plane angle. A soft
hinge ties the two segments' images of the joint's flexion axis ``a`` (rest coordinates)::

    K = sum_k w_k ||R_p a_k - R_c a_k||^2

which is zero for any rotation about ``a`` (flexion, free) and grows as ``4 sin^2(phi / 2)`` with
the angle ``phi`` by which the axis is turned away (ab/adduction and axial rotation, held). It is
the rotational sibling of the paper's soft joint term and enters the Gauss–Newton system the same
way: with the increments of :func:`torchmocap.icp.apply_increment` (left-multiplied rotations
``R <- exp(dr) R``), ``d(R a) = -[R a]_x dr``.
"""
from __future__ import annotations

import torch

from .errors import check_shape

__all__ = ["hinge_terms", "hinge_cost", "hinge_angles"]


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    return torch.stack([torch.stack([z, -v[..., 2], v[..., 1]], -1),
                        torch.stack([v[..., 2], z, -v[..., 0]], -1),
                        torch.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _images(poses: torch.Tensor, pairs: torch.Tensor, axes: torch.Tensor):
    a = axes.to(poses.dtype)
    u_p = torch.einsum("bkij,kj->bki", poses[:, pairs[:, 0], :3, :3], a)
    u_c = torch.einsum("bkij,kj->bki", poses[:, pairs[:, 1], :3, :3], a)
    return u_p, u_c


def hinge_cost(poses: torch.Tensor, pairs: torch.Tensor, axes: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The hinge term K (B,) at ``poses``.

    Args:
        poses: (B, S, 4, 4) world-from-rest segment poses.
        pairs: (K, 2) long (proximal, distal) segment of each hinge.
        axes: (K, 3) unit hinge axes in rest coordinates.
        weights: (K,) weights w_k >= 0.

    Returns:
        (B,) in the dtype of ``poses``.
    """
    u_p, u_c = _images(poses, pairs, axes)
    return (weights.to(poses.dtype) * ((u_p - u_c) ** 2).sum(-1)).sum(-1)


def hinge_terms(poses: torch.Tensor, pairs: torch.Tensor, axes: torch.Tensor,
                weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss–Newton contributions of the hinge term: ``J^T J`` (B, 6S, 6S), ``J^T r`` (B, 6S)
    and the cost (B,), float64, in the parameterisation of :func:`torchmocap.icp.apply_increment`
    (per segment ``(dr, dt)``; the hinge touches only the rotations).

    Args: as :func:`hinge_cost`.
    """
    check_shape(poses, ["B", "S", "4", "4"], "poses")
    check_shape(pairs, ["K", "2"], "pairs")
    check_shape(axes, [str(pairs.shape[0]), "3"], "axes")
    B, S = poses.shape[:2]
    K = pairs.shape[0]
    f64 = torch.float64
    P = poses.to(f64)
    u_p, u_c = _images(P, pairs, axes.to(f64))
    r = u_p - u_c  # (B, K, 3)
    w = weights.to(device=P.device, dtype=f64)[None, :, None, None]
    Jp = -_skew(u_p)  # d r / d dr_p
    Jc = _skew(u_c)  # d r / d dr_c
    blocks = torch.zeros(B, S, S, 3, 3, dtype=f64, device=P.device)
    g = torch.zeros(B, S, 3, dtype=f64, device=P.device)
    Bi = torch.arange(B, device=P.device)[:, None].expand(B, K)
    p, c = pairs[:, 0][None].expand(B, K), pairs[:, 1][None].expand(B, K)
    Jpt, Jct = Jp.transpose(-1, -2), Jc.transpose(-1, -2)
    blocks.index_put_((Bi, p, p), w * Jpt @ Jp, accumulate=True)
    blocks.index_put_((Bi, c, c), w * Jct @ Jc, accumulate=True)
    blocks.index_put_((Bi, p, c), w * Jpt @ Jc, accumulate=True)
    blocks.index_put_((Bi, c, p), w * Jct @ Jp, accumulate=True)
    g.index_put_((Bi, p), (w * Jpt @ r[..., None])[..., 0], accumulate=True)
    g.index_put_((Bi, c), (w * Jct @ r[..., None])[..., 0], accumulate=True)
    full = torch.zeros(B, S, S, 6, 6, dtype=f64, device=P.device)
    full[..., :3, :3] = blocks
    G = torch.zeros(B, S, 6, dtype=f64, device=P.device)
    G[..., :3] = g
    cost = (w[..., 0, 0] * (r * r).sum(-1)).sum(-1)
    return full.permute(0, 1, 3, 2, 4).reshape(B, 6 * S, 6 * S), G.reshape(B, 6 * S), cost


def hinge_angles(poses: torch.Tensor, pairs: torch.Tensor, axes: torch.Tensor) -> torch.Tensor:
    """The angle (B, K) radians by which each hinge's axis is turned between its two segments
    (0 for a pure rotation about the axis)."""
    u_p, u_c = _images(poses, pairs, axes)
    cos = (u_p * u_c).sum(-1) / (u_p.norm(dim=-1) * u_c.norm(dim=-1))
    return torch.arccos(cos.clamp(-1.0, 1.0))
