"""Synthetic captures with ground truth: subject + motion + cameras -> capture folder.

:func:`synthesize` poses a subject (an :class:`~torchmocap.body.ArticulatedModel`) with a
:class:`~torchmocap.synthetic.motions.Motion` by forward kinematics and linear blend skinning, renders it
(:mod:`torchmocap.synthetic.scene`, on the rasteriser of :mod:`torchmocap.render`) into every
camera of a rig and writes a capture folder in the real layout, plus the ground truth::

    <out>/calibration.toml              the cameras as written (maybe perturbed, see NoiseOptions)
    <out>/images/<cam>/000000.png       colour frames (RGB PNG)
    <out>/background/<cam>.png          empty-scene plates
    <out>/silhouettes/<cam>/000000.png  exact masks (optional; with segmentation errors if asked)
    <out>/capture.json                  {"fps": ..., "synthetic": true}
    <out>/ground_truth.csv              frame,time,joint,x,y,z (metres): posed rest joints
    <out>/subject.json                  the subject: model, phenotype, stature, volume, joint offsets
    <out>/truth/calibration.toml        the cameras used for rendering
    <out>/truth/segment_poses.npz       poses (T, S, 4, 4), local_rotations, root_translation,
                                        rest_frames, joints, vertex-free
    <out>/truth/angles.csv              frame,time,joint,flexion,adduction,rotation (degrees)
    <out>/truth/masks/<cam>/000000.png  exact masks (optional, ``write_truth_masks``): never read
                                        as silhouettes by the pipeline, for benchmarks of the cut

The look (clothing colours and camouflage, texture, floor tone, a lighting change halfway) is
an optional :class:`~torchmocap.synthetic.appearance.Appearance`.

Convention:
    World Z up, metres, floor z = 0; the subject's rest pose faces +X. A truth joint is the rest
    joint moved with its distal segment (for a consistent kinematic chain this equals the
    proximal segment's prediction). Truth angles are :func:`torchmocap.kinematics.all_joint_angles`
    of the posed anatomical frames.
    Everything is deterministic given ``seed``.
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from .. import names, render
from ..body import ArticulatedModel, load_repository
from ..cameras import CameraRig, ring_rig
from ..errors import ConfigError, ShapeError, check_shape
from .appearance import Appearance, appearance_vertex_colors, background_mean_colors, relight
from .motions import MOTIONS, Motion, get_motion, ground
from .retarget import BVH_MOTIONS
from .scene import background_plates, make_scene, render_frames

__all__ = [
    "Appearance",
    "NoiseOptions",
    "synthesize",
    "subject_with_own_chain",
    "copy_model",
    "pseudo_landmarks",
    "subject_from_mesh",
    "mannequin",
    "clothed",
    "perturb_rig",
    "segmentation_errors",
    "write_ground_truth",
    "read_ground_truth",
    "pose_sequence",
    "add_synth_arguments",
    "cli_synth",
]


@dataclass
class NoiseOptions:
    """Imperfections of a synthetic capture (all off by default)."""

    sensor_sigma: float = 0.0
    """Gaussian sensor noise, standard deviation in grey levels (0..255), frames and plates."""
    calib_rotation_deg: float = 0.0
    """Each written camera is rotated by exactly this angle about a random axis."""
    calib_translation_m: float = 0.0
    """Each written camera centre is moved by exactly this distance in a random direction."""
    calib_focal_frac: float = 0.0
    """Each written focal length (fx and fy together) is scaled by 1 ± this fraction."""
    seg_blobs: int = 0
    """Segmentation error blobs per written mask (half dilations, half erosions of the edge)."""
    seg_blob_radius: float = 6.0
    """Mean blob radius in pixels."""
    clothing_m: float = 0.0
    """Loose clothing: the rendered mesh is inflated along its rest vertex normals (metres)."""
    shadow: float = 0.0
    """Floor shadow strength in [0, 1) (0 = no shadow)."""

    @classmethod
    def parse(cls, text: str | None) -> "NoiseOptions":
        """Parse ``"key=value,key=value"`` (field names; ``none`` or empty for no noise), or a
        preset name: ``mild`` or ``hard``."""
        if text is None or text.strip().lower() in ("", "none", "0"):
            return cls()
        presets = {
            "mild": cls(sensor_sigma=2.0, calib_rotation_deg=0.1, calib_translation_m=0.002,
                        calib_focal_frac=0.002, seg_blobs=2, clothing_m=0.005, shadow=0.3),
            "hard": cls(sensor_sigma=5.0, calib_rotation_deg=0.3, calib_translation_m=0.005,
                        calib_focal_frac=0.005, seg_blobs=6, seg_blob_radius=8.0, clothing_m=0.015,
                        shadow=0.5),
        }
        if text.strip().lower() in presets:
            return presets[text.strip().lower()]
        known = {f.name: f.type for f in fields(cls)}
        out = cls()
        for item in text.split(","):
            if not item.strip():
                continue
            key, sep, value = item.partition("=")
            key = key.strip()
            if not sep or key not in known:
                raise ConfigError(
                    f"--noise: expected key=value with keys {sorted(known)} or a preset "
                    f"{sorted(presets)}, got {item!r}"
                )
            try:
                setattr(out, key, int(value) if key == "seg_blobs" else float(value))
            except ValueError:
                raise ConfigError(f"--noise: {key} must be a number, got {value!r}") from None
        return out

    def validate(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not math.isfinite(v) or v < 0:
                raise ConfigError(f"noise option {f.name}: must be a finite number >= 0, got {v}")
        if self.shadow >= 1:
            raise ConfigError(f"noise option shadow: must be below 1, got {self.shadow}")


# --------------------------------------------------------------------------- subjects
def _rest_frame_origins(joints: torch.Tensor) -> torch.Tensor:
    """(S, 3) rest anatomical frame origins: each segment's proximal joint, pelvis = hip midpoint."""
    J = names.JOINT_INDEX
    out = []
    for s in range(names.NUM_SEGMENTS):
        if s == 0:
            out.append(0.5 * (joints[J["left_hip"]] + joints[J["right_hip"]]))
        else:
            out.append(joints[names.SEGMENT_JOINT[s]])
    return torch.stack(out)


