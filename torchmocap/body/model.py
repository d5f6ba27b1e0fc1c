"""The articulated body model: a labelled, skinned mesh with 15 segments and 14 joints.

Pure tensor functions (:func:`rigid_transform`, :func:`lbs`, :func:`forward_kinematics`,
:func:`mesh_volume`, :func:`sample_surface`) do the work; :class:`ArticulatedModel` is a thin
``nn.Module`` that holds one subject's assets as buffers, so ``.to(device, dtype)`` moves them all.

Convention:
    World frame Z up, metres, the floor at z = 0. In the rest pose the subject stands on the floor
    **facing +X**, with the subject's **left along +Y** (so a segment's anatomical frame in the
    rest pose is close to the world axes), the hip midpoint above the world origin (x = y = 0).
    The rest pose is anny's (MakeHuman's) rest pose: legs straight, arms abducted ~45° (an
    "A-pose") with slightly flexed elbows.

    A segment pose is a (4, 4) world-from-rest rigid transform: a point ``x`` of the rest-pose
    model goes to ``R x + t``. Poses of all segments are (..., S, 4, 4), S = 15, in the order of
    :data:`torchmocap.names.SEGMENTS`; joints are (J, 3), J = 14, in the order of
    :data:`torchmocap.names.JOINTS`.
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import nn

from torchmocap import names
from torchmocap.errors import ShapeError, check_shape

__all__ = [
    "ArticulatedModel",
    "rigid_transform",
    "lbs",
    "local_transforms",
    "forward_kinematics",
    "forward_kinematics_loop",
    "mesh_volume",
    "stature",
    "sample_surface",
    "posed_joints",
]


def _apply(transforms: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``R x + t`` for (..., 4, 4) transforms and (..., 3) points (broadcast)."""
    return (transforms[..., :3, :3] @ points.unsqueeze(-1)).squeeze(-1) + transforms[..., :3, 3]


