"""A procedural articulated body (one ellipsoid per segment) and its forward kinematics.

Test and benchmark tooling: the analytic body that the tracker's own tests and
``scripts/bench_icp.py`` fit, with exactly known joints. The product's body models are
:class:`torchmocap.body.ArticulatedModel` (built from anny).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ..errors import check_shape
from ..names import SEGMENT_PARENT

__all__ = ["ProceduralBody", "procedural_body", "procedural_ellipsoids", "forward_kinematics"]


class ProceduralBody(NamedTuple):
    """A body model made of one ellipsoid per segment.

    Attributes:
        points: (M, 3) rest surface points (standing at the origin, facing +X, Z up).
        labels: (M,) long segment of each point.
        normals: (M, 3) outward unit normals.
        joints: (J, 3) rest joint locations.
    """

    points: torch.Tensor
    labels: torch.Tensor
    normals: torch.Tensor
    joints: torch.Tensor


# Rest joints of a 1.75 m subject in an A-pose (metres; x forward, y the subject's left, z up).
_REST_JOINTS = {
    "lumbar": (0.0, 0.0, 1.05),
    "neck": (0.0, 0.0, 1.45),
    "left_shoulder": (0.0, 0.18, 1.42),
    "left_elbow": (0.0, 0.38, 1.22),
    "left_wrist": (0.0, 0.56, 1.04),
    "right_shoulder": (0.0, -0.18, 1.42),
    "right_elbow": (0.0, -0.38, 1.22),
    "right_wrist": (0.0, -0.56, 1.04),
    "left_hip": (0.0, 0.09, 0.92),
    "left_knee": (0.0, 0.10, 0.50),
    "left_ankle": (0.0, 0.10, 0.09),
    "right_hip": (0.0, -0.09, 0.92),
    "right_knee": (0.0, -0.10, 0.50),
    "right_ankle": (0.0, -0.10, 0.09),
}
# Per segment: (start, end, (forward half-width, side half-width)); the ellipsoid spans start-end.
_SEGMENT_SHAPES = {
    "pelvis": ((0.0, 0.0, 0.86), (0.0, 0.0, 1.07), (0.11, 0.17)),
    "trunk": ((0.0, 0.0, 1.02), (0.0, 0.0, 1.47), (0.12, 0.19)),
    "head": ((0.0, 0.0, 1.45), (0.0, 0.0, 1.74), (0.10, 0.085)),
    "left_upper_arm": ("left_shoulder", "left_elbow", (0.06, 0.035)),
    "left_forearm": ("left_elbow", "left_wrist", (0.05, 0.025)),
    "left_hand": ("left_wrist", (0.0, 0.63, 0.97), (0.02, 0.045)),
    "right_upper_arm": ("right_shoulder", "right_elbow", (0.06, 0.035)),
    "right_forearm": ("right_elbow", "right_wrist", (0.05, 0.025)),
    "right_hand": ("right_wrist", (0.0, -0.63, 0.97), (0.02, 0.045)),
    "left_thigh": ("left_hip", "left_knee", (0.09, 0.06)),
    "left_shank": ("left_knee", "left_ankle", (0.065, 0.04)),
    "left_foot": ((-0.04, 0.10, 0.06), (0.20, 0.10, 0.02), (0.035, 0.05)),
    "right_thigh": ("right_hip", "right_knee", (0.09, 0.06)),
    "right_shank": ("right_knee", "right_ankle", (0.065, 0.04)),
    "right_foot": ((-0.04, -0.10, 0.06), (0.20, -0.10, 0.02), (0.035, 0.05)),
}


def procedural_ellipsoids(dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The rest-pose ellipsoids of :func:`procedural_body` (scale 1), one per segment.

    Returns:
        centres (S, 3), rotations (S, 3, 3) (columns: forward, side, long axis) and semi-axes
        (S, 3) along those columns; a point x is inside segment s's ellipsoid when
        ``|((x - c_s) @ R_s) / semi_s| < 1``.
    """
    from torchmocap.names import SEGMENTS

    f64 = torch.float64

    def pt(v):
        return torch.tensor(_REST_JOINTS[v] if isinstance(v, str) else v, dtype=f64)

    cs, Rs, sms = [], [], []
    for s in SEGMENTS:
        a, b, (wf, ws) = _SEGMENT_SHAPES[s]
        a, b = pt(a), pt(b)
        axis = b - a
        half = 0.5 * float(axis.norm())
        u = axis / axis.norm()
        ref = torch.tensor([1.0, 0.0, 0.0], dtype=f64)
        if abs(float(u @ ref)) > 0.9:
            ref = torch.tensor([0.0, 0.0, 1.0], dtype=f64)
        fdir = ref - (ref @ u) * u
        fdir = fdir / fdir.norm()
        sdir = torch.linalg.cross(u, fdir)
        Rs.append(torch.stack([fdir, sdir, u], 1))  # columns: forward, side, long axis
        sms.append(torch.tensor([wf, ws, half], dtype=f64))
        cs.append(0.5 * (a + b))
    return torch.stack(cs).to(dtype), torch.stack(Rs).to(dtype), torch.stack(sms).to(dtype)