def copy_model(model: ArticulatedModel, **changes) -> ArticulatedModel:
    """A new :class:`~torchmocap.body.ArticulatedModel` with the fields of ``model`` and the given
    ``changes`` (e.g. ``joints=``, ``rest_frames=``, ``vertices=``); keeps ``joint_offsets``."""
    kw = dict(
        vertices=model.vertices, faces=model.faces, labels=model.labels,
        skin_weights=model.skin_weights, joints=model.joints, rest_frames=model.rest_frames,
        stature=model.stature, volume=model.volume, sex=model.sex,
        phenotype=dict(model.phenotype), name=model.name,
    )
    kw.update(changes)
    new = ArticulatedModel(**kw)
    new.joint_offsets = getattr(model, "joint_offsets", torch.zeros_like(model.joints))
    return new


def pseudo_landmarks(model: ArticulatedModel) -> dict[str, torch.Tensor]:
    """Distal landmarks implied by a model's head, hand and foot rest frames (their Z axis points
    from the landmark to the joint), at typical distances from the joint."""
    F = model.rest_frames
    out = {}
    for key, seg, length in (("head_top", "head", 0.2),) + tuple(
        (f"{s}_{k}", f"{s}_{seg}", L) for s in ("left", "right")
        for k, seg, L in (("hand_end", "hand", 0.1), ("toe", "foot", 0.15))
    ):
        i = names.SEGMENT_INDEX[seg]
        z = F[i, :3, 2]
        origin = F[i, :3, 3]
        # head: Z points from the neck to the head top; hands and feet: from the landmark to the joint
        out[key] = origin + length * z if seg == "head" else origin - length * z
    return out


def subject_with_own_chain(
    model: ArticulatedModel, joint_offset_std: float = 0.015, seed: int = 0
) -> ArticulatedModel:
    """A copy of ``model`` whose joint centres are displaced: a subject with its own chain.

    Each of the 14 joints moves by an independent N(0, joint_offset_std²) offset per axis; the
    mesh and skin weights are unchanged. The rest anatomical frames are rebuilt from the new
    joints with the body module's rules (:func:`torchmocap.body.build.anatomical_frames`; the
    head, hand and foot landmarks are kept in place), so a thigh's long axis still runs from
    its knee to its hip. No repository model has exactly this chain, so a tracker that picks a
    model from the repository must absorb the joint errors.

    Args:
        model: the source subject.
        joint_offset_std: metres.
        seed: random seed.

    Returns:
        a new :class:`ArticulatedModel` with attribute ``joint_offsets`` (J, 3) (the total
        displacement from the source's joints, accumulated over repeated calls).
    """
    from ..body.build import anatomical_frames

    if not joint_offset_std >= 0:
        raise ConfigError(f"subject_with_own_chain: joint_offset_std must be >= 0, got {joint_offset_std}")
    gen = torch.Generator().manual_seed(int(seed))
    off = torch.randn(model.joints.shape, generator=gen, dtype=torch.float64) * joint_offset_std
    off = off.to(model.joints)
    joints = model.joints + off
    lm = pseudo_landmarks(model)
    frames = anatomical_frames(joints[None], {k: v[None] for k, v in lm.items()})[0]
    new = copy_model(model, joints=joints, rest_frames=frames.to(model.rest_frames),
                     name=f"{model.name}+own_chain")
    new.joint_offsets = getattr(model, "joint_offsets", torch.zeros_like(off)) + off
    return new