def posed_joints(transforms: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """Joint centres moved with their distal segment.

    Args:
        transforms: (..., S, 4, 4) world-from-rest poses.
        joints: (..., J, 3) rest joint centres.

    Returns:
        (..., J, 3).
    """
    distal = torch.tensor([c for (_, c) in names.JOINT_PAIRS], device=transforms.device)
    return _apply(transforms.index_select(-3, distal), joints)


def rigid_transform(
    transforms: torch.Tensor, points: torch.Tensor, labels: torch.Tensor
) -> torch.Tensor:
    """Move each point rigidly with the segment it is labelled with.

    Args:
        transforms: (..., S, 4, 4) world-from-rest segment poses.
        points: (N, 3) rest-pose points, or (..., N, 3) with the same leading dimensions.
        labels: (N,) segment index of each point (int64), in [0, S).

    Returns:
        (..., N, 3) posed points.
    """
    check_shape(transforms, ["*", "S", "4", "4"], "transforms")
    check_shape(points, ["*", "N", "3"], "points")
    check_shape(labels, ["N"], "labels")
    if labels.shape[0] != points.shape[-2]:
        raise ShapeError(
            f"labels: expected one label per point ({points.shape[-2]}), got {labels.shape[0]}"
        )
    if labels.numel() and int(labels.max()) >= transforms.shape[-3]:
        raise ValueError(f"labels: segment index {int(labels.max())} out of range for "
                         f"{transforms.shape[-3]} transforms")
    per_point = transforms.index_select(-3, labels.long())  # (..., N, 4, 4)
    return _apply(per_point, points)


def lbs(transforms: torch.Tensor, points: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning: ``x' = Σ_s w[v, s] (R_s x + t_s)``.

    Args:
        transforms: (..., S, 4, 4) world-from-rest segment poses.
        points: (V, 3) rest-pose points.
        weights: (V, S) skin weights; rows should sum to 1.

    Returns:
        (..., V, 3) skinned points.
    """
    check_shape(transforms, ["*", "S", "4", "4"], "transforms")
    check_shape(points, ["V", "3"], "points")
    check_shape(weights, ["V", str(transforms.shape[-3])], "weights")
    if weights.shape[0] != points.shape[0]:
        raise ShapeError(
            f"weights: expected one row per point ({points.shape[0]}), got {weights.shape[0]}"
        )
    weights = weights.to(transforms.dtype)
    # Blend the (3, 4) transforms per point, (..., V, 3, 4), then apply them.
    blended = torch.einsum("vs,...sij->...vij", weights, transforms[..., :3, :])
    return (blended[..., :3] @ points.to(transforms.dtype).unsqueeze(-1)).squeeze(-1) \
        + blended[..., 3]


def local_transforms(
    local_rotations: torch.Tensor,
    root_translation: torch.Tensor,
    rest_frames: torch.Tensor,
) -> torch.Tensor:
    """Each segment's transform relative to its parent, from rotations in anatomical frames.

    ``L_s = F_s · [R_s | 0] · F_s⁻¹`` rotates the segment about the origin of its rest anatomical
    frame ``F_s`` (its proximal joint), with ``R_s`` expressed in the axes of ``F_s``; the root
    also gets ``root_translation`` in front: ``L_0 = Trans(root_translation) · F_0 R_0 F_0⁻¹``.

    Args:
        local_rotations: (..., S, 3, 3) rotations.
        root_translation: (..., 3) displacement of the root (pelvis) origin, metres.
        rest_frames: (S, 4, 4) rest anatomical frames (rigid).

    Returns:
        (..., S, 4, 4) local transforms.
    """
    check_shape(local_rotations, ["*", "S", "3", "3"], "local_rotations")
    check_shape(root_translation, ["*", "3"], "root_translation")
    check_shape(rest_frames, [str(local_rotations.shape[-3]), "4", "4"], "rest_frames")
    frame_rot = rest_frames[:, :3, :3].to(local_rotations.dtype)
    origin = rest_frames[:, :3, 3].to(local_rotations.dtype)
    # R' = F R F^T ; t' = c - R' c, c = frame origin.
    rot = frame_rot @ local_rotations @ frame_rot.transpose(-1, -2)
    trans = origin - (rot @ origin.unsqueeze(-1)).squeeze(-1)
    batch = torch.broadcast_shapes(local_rotations.shape[:-3], root_translation.shape[:-1])
    rot = rot.expand(*batch, *rot.shape[-3:])
    trans = trans.expand(*batch, *trans.shape[-2:]).clone()
    trans[..., 0, :] = trans[..., 0, :] + root_translation.expand(*batch, 3)
    out = torch.zeros(*batch, rot.shape[-3], 4, 4, dtype=rot.dtype, device=rot.device)
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1.0
    return out


def _depth_levels(parents: Sequence[int]) -> list[list[int]]:
    depth = []
    for s in range(len(parents)):
        d, p = 0, parents[s]
        while p >= 0:
            d, p = d + 1, parents[p]
        depth.append(d)
    return [[s for s in range(len(parents)) if depth[s] == d] for d in range(max(depth) + 1)]


def forward_kinematics(
    local_rotations: torch.Tensor,
    root_translation: torch.Tensor,
    rest_frames: torch.Tensor,
    parents: Sequence[int] = names.SEGMENT_PARENT,
) -> torch.Tensor:
    """World-from-rest segment poses from local rotations, vectorised by tree depth.

    ``T_s = T_parent(s) · L_s`` with ``L_s`` from :func:`local_transforms`. All segments of one
    depth of the tree (``names.SEGMENT_DEPTH``) are composed in one batched product, so the
    Python loop runs over the 5 depths, not the 15 segments. Identity rotations and a zero
    translation give identity poses (the rest pose).

    Args:
        local_rotations: (..., S, 3, 3) rotation of each segment relative to its parent, in the
            axes of its rest anatomical frame, about its proximal joint.
        root_translation: (..., 3) displacement of the pelvis origin, metres.
        rest_frames: (S, 4, 4) rest anatomical frames.
        parents: (S,) parent index of each segment, -1 for the root (index 0).

    Returns:
        (..., S, 4, 4) world-from-rest poses.
    """
    local = local_transforms(local_rotations, root_translation, rest_frames)
    levels = _depth_levels(parents)
    world = [None] * local.shape[-3]
    root = levels[0]
    if root != [0]:
        raise ValueError(f"parents: expected a single root at index 0, got roots {root}")
    world[0] = local[..., 0, :, :]
    for level in levels[1:]:
        idx = torch.tensor(level, device=local.device)
        parent_poses = torch.stack([world[parents[s]] for s in level], dim=-3)
        poses = parent_poses @ local.index_select(-3, idx)
        for k, s in enumerate(level):
            world[s] = poses[..., k, :, :]
    return torch.stack(world, dim=-3)


def forward_kinematics_loop(
    local_rotations: torch.Tensor,
    root_translation: torch.Tensor,
    rest_frames: torch.Tensor,
    parents: Sequence[int] = names.SEGMENT_PARENT,
) -> torch.Tensor:
    """Plain per-segment loop reference of :func:`forward_kinematics` (same arguments)."""
    batch = torch.broadcast_shapes(local_rotations.shape[:-3], root_translation.shape[:-1])
    out = []
    for s in range(len(parents)):
        F = rest_frames[s].to(local_rotations.dtype)
        R = torch.eye(4, dtype=local_rotations.dtype, device=local_rotations.device).expand(
            *batch, 4, 4
        ).clone()
        R[..., :3, :3] = local_rotations[..., s, :, :]
        L = F @ R @ torch.linalg.inv(F)
        if parents[s] < 0:
            L = L.clone()
            L[..., :3, 3] = L[..., :3, 3] + root_translation
            out.append(L)
        else:
            out.append(out[parents[s]] @ L)
    return torch.stack(out, dim=-3)


def mesh_volume(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Signed volume of a closed triangle mesh (divergence theorem), positive if outward-facing.

    Args:
        vertices: (..., V, 3).
        faces: (F, 3) vertex indices.

    Returns:
        (...) volume in cubic metres.
    """
    check_shape(vertices, ["*", "V", "3"], "vertices")
    check_shape(faces, ["F", "3"], "faces")
    f = faces.long()
    a = vertices[..., f[:, 0], :]
    b = vertices[..., f[:, 1], :]
    c = vertices[..., f[:, 2], :]
    return (torch.linalg.cross(a, b, dim=-1) * c).sum(-1).sum(-1) / 6.0


def stature(vertices: torch.Tensor) -> torch.Tensor:
    """Height of a mesh along world Z (max z − min z).

    Args:
        vertices: (..., V, 3).

    Returns:
        (...) stature in metres.
    """
    check_shape(vertices, ["*", "V", "3"], "vertices")
    z = vertices[..., 2]
    return z.amax(-1) - z.amin(-1)


def sample_surface(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    labels: torch.Tensor,
    n: int,
    seed: int = 0,
    weights: Optional[torch.Tensor] = None,
) -> tuple[torch.Tensor, ...]:
    """Deterministic surface samples, uniform by area.

    Faces are drawn with probability proportional to their area (a ``torch.Generator`` seeded
    with ``seed``, on the CPU, so the result does not depend on the device), then a point
    uniformly inside the triangle. A sample takes the label of the face vertex with the largest
    barycentric weight and the face's unit normal.

    Args:
        vertices: (V, 3) mesh vertices.
        faces: (F, 3) vertex indices.
        labels: (V,) segment label of each vertex.
        n: number of samples N.
        seed: random seed.
        weights: (V, K) per-vertex values (skin weights), optional: also returned, interpolated
            barycentrically at the samples.

    Returns:
        points (N, 3), normals (N, 3) and labels (N,) (int64); with ``weights`` also (N, K).
    """
    check_shape(vertices, ["V", "3"], "vertices")
    check_shape(faces, ["F", "3"], "faces")
    if n < 0:
        raise ValueError(f"sample_surface: n must be >= 0, got {n}")
    f = faces.long()
    a, b, c = vertices[f[:, 0]], vertices[f[:, 1]], vertices[f[:, 2]]
    cross = torch.linalg.cross(b - a, c - a, dim=-1)
    double_area = cross.norm(dim=-1)
    gen = torch.Generator().manual_seed(int(seed))
    prob = double_area.detach().to("cpu", torch.float64)
    face_idx = torch.multinomial(prob, n, replacement=True, generator=gen)
    u = torch.rand(n, 2, generator=gen, dtype=torch.float64)
    su = u[:, 0].sqrt()
    bary = torch.stack([1 - su, su * (1 - u[:, 1]), su * u[:, 1]], dim=-1)
    face_idx = face_idx.to(vertices.device)
    bary = bary.to(vertices.device, vertices.dtype)
    tri = vertices[f[face_idx]]  # (N, 3, 3)
    points = (bary.unsqueeze(-1) * tri).sum(-2)
    normals = cross[face_idx] / double_area[face_idx].clamp_min(1e-20).unsqueeze(-1)
    corner = bary.argmax(-1)
    point_labels = labels.long()[f[face_idx, corner]]
    if weights is None:
        return points, normals, point_labels
    w = weights[f[face_idx]]  # (N, 3, K)
    return points, normals, point_labels, (bary.to(w.dtype).unsqueeze(-1) * w).sum(-2)


class ArticulatedModel(nn.Module):
    """One subject's articulated body model (15 segments, 14 joints), assets held as buffers.

    Convention:
        Rest pose standing on the floor (z = 0), **facing +X, subject's left along +Y**, Z up,
        metres, hip midpoint above x = y = 0. Segment poses are world-from-rest (4, 4) rigid
        transforms (..., S, 4, 4). Rest anatomical frames (S, 4, 4) have rotation columns
        (X = anterior, Y = subject's left, Z = proximal, along the long axis towards the parent
        joint; for pelvis, trunk and head Z points up) and their origin at the segment's proximal
        joint (pelvis: the midpoint of the hips, trunk: the lumbar joint, head: the neck).

    Buffers:
        vertices (V, 3), faces (F, 3) int64, labels (V,) int64, skin_weights (V, S),
        joints (J, 3), rest_frames (S, 4, 4), stature () metres, volume () cubic metres.

    Attributes:
        name: model name in the repository.
        sex: ``"male"`` or ``"female"``.
        phenotype: the anny phenotype parameters it was built from (name -> value).
        segment_names, joint_names, parents: the kinematic tree (from :mod:`torchmocap.names`).
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    labels: torch.Tensor
    skin_weights: torch.Tensor
    joints: torch.Tensor
    rest_frames: torch.Tensor

    def __init__(
        self,
        vertices: torch.Tensor,
        faces: torch.Tensor,
        labels: torch.Tensor,
        skin_weights: torch.Tensor,
        joints: torch.Tensor,
        rest_frames: torch.Tensor,
        stature: float | torch.Tensor,
        volume: float | torch.Tensor,
        sex: str = "unknown",
        phenotype: Optional[dict[str, float]] = None,
        name: str = "model",
    ) -> None:
        super().__init__()
        S, J = names.NUM_SEGMENTS, names.NUM_JOINTS
        check_shape(vertices, ["V", "3"], "vertices")
        check_shape(faces, ["F", "3"], "faces")
        check_shape(labels, [str(vertices.shape[0])], "labels")
        check_shape(skin_weights, [str(vertices.shape[0]), str(S)], "skin_weights")
        check_shape(joints, [str(J), "3"], "joints")
        check_shape(rest_frames, [str(S), "4", "4"], "rest_frames")
        if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= S):
            raise ValueError(f"labels: expected values in [0, {S}), got [{int(labels.min())}, "
                             f"{int(labels.max())}]")
        dtype = vertices.dtype
        self.register_buffer("vertices", vertices)
        self.register_buffer("faces", faces.long())
        self.register_buffer("labels", labels.long())
        self.register_buffer("skin_weights", skin_weights.to(dtype))
        self.register_buffer("joints", joints.to(dtype))
        self.register_buffer("rest_frames", rest_frames.to(dtype))
        self.register_buffer("stature", torch.as_tensor(stature, dtype=dtype))
        self.register_buffer("volume", torch.as_tensor(volume, dtype=dtype))
        self.sex = sex
        self.phenotype = dict(phenotype or {})
        self.name = name
        self.segment_names = names.SEGMENTS
        self.joint_names = names.JOINTS
        self.parents = names.SEGMENT_PARENT

    def extra_repr(self) -> str:
        return (f"name={self.name!r}, sex={self.sex!r}, V={self.vertices.shape[0]}, "
                f"stature={float(self.stature):.3f} m, volume={float(self.volume):.4f} m^3")

    def scaled(self, s: float) -> "ArticulatedModel":
        """The model scaled uniformly by ``s`` about the floor origin (vertices, joints, the frames'
        origins, stature; volume by ``s**3``); the frames' axes, skin weights and names are kept."""
        frames = self.rest_frames.clone()
        frames[:, :3, 3] *= s
        return ArticulatedModel(self.vertices * s, self.faces, self.labels, self.skin_weights, self.joints * s, frames,
                                float(self.stature) * s, float(self.volume) * s ** 3, sex=self.sex,
                                phenotype=self.phenotype, name=self.name)

    def sample_points(
        self, n: int, seed: int = 0
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rest-pose surface samples, uniform by area (see :func:`sample_surface`).

        Returns:
            points (N, 3), normals (N, 3), labels (N,).
        """
        return sample_surface(self.vertices, self.faces, self.labels, n, seed)

    def pose_rigid(
        self,
        transforms: torch.Tensor,
        points: Optional[torch.Tensor] = None,
        labels: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """Move points (default: the mesh vertices) rigidly with their segment.

        Args:
            transforms: (..., S, 4, 4) world-from-rest segment poses.
            points: (N, 3) rest-pose points; defaults to the vertices (V, 3).
            labels: (N,) their segment labels; defaults to the vertex labels.

        Returns:
            (..., N, 3) posed points.
        """
        check_shape(transforms, ["*", str(names.NUM_SEGMENTS), "4", "4"], "transforms")
        if points is None:
            points, labels = self.vertices, self.labels
        elif labels is None:
            raise ValueError("pose_rigid: labels are required when points are given")
        return rigid_transform(transforms, points, labels)

    def pose_lbs(self, transforms: torch.Tensor) -> torch.Tensor:
        """Skin the mesh vertices with the segment skin weights (see :func:`lbs`).

        Args:
            transforms: (..., S, 4, 4) world-from-rest segment poses.

        Returns:
            (..., V, 3) posed vertices.
        """
        check_shape(transforms, ["*", str(names.NUM_SEGMENTS), "4", "4"], "transforms")
        return lbs(transforms, self.vertices, self.skin_weights)

    def forward_kinematics(
        self, local_rotations: torch.Tensor, root_translation: torch.Tensor
    ) -> torch.Tensor:
        """World-from-rest poses (..., S, 4, 4) from (..., S, 3, 3) local rotations and a
        (..., 3) root translation (see :func:`forward_kinematics`)."""
        return forward_kinematics(local_rotations, root_translation, self.rest_frames,
                                  self.parents)

    def posed_joints(self, transforms: torch.Tensor) -> torch.Tensor:
        """Joint centres moved with their distal segment.

        Args:
            transforms: (..., S, 4, 4) world-from-rest poses.

        Returns:
            (..., J, 3) joint centres.
        """
        return posed_joints(transforms, self.joints)
