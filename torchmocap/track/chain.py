"""The tracked chain: consistent joint centres from soft-joint poses, and functional joint centres.

- :func:`consistent_chain` (paper, 3.4, post-processing): the soft solution made a consistent
  kinematic chain, each joint at the midpoint of its two segments' predictions.
- :func:`functional_joints`: the joint centres that best explain a tracked sequence (SCoRE), for
  the refinement passes of :meth:`torchmocap.pipeline.Pipeline.track`.
"""
from __future__ import annotations

from typing import Sequence

import roma
import torch

from ..errors import check_shape
from .geometry import joint_predictions, pairs_tensor, segment_centroids

__all__ = ["consistent_chain", "functional_joints"]




def consistent_chain(
    poses: torch.Tensor,
    points: torch.Tensor,
    labels: torch.Tensor,
    joints: torch.Tensor,
    pairs: Sequence[Sequence[int]] | torch.Tensor | None = None,
    joint_weight: float = 100.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Make soft-joint poses a consistent kinematic chain.

    The joint centre is the midpoint of the two segments' predictions (paper, 3.4). Each
    segment's orientation is then re-fitted by one weighted Procrustes
    (:func:`roma.rigid_points_registration`) that maps its rest points to their soft-joint
    positions (total weight 1) and its rest joints to the midpoints (weight ``joint_weight``
    each): the segment points at its joint centres while its twist stays the one the points gave.
    Finally the translations are chained from the root (pelvis) down the tree so that each
    segment's proximal joint lies exactly where its parent predicts it: the chain's joint
    mismatch is zero, and its joints lie close to (not exactly on) the midpoints when the rigid
    model's segment lengths differ from the midpoint distances.

    Args:
        poses: (B, S, 4, 4) soft-joint segment poses.
        points: (M, 3) rest model points.
        labels: (M,) segment of each point.
        joints: (J, 3) rest joints.
        pairs: (J, 2) joint segment pairs; default ``JOINT_PAIRS``.
        joint_weight: weight of each joint relative to all points of a segment together.

    Returns:
        chain poses (B, S, 4, 4) and joint centres (B, J, 3).
    """
    check_shape(poses, ["B", "S", "4", "4"], "poses")
    B, S = poses.shape[:2]
    dev, dt = poses.device, poses.dtype
    pairs_t = pairs_tensor(pairs, dev)
    points, labels, joints = points.to(dev, dt), labels.to(dev), joints.to(dev, dt)
    a_p, a_c = joint_predictions(poses, joints, pairs_t)
    centres = 0.5 * (a_p + a_c)
    if B == 0:
        return poses.clone(), centres
    # Padded per-segment tables: [points of s | joints of s | a small virtual frame].
    counts = torch.bincount(labels, minlength=S)
    order = torch.argsort(labels, stable=True)
    start = torch.cumsum(counts, 0) - counts
    K = int(counts.max()) if labels.numel() else 0
    rank = torch.arange(labels.numel(), device=dev) - start[labels[order]]
    pt_idx = torch.full((S, max(K, 1)), -1, dtype=torch.long, device=dev)
    pt_idx[labels[order], rank] = order
    seg_joints = [[j for j in range(pairs_t.shape[0]) if int(pairs_t[j, 0]) == s or int(pairs_t[j, 1]) == s] for s in range(S)]
    Jm = max(1, max(len(v) for v in seg_joints))
    jt_idx = torch.full((S, Jm), -1, dtype=torch.long, device=dev)
    for s, v in enumerate(seg_joints):
        if v:
            jt_idx[s, : len(v)] = torch.tensor(v, device=dev)
    cen = segment_centroids(points, labels, S)
    frame = torch.cat([torch.zeros(1, 3, dtype=dt, device=dev), 0.1 * torch.eye(3, dtype=dt, device=dev)])
    virt = cen[:, None, :] + frame[None]  # (S, 4, 3)
    src = torch.cat([points[pt_idx.clamp(min=0)], joints[jt_idx.clamp(min=0)], virt], 1)  # (S, K', 3)
    w_pt = (pt_idx >= 0).to(dt) / counts.clamp(min=1).to(dt)[:, None]
    w_jt = (jt_idx >= 0).to(dt) * joint_weight
    w_vt = torch.full((S, 4), 1e-3, dtype=dt, device=dev)
    wts = torch.cat([w_pt, w_jt, w_vt], 1)
    # Targets: own predictions for points / virtual frame, midpoints for joints.
    R, t = poses[..., :3, :3], poses[..., :3, 3]
    own = torch.einsum("bsij,skj->bski", R, src) + t[:, :, None, :]
    mid = centres[:, jt_idx.clamp(min=0)]  # (B, S, Jm, 3)
    n_pt = pt_idx.shape[1]
    tgt = own.clone()
    tgt[:, :, n_pt:n_pt + Jm] = torch.where((jt_idx >= 0)[None, :, :, None], mid, own[:, :, n_pt:n_pt + Jm])
    Rn, tn = roma.rigid_points_registration(
        src[None].expand(B, -1, -1, -1).reshape(B * S, -1, 3).to(torch.float64),
        tgt.reshape(B * S, -1, 3).to(torch.float64),
        weights=wts[None].expand(B, -1, -1).reshape(B * S, -1).to(torch.float64),
    )
    Rn = Rn.reshape(B, S, 3, 3).to(dt)
    tn = tn.reshape(B, S, 3).to(dt).clone()
    # Chain the translations from the root: each segment's proximal joint sits exactly where its
    # parent puts it, so the two predictions of every joint coincide.
    parent_joint = {int(pairs_t[j, 1]): (int(pairs_t[j, 0]), j) for j in range(pairs_t.shape[0])}
    for s in _tree_order(pairs_t, S):
        if s in parent_joint:
            p, j = parent_joint[s]
            q = joints[j]
            tn[:, s] = Rn[:, p] @ q + tn[:, p] - Rn[:, s] @ q
    out = torch.zeros_like(poses)
    out[..., :3, :3] = Rn
    out[..., :3, 3] = tn
    out[..., 3, 3] = 1
    return out, centres


def _tree_order(pairs: torch.Tensor, S: int) -> list[int]:
    """Segments ordered so that every parent precedes its children (roots first)."""
    children: dict[int, list[int]] = {}
    child_set = set()
    for p, c in pairs.tolist():
        children.setdefault(p, []).append(c)
        child_set.add(c)
    order = [s for s in range(S) if s not in child_set]
    i = 0
    while i < len(order):
        order.extend(children.get(order[i], []))
        i += 1
    return order


def functional_joints(
    poses: torch.Tensor,
    joints: torch.Tensor,
    valid: torch.Tensor | None = None,
    prior_weight: float = 0.3,
    pairs: Sequence[Sequence[int]] | torch.Tensor | None = None,
) -> torch.Tensor:
    """Joint centres that best explain a tracked sequence (symmetrical centre of rotation, SCoRE).

    For each joint, the points ``c_p`` (in the proximal segment's rest coordinates) and ``c_d``
    (in the distal's) minimise ``Σ_t |T_p(t) c_p − T_d(t) c_d|²`` over the valid frames, plus
    ``prior_weight² · T · (|c_p − q|² + |c_d − q|²)`` towards the model's joint ``q``, which fixes
    the directions the motion does not determine (the axis of a hinge, a joint that hardly
    moves). The new joint is their midpoint. With soft joints the tracked segments follow the
    data, so their relative motion reveals where the subject's joints really are (Ehrig et al.,
    J. Biomech. 2006), a kinematic chain that no repository model has exactly.

    Args:
        poses: (T, S, 4, 4) tracked world-from-rest segment poses (the soft ones).
        joints: (J, 3) the model's rest joints q.
        valid: (T,) bool frames to use (default all).
        prior_weight: the regularisation weight above (dimensionless).
        pairs: (J, 2) proximal/distal segments (default ``names.JOINT_PAIRS``).

    Returns:
        (J, 3) refined rest joints, in the dtype of ``joints``.
    """
    check_shape(poses, ["T", "S", "4", "4"], "poses")
    pr = pairs_tensor(pairs, poses.device)
    P = poses.to(torch.float64)
    if valid is not None:
        P = P[valid.to(P.device)]
    T = P.shape[0]
    q = joints.to(torch.float64)
    if T < 2:
        return joints.clone()
    Rp, tp = P[:, pr[:, 0], :3, :3], P[:, pr[:, 0], :3, 3]  # (T, J, 3, 3), (T, J, 3)
    Rd, td = P[:, pr[:, 1], :3, :3], P[:, pr[:, 1], :3, 3]
    A = torch.cat([Rp, -Rd], -1).permute(1, 0, 2, 3).reshape(pr.shape[0], 3 * T, 6)  # (J, 3T, 6)
    b = (td - tp).permute(1, 0, 2).reshape(pr.shape[0], 3 * T)
    lam2 = prior_weight ** 2 * T
    eye6 = torch.eye(6, dtype=torch.float64, device=P.device)
    AtA = A.transpose(1, 2) @ A + lam2 * eye6
    Atb = (A.transpose(1, 2) @ b.unsqueeze(-1)).squeeze(-1) + lam2 * torch.cat([q, q], -1)
    c = torch.linalg.solve(AtA, Atb)  # (J, 6)
    out = 0.5 * (c[:, :3] + c[:, 3:])
    return out.to(joints.dtype)