def clothed(model: ArticulatedModel, thickness: float) -> ArticulatedModel:
    """A copy whose mesh is inflated along its rest vertex normals by ``thickness`` metres
    (loose clothing); joints, frames and weights are unchanged."""
    if thickness == 0:
        return model
    n = render.vertex_normals(model.vertices, model.faces)
    return copy_model(model, vertices=model.vertices + thickness * n)


def _landmarks(vertices: torch.Tensor, labels: torch.Tensor, joints: torch.Tensor) -> dict[str, torch.Tensor]:
    """Distal landmarks for the rest frames (head top, hand ends, toes) from a labelled mesh."""
    out = {}
    head = vertices[labels == names.SEGMENT_INDEX["head"]]
    if head.numel() == 0:
        raise ShapeError("subject_from_mesh: no vertex is labelled 'head'")
    out["head_top"] = head[head[:, 2].argmax()]
    for side in ("left", "right"):
        hand = vertices[labels == names.SEGMENT_INDEX[f"{side}_hand"]]
        foot = vertices[labels == names.SEGMENT_INDEX[f"{side}_foot"]]
        if hand.numel() == 0 or foot.numel() == 0:
            raise ShapeError(f"subject_from_mesh: no vertex is labelled '{side}_hand' or '{side}_foot'")
        wrist = joints[names.JOINT_INDEX[f"{side}_wrist"]]
        out[f"{side}_hand_end"] = hand[(hand - wrist).norm(dim=-1).argmax()]
        out[f"{side}_toe"] = foot[foot[:, 0].argmax()]
    return out


def subject_from_mesh(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    labels: torch.Tensor,
    skin_weights: torch.Tensor,
    joints: torch.Tensor,
    rest_frames: Optional[torch.Tensor] = None,
    name: str = "subject",
) -> ArticulatedModel:
    """An :class:`ArticulatedModel` from raw arrays (rest pose facing +X, left +Y, Z up).

    Args:
        vertices: (V, 3) rest mesh, metres, standing on z = 0.
        faces: (F, 3) triangles, counter-clockwise seen from outside.
        labels: (V,) segment index per vertex.
        skin_weights: (V, S) skinning weights.
        joints: (J, 3) rest joint centres.
        rest_frames: (S, 4, 4) rest anatomical frames; default built from the joints and the
            mesh's distal landmarks with the body module's rules.
        name: model name.
    """
    from ..body.build import anatomical_frames
    from ..body.model import mesh_volume, stature

    check_shape(vertices, ["V", "3"], "vertices")
    check_shape(joints, [str(names.NUM_JOINTS), "3"], "joints")
    labels = labels.long()
    if rest_frames is None:
        lm = _landmarks(vertices, labels, joints)
        rest_frames = anatomical_frames(joints[None], {k: v[None] for k, v in lm.items()})[0]
    return ArticulatedModel(
        vertices, faces.long(), labels, skin_weights.to(vertices.dtype), joints.to(vertices.dtype),
        rest_frames.to(vertices.dtype), stature(vertices), mesh_volume(vertices, faces.long()).abs(),
        name=name,
    )


