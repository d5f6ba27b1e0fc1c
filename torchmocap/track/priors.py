"""Soft hinges and joint limits: priors on the relative rotation of two segments, for the articulated ICP.

A knee turns mostly about one axis (flexion), but the surface of a thigh and a shank, nearly
cylinders, says little about their twist about the long axis: a tracker left alone turns the shank
against the thigh (spurious axial rotation) and that leaks into the frontal-plane angle. A soft
hinge ties the two segments' images of the joint's flexion axis ``a`` (rest coordinates)::

    K = sum_k w_k ||R_p a_k - R_c a_k||^2

which is zero for any rotation about ``a`` (flexion, free) and grows as ``4 sin^2(phi / 2)`` with
the angle ``phi`` by which the axis is turned away (ab/adduction and axial rotation, held). It is
the rotational sibling of the paper's soft joint term and enters the Gauss–Newton system the same
way: with the increments of :func:`torchmocap.track.icp.apply_increment` (left-multiplied rotations
``R <- exp(dr) R``), ``d(R a) = -[R a]_x dr``.

Joint limits are one-sided: ``L = sum_l w_l max(0, c_l - (R_p a_l) . (R_d b_l))^2``. With ``a`` the
proximal segment's anterior axis (times the joint's flexion sign) and ``b`` the distal segment's
long axis, the dot product is the sine of the flexion angle, so a knee or elbow bent the wrong
way (over-extended past ``asin(c)``) costs and any flexion above costs nothing.
"""
from __future__ import annotations

import torch

from ..errors import check_shape

__all__ = ["hinge_terms", "hinge_cost", "hinge_angles", "limit_cost", "limit_terms"]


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
    and the cost (B,), float64, in the parameterisation of :func:`torchmocap.track.icp.apply_increment`
    (per segment ``(dr, dt)``; the hinge touches only the rotations). The solver's own path
    (``torchmocap.track.icp._hinge_eq``), here on a model without points or joints.

    Args: as :func:`hinge_cost`.
    """
    from .icp import _hinge_eq

    check_shape(poses, ["B", "S", "4", "4"], "poses")
    check_shape(pairs, ["K", "2"], "pairs")
    check_shape(axes, [str(pairs.shape[0]), "3"], "axes")
    m = _bare_model(poses, hinges=(pairs, axes, weights))
    return _hinge_eq(m, m.pose(poses.to(torch.float64)))


def _bare_model(poses: torch.Tensor, **terms):
    """The solver's ``torchmocap.track.icp._Model`` without points or joints, for ``poses``' segment
    count and device, carrying only ``terms`` (``hinges=`` / ``limits=``: long pairs first, the
    rest cast to float64)."""
    from .icp import _Model

    f64 = torch.float64
    dev = poses.device
    none = torch.zeros(0, 3, dtype=f64, device=dev)
    no_pairs = torch.zeros(0, 2, dtype=torch.long, device=dev)
    cast = {k: (v[0].to(dev), *(x.to(device=dev, dtype=f64) for x in v[1:])) for k, v in terms.items()}
    return _Model(none, torch.zeros(0, dtype=torch.long, device=dev), none, no_pairs,
                  torch.zeros(0, dtype=f64, device=dev), torch.zeros(poses.shape[1], 3, dtype=f64, device=dev),
                  poses.shape[1], **cast)


def hinge_angles(poses: torch.Tensor, pairs: torch.Tensor, axes: torch.Tensor) -> torch.Tensor:
    """The angle (B, K) radians by which each hinge's axis is turned between its two segments
    (0 for a pure rotation about the axis)."""
    u_p, u_c = _images(poses, pairs, axes)
    cos = (u_p * u_c).sum(-1) / (u_p.norm(dim=-1) * u_c.norm(dim=-1))
    return torch.arccos(cos.clamp(-1.0, 1.0))


def limit_cost(poses: torch.Tensor, pairs: torch.Tensor, axes_p: torch.Tensor, axes_d: torch.Tensor,
               bounds: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The one-sided joint-limit term (B,) at ``poses``::

        L = sum_l w_l max(0, c_l - (R_p a_l) . (R_d b_l))^2

    With ``a`` the proximal segment's anterior axis and ``b`` the distal segment's long axis, the
    dot product is the sine of the flexion angle (up to the joint's flexion sign), so the term
    is zero above a minimal flexion ``asin(c)`` and grows below it: a knee or an elbow that
    over-extends (``Pipeline.limits`` builds these from the config).

    Args:
        poses: (B, S, 4, 4) world-from-rest segment poses.
        pairs: (L, 2) long (proximal, distal) segments.
        axes_p: (L, 3) unit axes a in rest coordinates (turned by the proximal segment).
        axes_d: (L, 3) unit axes b in rest coordinates (turned by the distal segment).
        bounds: (L,) c.
        weights: (L,) w >= 0.

    Returns:
        (B,) in the dtype of ``poses``.
    """
    dt = poses.dtype
    up = torch.einsum("blij,lj->bli", poses[:, pairs[:, 0], :3, :3], axes_p.to(dt))
    ud = torch.einsum("blij,lj->bli", poses[:, pairs[:, 1], :3, :3], axes_d.to(dt))
    r = (bounds.to(dt) - (up * ud).sum(-1)).clamp(min=0)
    return (weights.to(dt) * r * r).sum(-1)


def limit_terms(poses: torch.Tensor, pairs: torch.Tensor, axes_p: torch.Tensor, axes_d: torch.Tensor,
                bounds: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss–Newton contributions of :func:`limit_cost`: ``J^T J`` (B, 6S, 6S), ``J^T r`` (B, 6S)
    and the cost (B,), float64 (the solver's own path, ``torchmocap.track.icp._limit_eq``, on a model
    without points or joints). Args: as :func:`limit_cost`."""
    from .icp import _limit_eq

    check_shape(poses, ["B", "S", "4", "4"], "poses")
    check_shape(pairs, ["L", "2"], "pairs")
    m = _bare_model(poses, limits=(pairs, axes_p, axes_d, bounds, weights))
    return _limit_eq(m, m.pose(poses.to(torch.float64)))