def procedural_body(
    num_points: int = 3000,
    seed: int = 0,
    scale: float = 1.0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> ProceduralBody:
    """A 15-segment ellipsoid body with plausible joints, for tests and benchmarks.

    Each segment is an ellipsoid whose long axis runs between its two ends and whose cross
    section is elliptical (no rotational symmetry about the long axis). Points are spread over
    the segments in proportion to their approximate areas; points inside another segment's
    ellipsoid are dropped, so the sample is close to the union's outer surface (M is slightly
    below ``num_points``).

    Args:
        num_points: points drawn before the hidden ones are dropped.
        seed: random seed (different seeds give different samples of the same surface).
        scale: uniform scale about the origin (the floor point under the pelvis).
        dtype, device: of the returned tensors.

    Returns:
        :class:`ProceduralBody`.
    """
    from torchmocap.names import JOINTS

    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    jts = torch.tensor([_REST_JOINTS[j] for j in JOINTS], dtype=f64)
    cs, Rs, sms = procedural_ellipsoids()
    frames = list(zip(cs, Rs, sms))
    areas = torch.tensor([float(4 * math.pi * ((sm[0] * sm[1]) ** 1.6 + (sm[0] * sm[2]) ** 1.6 + (sm[1] * sm[2]) ** 1.6) / 3) ** (1 / 1.6) for _, _, sm in frames])
    n_seg = torch.round(areas / areas.sum() * num_points).long().clamp(min=20)
    P, N, Lb = [], [], []
    for s, (c, Rl, sm) in enumerate(frames):
        v = torch.randn(int(n_seg[s]), 3, generator=gen, dtype=f64)
        v = v / v.norm(dim=1, keepdim=True)
        loc = v * sm
        nrm = loc / sm**2
        nrm = nrm / nrm.norm(dim=1, keepdim=True)
        P.append(loc @ Rl.T + c)
        N.append(nrm @ Rl.T)
        Lb.append(torch.full((loc.shape[0],), s, dtype=torch.long))
    P, N, Lb = torch.cat(P), torch.cat(N), torch.cat(Lb)
    keep = torch.ones(P.shape[0], dtype=torch.bool)
    for s, (c, Rl, sm) in enumerate(frames):
        inside = ((((P - c) @ Rl) / sm) ** 2).sum(1) < 0.98
        keep &= ~(inside & (Lb != s))
    P, N, Lb = P[keep] * scale, N[keep], Lb[keep]
    return ProceduralBody(
        points=P.to(device=device, dtype=dtype),
        labels=Lb.to(device),
        normals=N.to(device=device, dtype=dtype),
        joints=(jts * scale).to(device=device, dtype=dtype),
    )


def forward_kinematics(
    local_rotations: torch.Tensor,
    root_translation: torch.Tensor,
    joints: torch.Tensor,
    root_pivot: torch.Tensor | None = None,
) -> torch.Tensor:
    """Segment poses of an articulated chain whose segments turn about their rest joints.

    Every segment s rotates by ``local_rotations[:, s]`` about its joint with the parent
    (expressed in the parent's rest frame); the root turns about ``root_pivot`` and is then
    translated. Predictions of each joint by its two segments agree exactly.

    Args:
        local_rotations: (B, S, 3, 3) rotation of each segment relative to its parent.
        root_translation: (B, 3) translation of the root after its rotation.
        joints: (J, 3) rest joints, ordered as ``names.JOINTS``.
        root_pivot: (3,) point the root turns about; default the first joint (lumbar).

    Returns:
        (B, S, 4, 4) world-from-rest poses.
    """
    from torchmocap.names import SEGMENT_JOINT

    check_shape(local_rotations, ["B", "S", "3", "3"], "local_rotations")
    B, S = local_rotations.shape[:2]
    dt, dev = local_rotations.dtype, local_rotations.device
    joints = joints.to(dev, dt)
    piv = joints[0] if root_pivot is None else root_pivot.to(dev, dt)
    eye = torch.eye(4, dtype=dt, device=dev)
    poses: list[torch.Tensor] = [None] * S  # type: ignore[list-item]
    for s in range(S):
        R = local_rotations[:, s]
        q = piv if SEGMENT_PARENT[s] < 0 else joints[SEGMENT_JOINT[s]]
        loc = eye.expand(B, 4, 4).clone()
        loc[:, :3, :3] = R
        loc[:, :3, 3] = q - R @ q
        if SEGMENT_PARENT[s] < 0:
            loc[:, :3, 3] += root_translation.to(dt)
            poses[s] = loc
        else:
            poses[s] = poses[SEGMENT_PARENT[s]] @ loc
    return torch.stack(poses, 1)