def mannequin(stature: float = 1.75, sections: int = 16, dtype: torch.dtype = torch.float64) -> ArticulatedModel:
    """A procedural capsule mannequin with rigid (one-hot) skinning, for tests and demos.

    Legs are straight and vertical (hip, knee and ankle collinear), arms hang in an A-pose
    (45° abduction) like the repository's models; all joints lie on their segments' axes.

    Args:
        stature: standing height, metres (the proportions scale with it).
        sections: capsule resolution (circumferential segments).
        dtype: floating dtype of the buffers.
    """
    import trimesh

    k = stature / 1.75
    hip_y, sh_y = 0.09 * k, 0.19 * k
    z_hip, z_knee, z_ank = 0.90 * k, 0.50 * k, 0.085 * k
    z_lum, z_neck, z_sh = 1.00 * k, 1.50 * k, 1.44 * k
    a = math.radians(45.0)
    J = {}
    J["lumbar"] = (0.0, 0.0, z_lum)
    J["neck"] = (0.0, 0.0, z_neck)
    for side, s in (("left", 1.0), ("right", -1.0)):
        sh = np.array([0.0, s * sh_y, z_sh])
        d = np.array([0.0, s * math.sin(a), -math.cos(a)])
        J[f"{side}_shoulder"] = tuple(sh)
        J[f"{side}_elbow"] = tuple(sh + 0.29 * k * d)
        J[f"{side}_wrist"] = tuple(sh + 0.54 * k * d)
        J[f"{side}_hip"] = (0.0, s * hip_y, z_hip)
        J[f"{side}_knee"] = (0.0, s * hip_y, z_knee)
        J[f"{side}_ankle"] = (0.0, s * hip_y, z_ank)
    joints = np.array([J[j] for j in names.JOINTS])

    def seg_ends(seg: str):
        if seg == "pelvis":
            return np.array([0.0, hip_y, z_hip + 0.02 * k]), np.array([0.0, -hip_y, z_hip + 0.02 * k]), 0.12 * k
        if seg == "trunk":
            return np.array(J["lumbar"]) + [0, 0, 0.08 * k], np.array(J["neck"]) - [0, 0, 0.12 * k], 0.14 * k
        if seg == "head":
            return np.array(J["neck"]) + [0, 0, 0.12 * k], np.array(J["neck"]) + [0, 0, 0.14 * k], 0.105 * k
        side, part = seg.split("_", 1)
        s = 1.0 if side == "left" else -1.0
        if part == "upper_arm":
            return np.array(J[f"{side}_shoulder"]), np.array(J[f"{side}_elbow"]), 0.048 * k
        if part == "forearm":
            return np.array(J[f"{side}_elbow"]), np.array(J[f"{side}_wrist"]), 0.038 * k
        if part == "hand":
            d = np.array([0.0, s * math.sin(a), -math.cos(a)])
            w = np.array(J[f"{side}_wrist"])
            return w + 0.04 * k * d, w + 0.14 * k * d, 0.035 * k
        if part == "thigh":
            return np.array(J[f"{side}_hip"]), np.array(J[f"{side}_knee"]), 0.075 * k
        if part == "shank":
            return np.array(J[f"{side}_knee"]), np.array(J[f"{side}_ankle"]), 0.05 * k
        if part == "foot":
            an = np.array(J[f"{side}_ankle"])
            return an + [-0.03 * k, 0, -0.04 * k], an + [0.17 * k, 0, -0.045 * k], 0.04 * k
        raise AssertionError(seg)  # unreachable: SEGMENTS is fixed

    verts, faces, labels = [], [], []
    nv = 0
    for si, seg in enumerate(names.SEGMENTS):
        p, q, r = seg_ends(seg)
        L = float(np.linalg.norm(q - p))
        cap = trimesh.creation.capsule(height=max(L, 1e-4), radius=r, count=[sections, sections])
        # capsule axis is z, centred at the origin: rotate z onto (q - p), move to the midpoint
        zax = (q - p) / max(L, 1e-9)
        T = trimesh.geometry.align_vectors([0, 0, 1], zax) if L > 1e-6 else np.eye(4)
        T[:3, 3] = 0.5 * (p + q)
        cap.apply_transform(T)
        verts.append(cap.vertices)
        faces.append(cap.faces + nv)
        labels.append(np.full(len(cap.vertices), si))
        nv += len(cap.vertices)
    V = torch.tensor(np.concatenate(verts), dtype=dtype)
    F = torch.tensor(np.concatenate(faces), dtype=torch.long)
    lab = torch.tensor(np.concatenate(labels), dtype=torch.long)
    V[:, 2] -= V[:, 2].min()  # stand on the floor
    W = torch.nn.functional.one_hot(lab, names.NUM_SEGMENTS).to(dtype)
    jt = torch.tensor(joints, dtype=dtype)
    jt[:, 2] -= float(np.concatenate(verts)[:, 2].min())
    m = subject_from_mesh(V, F, lab, W, jt, name=f"mannequin_{stature:.2f}")
    # the volume of overlapping capsules is only approximate; keep the sum of parts
    return m


# --------------------------------------------------------------------------- noise
def perturb_rig(rig: CameraRig, rotation_deg: float, translation_m: float, focal_frac: float,
                seed: int = 0) -> CameraRig:
    """A copy of ``rig`` with a calibration error of exactly the given size per camera.

    Each camera is rotated by ``rotation_deg`` about a random axis (through its centre), its
    centre moved by ``translation_m`` in a random direction, and its focal lengths scaled by
    ``1 ± focal_frac`` (random sign).

    Args:
        rig: C cameras.
        rotation_deg, translation_m, focal_frac: error sizes (>= 0).
        seed: random seed.
    """
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    C = len(rig)
    gen = torch.Generator().manual_seed(int(seed) + 7919)
    axis = torch.nn.functional.normalize(torch.randn(C, 3, generator=gen, dtype=torch.float64), dim=-1)
    dirn = torch.nn.functional.normalize(torch.randn(C, 3, generator=gen, dtype=torch.float64), dim=-1)
    sign = torch.where(torch.rand(C, generator=gen, dtype=torch.float64) < 0.5, -1.0, 1.0)
    dR = axis_angle_to_rotation_matrix(axis * math.radians(rotation_deg)).to(rig.R)
    R = dR @ rig.R
    centers = rig.centers + translation_m * dirn.to(rig.R)
    t = -(R @ centers.unsqueeze(-1)).squeeze(-1)
    K = rig.K.clone()
    K[:, 0, 0] *= 1 + focal_frac * sign.to(K)
    K[:, 1, 1] *= 1 + focal_frac * sign.to(K)
    return CameraRig(list(rig.names), K, R, t, rig.dist.clone(), rig.sizes.clone(), dict(rig.meta))


def segmentation_errors(mask: np.ndarray, blobs: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """Blob-shaped segmentation errors along a mask's edge.

    Each blob is a disc (radius ~ U(0.5, 1.5)·radius) centred on a random edge pixel; inside it
    the mask is dilated (a bulge) or eroded (a bite) by the disc's radius, alternately.

    Args:
        mask: (H, W) bool.
        blobs: number of blobs.
        radius: mean radius, pixels.
        rng: numpy random generator.

    Returns:
        (H, W) bool corrupted mask.
    """
    import cv2

    out = mask.copy()
    if blobs <= 0 or not mask.any():
        return out
    m8 = mask.astype(np.uint8)
    edge = m8 - cv2.erode(m8, np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero(edge)
    if len(ys) == 0:
        return out
    H, W = mask.shape
    yy, xx = np.mgrid[0:H, 0:W]
    for b in range(blobs):
        i = rng.integers(len(ys))
        r = max(1.0, radius * rng.uniform(0.5, 1.5))
        disc = (yy - ys[i]) ** 2 + (xx - xs[i]) ** 2 <= r * r
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(r) + 1, 2 * int(r) + 1))
        if b % 2 == 0:
            grown = cv2.dilate(m8, ker).astype(bool)
            out |= disc & grown
        else:
            shrunk = cv2.erode(m8, ker).astype(bool)
            out &= ~disc | shrunk
    return out


# --------------------------------------------------------------------------- ground truth
def write_ground_truth(path: str | Path, joints: torch.Tensor, fps: float) -> Path:
    """Write ``frame,time,joint,x,y,z`` (metres), one row per frame and joint
    (:func:`torchmocap.io.csv.write_joint_centers_csv`, full float precision).

    Args:
        path: the CSV file.
        joints: (T, J, 3) joint centres in :data:`torchmocap.names.JOINTS` order.
        fps: frames per second (time = frame / fps).
    """
    from ..io.csv import write_joint_centers_csv

    check_shape(joints, ["T", str(names.NUM_JOINTS), "3"], "joints")
    path = Path(path)
    j = joints.detach().cpu().double().numpy()
    write_joint_centers_csv(path, j, np.arange(j.shape[0]) / float(fps), names.JOINTS)
    return path


def read_ground_truth(path: str | Path) -> tuple[torch.Tensor, torch.Tensor]:
    """Read a ``ground_truth.csv``.

    Returns:
        joints (T, J, 3) float64 in :data:`torchmocap.names.JOINTS` order (NaN where missing)
        and times (T,).
    """
    from ..io.csv import read_joint_centers_csv

    jc, times, jn = read_joint_centers_csv(path)
    missing = [j for j in names.JOINTS if j not in jn]
    if missing:
        raise ShapeError(f"{path}: joints {missing} are missing")
    order = [jn.index(j) for j in names.JOINTS]
    return torch.from_numpy(np.ascontiguousarray(jc[:, order])).double(), torch.from_numpy(times).double()


def _write_angles(path: Path, poses: torch.Tensor, rest_frames: torch.Tensor, fps: float) -> None:
    from ..io.csv import write_angles_csv
    from ..kinematics import all_joint_angles, segment_frames

    frames = segment_frames(poses, rest_frames)
    seg = {s: frames[:, i] for i, s in enumerate(names.SEGMENTS)}
    joints = [j for j in names.JOINTS if j not in ("lumbar", "neck")]
    ang = all_joint_angles(seg, joints)
    values = torch.stack([ang[j] for j in joints], 1).double().cpu().numpy()  # (T, K, 3)
    write_angles_csv(path, values, np.arange(values.shape[0]) / float(fps), joints)


def _write_calibration(rig: CameraRig, path: Path) -> None:
    from ..calibration import write_calibration

    write_calibration(rig, path)


def _imwrite(path: Path, img: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"could not write {path}")


def pose_sequence(model: ArticulatedModel, motion: Motion) -> tuple[torch.Tensor, torch.Tensor]:
    """World-from-rest poses (T, S, 4, 4) and truth joints (T, J, 3) of a grounded motion."""
    dt = model.vertices.dtype
    poses = model.forward_kinematics(motion.local_rotations.to(dt), motion.root_translation.to(dt))
    return poses, model.posed_joints(poses)


def synthesize(
    out_dir: str | Path,
    subject: ArticulatedModel,
    motion: Motion,
    rig: CameraRig,
    seed: int = 0,
    noise: NoiseOptions | None = None,
    write_masks: bool = True,
    ground_motion: bool = True,
    light_dir: Sequence[float] = render.DEFAULT_LIGHT,
    render_dtype: torch.dtype | None = torch.float32,
    progress: bool = False,
    appearance: Appearance | None = None,
    write_truth_masks: bool = False,
) -> Path:
    """Render a subject performing a motion into a capture folder with ground truth.

    Args:
        out_dir: the capture folder (created; existing files are overwritten).
        subject: the body model (e.g. :func:`subject_with_own_chain` of a repository model).
        motion: local rotations (T, S, 3, 3) and root path (T, 3).
        rig: the true cameras (one common image size).
        seed: seeds the background texture, sensor noise, calibration and segmentation errors.
        noise: imperfections (default none).
        write_masks: also write exact (or corrupted) masks under ``silhouettes/``.
        ground_motion: place the motion on the floor first (:func:`torchmocap.synthetic.motions.ground`).
        light_dir: (3,) light travel direction.
        render_dtype: dtype of the rasterisation (None = the subject's dtype).
        progress: show a tqdm progress bar.
        appearance: clothing colours (camouflage against the wall or floor), texture, floor
            tone and a lighting change (:class:`~torchmocap.synthetic.appearance.Appearance`);
            None: the default look (byte-identical to a capture written without it). Recorded
            in ``subject.json`` (with the resolved colours) when given.
        write_truth_masks: also write the exact masks (without segmentation errors) under
            ``truth/masks/<cam>/``, which the pipeline never reads as silhouettes.

    Returns:
        the capture folder.
    """
    noise = noise or NoiseOptions()
    noise.validate()
    if appearance is not None:
        appearance.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rig = rig.to(device=subject.vertices.device)
    if ground_motion:
        motion = ground(motion, subject)
    poses, truth = pose_sequence(subject, motion)
    body = clothed(subject, noise.clothing_m)
    rdt = render_dtype or body.vertices.dtype
    if appearance is None:
        colors = render.segment_vertex_colors(body.labels)
        scene = make_scene(rig, seed=seed)
    else:
        scene = make_scene(rig, seed=seed, floor_gain=appearance.floor_gain)
        means = background_mean_colors(scene.plates, scene.floor_xy)
        colors, resolved = appearance_vertex_colors(body.labels, appearance, means, seed=seed)
    rng = np.random.default_rng(int(seed))

    def noisy(img: np.ndarray) -> np.ndarray:
        if noise.sensor_sigma <= 0:
            return img
        n = rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise.sensor_sigma)
        return np.clip(np.rint(img + n), 0, 255).astype(np.uint8)

    # calibration: as written (maybe perturbed) and the truth
    written = rig
    if noise.calib_rotation_deg or noise.calib_translation_m or noise.calib_focal_frac:
        written = perturb_rig(rig, noise.calib_rotation_deg, noise.calib_translation_m,
                              noise.calib_focal_frac, seed)
    _write_calibration(written.to(device="cpu", dtype=torch.float64), out / "calibration.toml")
    (out / "truth").mkdir(exist_ok=True)
    _write_calibration(rig.to(device="cpu", dtype=torch.float64), out / "truth" / "calibration.toml")
    plates = background_plates(scene)
    for c, name in enumerate(rig.names):
        _imwrite(out / "background" / f"{name}.png", noisy(plates[c]))

    faces = body.faces
    # closed meshes with consistent winding render the same with back faces culled, twice as fast
    cull = _is_closed(faces)
    it = range(motion.num_frames)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"synth {motion.name}", unit="frame")
    light = torch.tensor(light_dir, dtype=torch.float64)
    rig_r = rig.to(dtype=rdt)
    for t in it:
        verts = body.pose_lbs(poses[t]).to(rdt)
        frames, masks = render_frames(
            verts, faces, rig_r, scene, colors.to(rdt), light, shadow_strength=noise.shadow,
            cull_backfaces=cull,
        )
        if appearance is not None and appearance.changes_light(t):
            frames = relight(frames, appearance.light_change_gain)
        for c, name in enumerate(rig.names):
            _imwrite(out / "images" / name / f"{t:06d}.png", noisy(frames[c]))
            if write_truth_masks:
                _imwrite(out / "truth" / "masks" / name / f"{t:06d}.png", masks[c].astype(np.uint8) * 255)
            if write_masks:
                m = segmentation_errors(masks[c], noise.seg_blobs, noise.seg_blob_radius, rng)
                _imwrite(out / "silhouettes" / name / f"{t:06d}.png", m.astype(np.uint8) * 255)

    write_ground_truth(out / "ground_truth.csv", truth, motion.fps)
    np.savez_compressed(
        out / "truth" / "segment_poses.npz",
        poses=poses.detach().cpu().numpy(),
        local_rotations=motion.local_rotations.cpu().numpy(),
        root_translation=motion.root_translation.cpu().numpy(),
        rest_frames=subject.rest_frames.detach().cpu().numpy(),
        joints=subject.joints.detach().cpu().numpy(),
        fps=np.float64(motion.fps),
    )
    _write_angles(out / "truth" / "angles.csv", poses, subject.rest_frames, motion.fps)
    offsets = getattr(subject, "joint_offsets", torch.zeros_like(subject.joints))
    info = {
        "model": subject.name,
        "sex": subject.sex,
        "phenotype": {k: float(v) for k, v in subject.phenotype.items()},
        "stature_m": float(subject.stature),
        "volume_m3": float(subject.volume),
        "clothing_m": noise.clothing_m,
        "rest_joints": {j: [float(v) for v in subject.joints[k]] for k, j in enumerate(names.JOINTS)},
        "joint_offsets_m": {j: [float(v) for v in offsets[k]] for k, j in enumerate(names.JOINTS)},
        "motion": motion.name,
        "fps": motion.fps,
        "frames": motion.num_frames,
        "cameras": list(rig.names),
        "image_size": [int(rig.sizes[0, 0]), int(rig.sizes[0, 1])],
        "seed": int(seed),
        "noise": asdict(noise),
        "facing": "+x at rest; left +y; z up",
    }
    if appearance is not None:
        info["appearance"] = {
            **appearance.to_dict(),
            "top_rgb": None if resolved["top"] is None else list(resolved["top"]),
            "bottom_rgb": None if resolved["bottom"] is None else list(resolved["bottom"]),
            **{f"{k}_mean_rgb": [float(v) for v in means[k]] if np.isfinite(means[k]).all() else None
               for k in ("wall", "floor")},
        }
    if write_truth_masks:
        info["truth_masks"] = "truth/masks"
    (out / "subject.json").write_text(json.dumps(info, indent=2))
    (out / "capture.json").write_text(json.dumps({"fps": motion.fps, "synthetic": True}, indent=2))
    return out


def _is_closed(faces: torch.Tensor) -> bool:
    """Whether every directed edge occurs once and its reverse occurs too (closed, consistently
    wound mesh)."""
    f = faces.long().cpu().numpy()
    if f.size == 0:
        return False
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = int(f.max()) + 1
    key = e[:, 0] * n + e[:, 1]
    rkey = e[:, 1] * n + e[:, 0]
    if np.unique(key).size != key.size:
        return False
    return bool(np.isin(rkey, key).all())


# --------------------------------------------------------------------------- command line
def add_synth_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``torchmocap synth`` options to ``parser``."""
    parser.add_argument("--out", required=True, help="capture folder to write")
    parser.add_argument("--motion", default="gait", choices=sorted(MOTIONS) + sorted(BVH_MOTIONS),
                        help="motion (default gait); cmu_walk = CMU subject 12 trial 1 retargeted onto the subject")
    parser.add_argument("--bvh", default=None, help="retarget this Y-up BVH file (CMU joint names) instead of --motion")
    parser.add_argument("--bvh-units", default=None, help="length unit of --bvh: in, cm, m or mm (default cm)")
    parser.add_argument("--cameras", type=int, default=8, help="number of cameras on a ring (default 8)")
    parser.add_argument("--frames", type=int, default=60, help="number of frames (default 60)")
    parser.add_argument("--fps", type=float, default=60.0, help="frames per second (default 60)")
    parser.add_argument("--size", default="640x480", help="image size WxH (default 640x480)")
    parser.add_argument("--radius", type=float, default=4.0, help="camera ring radius, metres (default 4)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--subject", default="random",
                        help="'random' (a repository model chosen by the seed), a repository index, "
                             "or 'mannequin'")
    parser.add_argument("--joint-offset", type=float, default=0.015,
                        help="std of the subject's own joint displacements, metres (default 0.015; 0 = none)")
    parser.add_argument("--noise", default="none",
                        help="'none', 'mild', 'hard' or key=value,... with keys of NoiseOptions "
                             "(sensor_sigma, calib_rotation_deg, calib_translation_m, calib_focal_frac, "
                             "seg_blobs, seg_blob_radius, clothing_m, shadow)")
    parser.add_argument("--no-masks", action="store_true", help="do not write silhouettes/")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing, non-empty --out folder (deleted first, whole)")
    return parser


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size: expected WIDTHxHEIGHT like 640x480, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise ConfigError(f"--size: width and height must be positive, got {text!r}")
    return w, h


def cli_synth(args: argparse.Namespace | Sequence[str] | None = None) -> Path:
    """``torchmocap synth``: write a synthetic capture folder (see :func:`synthesize`).

    Args:
        args: parsed options (from :func:`add_synth_arguments`) or a list of argument strings.

    Returns:
        the capture folder written.
    """
    if args is None or not isinstance(args, argparse.Namespace):
        parser = add_synth_arguments(argparse.ArgumentParser(prog="torchmocap synth"))
        args = parser.parse_args(None if args is None else list(args))
    if args.cameras < 1:
        raise ConfigError(f"--cameras: expected at least 1, got {args.cameras}")
    if args.frames < 1:
        raise ConfigError(f"--frames: expected at least 1, got {args.frames}")
    size = _parse_size(args.size)
    noise = NoiseOptions.parse(args.noise)
    from ..utils import check_fresh_folder, fresh_folder

    check_fresh_folder(args.out, getattr(args, "overwrite", False))  # refuse before any work
    if args.subject == "mannequin":
        model = mannequin()
    else:
        repo = load_repository()
        if args.subject == "random":
            idx = int(np.random.default_rng(args.seed).integers(len(repo)))
        else:
            try:
                idx = int(args.subject)
            except ValueError:
                raise ConfigError(
                    f"--subject: expected 'random', 'mannequin' or an index, got {args.subject!r}"
                ) from None
            if not 0 <= idx < len(repo):
                raise ConfigError(f"--subject: index {idx} is outside the repository (0..{len(repo) - 1})")
        model = repo.model(idx).double()
    if args.joint_offset > 0:
        model = subject_with_own_chain(model, args.joint_offset, seed=args.seed)
    rig = ring_rig(args.cameras, radius=args.radius, size=size)
    bvh = getattr(args, "bvh", None)
    if bvh or args.motion in BVH_MOTIONS:
        from .retarget import bvh_motion

        motion = bvh_motion(bvh or args.motion, model, frames=args.frames, fps=args.fps,
                            units=getattr(args, "bvh_units", None))
    else:
        motion = get_motion(args.motion, args.frames, args.fps)
    # emptied only now that every option is checked: an old capture is never mixed with the new one
    fresh_folder(args.out, getattr(args, "overwrite", False))
    out = synthesize(args.out, model, motion, rig, seed=args.seed, noise=noise,
                     write_masks=not args.no_masks, progress=True)
    print(f"wrote {out} ({motion.num_frames} frames, {args.cameras} cameras, motion {motion.name}, subject {model.name})")
    return out
