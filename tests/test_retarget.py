"""Retargeting BVH motion onto the body model (torchmocap.synthetic.retarget).

References: a round trip through our own BVH writer (exact local rotations and root path, no
data needed); the CMU walk's own bone geometry (knee flexion = angle between thigh and shank
bone vectors, hip flexion = thigh bone in the BVH pelvis frame); scipy's Slerp for resampling.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation, Slerp

from torchmocap import names
from torchmocap.body import load_repository
from torchmocap.errors import ConfigError, TorchmocapError
from torchmocap.io.bvh import bvh_forward_kinematics, read_bvh, write_bvh
from torchmocap.kinematics import joint_angles, segment_frames
from torchmocap.synthetic.motions import Motion, gait, ground
from torchmocap.synthetic.retarget import bvh_motion, resample_motion, retarget_bvh, world_to_local

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CMU = SHARED / "mocap" / "cmu_12_01_walk.bvh"
SI = names.SEGMENT_INDEX


@pytest.fixture(scope="module")
def model():
    return load_repository().model(0).double()


def _angle_deg(Ra: torch.Tensor, Rb: torch.Tensor) -> torch.Tensor:
    """(...,) rotation angle of Ra^T Rb in degrees."""
    rel = Ra.transpose(-1, -2) @ Rb
    c = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.arccos(c))


# --------------------------------------------------------------------------- no data needed
def _self_map() -> dict:
    """Our own segments as BVH joints (what write_bvh writes)."""
    m = {
        "pelvis": (("pelvis",), ("right_thigh", "left_thigh")),
        "trunk": (("trunk",), ("trunk", "head")),
        "head": (("head",), ("head", "head.end")),
    }
    for s in ("left", "right"):
        m[f"{s}_upper_arm"] = ((f"{s}_upper_arm",), (f"{s}_upper_arm", f"{s}_forearm"))
        m[f"{s}_forearm"] = ((f"{s}_forearm",), (f"{s}_forearm", f"{s}_hand"))
        m[f"{s}_hand"] = ((f"{s}_hand",), (f"{s}_hand", f"{s}_hand.end"))
        m[f"{s}_thigh"] = ((f"{s}_thigh",), (f"{s}_thigh", f"{s}_shank"))
        m[f"{s}_shank"] = ((f"{s}_shank",), (f"{s}_shank", f"{s}_foot"))
        m[f"{s}_foot"] = ((f"{s}_foot",), (f"{s}_foot", f"{s}_foot.end"))
    return m


def _write(path, model, poses):
    """write_bvh with End Sites along the leaf segments' long axes (our rest bone directions)."""
    F = model.rest_frames
    ends = {"head": 0.1 * F[SI["head"], :3, 2]}
    for s in ("left", "right"):
        for part in ("hand", "foot"):
            ends[f"{s}_{part}"] = -0.1 * F[SI[f"{s}_{part}"], :3, 2]
    write_bvh(path, model.joints, poses, 50.0, units="cm",
              end_offsets={k: v.numpy() for k, v in ends.items()})
    return path


@pytest.fixture(scope="module")
def round_trip(model, tmp_path_factory):
    """A procedural gait written as BVH by write_bvh (its rest pose = our rest pose)."""
    motion = gait(40, fps=50.0)
    poses = model.forward_kinematics(motion.local_rotations, motion.root_translation)
    return motion, _write(tmp_path_factory.mktemp("bvh") / "gait.bvh", model, poses)


class TestRoundTrip:
    def test_local_rotations_and_root_path(self, model, round_trip):
        motion, path = round_trip
        out = retarget_bvh(path, model, units="cm", joint_map=_self_map(), heading="rest")
        assert out.num_frames == motion.num_frames and out.fps == pytest.approx(50.0, rel=1e-6)
        err = _angle_deg(out.local_rotations, motion.local_rotations)
        assert float(err.max()) < 1e-3  # BVH text holds 8 decimals of degrees
        ref = motion.root_translation.clone()
        ref = ref - 0.5 * (ref[0] + ref[-1])
        ref[:, 2] = 0
        assert torch.allclose(out.root_translation, ref, atol=1e-6)
        assert out.leg_ratio == pytest.approx(1.0, abs=1e-9)

    def test_heading_path_turns_the_walk_onto_x(self, model, round_trip, tmp_path):
        motion, _ = round_trip
        # the same gait turned by 70 degrees about z: heading="path" must undo the turn
        yaw = torch.tensor(np.radians(70.0), dtype=torch.float64)
        c, s = torch.cos(yaw), torch.sin(yaw)
        Rz = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)
        rot = motion.local_rotations.clone()
        F0 = model.rest_frames[0, :3, :3]
        rot[:, 0] = F0.T @ Rz @ F0 @ rot[:, 0]
        c0 = model.rest_frames[0, :3, 3]
        tr = (Rz @ (motion.root_translation + c0).T).T - c0
        poses = model.forward_kinematics(rot, tr)
        path = tmp_path / "turned.bvh"
        write_bvh(path, model.joints, poses, 50.0, units="cm")
        out = retarget_bvh(path, model, units="cm", joint_map=_self_map(), heading="path")
        d = out.root_translation[-1] - out.root_translation[0]
        assert float(d[0]) > 0.5 and abs(float(d[1])) < 1e-6
        ref = retarget_bvh(path, model, units="cm", joint_map=_self_map(), heading="rest")
        # the same motion up to one turn of the whole body about z
        net = np.degrees(np.arctan2(float((ref.root_translation[-1] - ref.root_translation[0])[1]),
                                    float((ref.root_translation[-1] - ref.root_translation[0])[0])))
        d0 = motion.root_translation[-1] - motion.root_translation[0]
        assert net == pytest.approx(70.0 + np.degrees(np.arctan2(float(d0[1]), float(d0[0]))), abs=1e-4)
        # and the pelvis turned back by the net heading
        a = np.radians(net)
        back = torch.tensor([[np.cos(a), np.sin(a), 0], [-np.sin(a), np.cos(a), 0], [0, 0, 1]],
                            dtype=torch.float64)
        W_out = F0 @ out.local_rotations[:, 0] @ F0.T
        W_ref = F0 @ ref.local_rotations[:, 0] @ F0.T
        assert float(_angle_deg(W_out, back @ W_ref).max()) < 1e-3
        assert float(_angle_deg(out.local_rotations[:, 1:], ref.local_rotations[:, 1:]).max()) < 1e-3

    def test_in_place_keeps_the_rest_facing(self, model, tmp_path):
        motion = gait(20, fps=50.0)
        poses = model.forward_kinematics(motion.local_rotations, torch.zeros_like(motion.root_translation))
        path = _write(tmp_path / "in_place.bvh", model, poses)
        out = retarget_bvh(path, model, units="cm", joint_map=_self_map(), heading="path")
        assert float(_angle_deg(out.local_rotations, motion.local_rotations).max()) < 1e-3

    def test_missing_joints_are_named(self, model, round_trip):
        _, path = round_trip
        with pytest.raises(TorchmocapError, match="LeftUpLeg"):
            retarget_bvh(path, model, units="cm")

    def test_bad_options(self, model, round_trip):
        _, path = round_trip
        with pytest.raises(ConfigError, match="select nothing"):
            retarget_bvh(path, model, units="cm", joint_map=_self_map(), start=1000)
        with pytest.raises(ConfigError, match="step"):
            retarget_bvh(path, model, units="cm", joint_map=_self_map(), step=0)
        with pytest.raises(ConfigError, match="leg segments"):
            retarget_bvh(path, model, units="cm", joint_map={"pelvis": _self_map()["pelvis"]})
        with pytest.raises(ConfigError, match="heading"):
            retarget_bvh(path, model, units="cm", joint_map=_self_map(), heading="north")
        with pytest.raises(TorchmocapError, match="not found"):
            retarget_bvh(path.with_name("nope.bvh"), model)


def test_world_to_local_inverts_forward_kinematics(model):
    motion = gait(5, fps=30.0)
    poses = model.forward_kinematics(motion.local_rotations, motion.root_translation)
    local = world_to_local(poses[..., :3, :3], model.rest_frames)
    # the stored rest frames are orthonormal to ~1e-7 (float32 assets)
    assert torch.allclose(local, motion.local_rotations, atol=1e-6)


def test_resample_matches_scipy_slerp(model):
    motion = gait(30, fps=30.0)
    out = resample_motion(motion, 47.0)
    n = int(np.floor(29 * 47.0 / 30.0)) + 1
    assert out.num_frames == n and out.fps == 47.0
    t_src = np.arange(30) / 30.0
    t_new = np.arange(n) / 47.0
    for s in (SI["left_thigh"], SI["right_shank"], SI["pelvis"]):
        ref = Slerp(t_src, Rotation.from_matrix(motion.local_rotations[:, s].numpy()))(t_new).as_matrix()
        assert np.abs(out.local_rotations[:, s].numpy() - ref).max() < 1e-9
    ref_x = np.interp(t_new, t_src, motion.root_translation[:, 0].numpy())
    assert np.abs(out.root_translation[:, 0].numpy() - ref_x).max() < 1e-12
    with pytest.raises(ConfigError):
        resample_motion(motion, 0.0)


# --------------------------------------------------------------------------- CMU walk
@pytest.fixture(scope="module")
def cmu(model):
    if not CMU.is_file():
        pytest.skip("../shared/data/mocap/cmu_12_01_walk.bvh is absent")
    motion = retarget_bvh(CMU, model, start=1)  # frame 0 of the cgspeed files is a T-pose
    grounded = ground(motion, model)
    poses = model.forward_kinematics(grounded.local_rotations, grounded.root_translation)
    bvh = read_bvh(CMU, units="in")
    bvh["motion"] = bvh["motion"][1:]
    pos, rot = bvh_forward_kinematics(bvh, up="y")
    return motion, grounded, poses, bvh, pos, rot


def _bvh_knee_flexion(bvh, pos, S):
    ix = {n: i for i, n in enumerate(bvh["names"])}
    th = pos[:, ix[S + "Leg"]] - pos[:, ix[S + "UpLeg"]]
    sh = pos[:, ix[S + "Foot"]] - pos[:, ix[S + "Leg"]]
    c = (th * sh).sum(-1) / np.linalg.norm(th, axis=-1) / np.linalg.norm(sh, axis=-1)
    # the CMU knee is a hinge and its rest thigh and shank are collinear: the angle between the
    # bones is the flexion
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _bvh_hip_flexion(bvh, pos, S):
    """Thigh bone in the BVH pelvis, its sagittal angle from straight down (degrees).

    The pelvis orientation comes from joint positions only (the Hips/LeftUpLeg/RightUpLeg
    triangle, which moves rigidly with the BVH root), as a delta from the BVH rest pose.
    """
    ix = {n: i for i, n in enumerate(bvh["names"])}
    rest = dict(bvh, motion=np.zeros((1, bvh["motion"].shape[1])))
    rpos, _ = bvh_forward_kinematics(rest, up="y")

    def frame(p):
        lh, rh, h = p[:, ix["LeftUpLeg"]], p[:, ix["RightUpLeg"]], p[:, ix["Hips"]]
        y = _unit(lh - rh)
        n = _unit(np.cross(y, h - 0.5 * (lh + rh)))
        return np.stack([n, y, np.cross(n, y)], -1)

    Rh = frame(pos) @ frame(rpos)[0].T  # (T, 3, 3) pelvis rotation from the rest
    left = rpos[0, ix["LeftUpLeg"]] - rpos[0, ix["RightUpLeg"]]
    up = np.array([0.0, 0.0, 1.0])
    left = _unit(left - (left @ up) * up)
    fwd = np.cross(left, up)
    th = pos[:, ix[S + "Leg"]] - pos[:, ix[S + "UpLeg"]]
    u = np.einsum("tba,tb->ta", Rh, th)  # in the pelvis's rest axes
    return np.degrees(np.arctan2(u @ fwd, -(u @ up)))


class TestCMUWalk:
    def test_rotations_are_orthonormal(self, cmu):
        motion = cmu[0]
        R = motion.local_rotations
        assert R.shape == (523, 15, 3, 3) and R.dtype == torch.float64
        eye = torch.eye(3, dtype=R.dtype)
        assert float((R.transpose(-1, -2) @ R - eye).abs().max()) < 1e-10
        assert float((torch.linalg.det(R) - 1).abs().max()) < 1e-10
        assert motion.fps == pytest.approx(120.0, rel=1e-4)

    @pytest.mark.parametrize("side", ["left", "right"])
    def test_knee_flexion_follows_the_bvh(self, model, cmu, side):
        _, _, poses, bvh, pos, _ = cmu
        fr = segment_frames(poses, model.rest_frames)
        ours = joint_angles(fr[:, SI[f"{side}_thigh"]], fr[:, SI[f"{side}_shank"]], f"{side}_knee")
        ref = _bvh_knee_flexion(bvh, pos, side.capitalize())
        assert ref.max() > 60  # a real walk: swing-phase knee flexion
        rms = float(np.sqrt(((ours[:, 0].numpy() - ref) ** 2).mean()))
        assert rms < 2.0, f"{side} knee flexion RMS {rms:.3f} deg"

    @pytest.mark.parametrize("side", ["left", "right"])
    def test_hip_flexion_follows_the_bvh(self, model, cmu, side):
        _, _, poses, bvh, pos, _ = cmu
        fr = segment_frames(poses, model.rest_frames)
        ours = joint_angles(fr[:, SI["pelvis"]], fr[:, SI[f"{side}_thigh"]], f"{side}_hip")
        ref = _bvh_hip_flexion(bvh, pos, side.capitalize())
        assert ref.max() - ref.min() > 30
        rms = float(np.sqrt(((ours[:, 0].numpy() - ref) ** 2).mean()))
        assert rms < 3.0, f"{side} hip flexion RMS {rms:.3f} deg"

    def test_feet_on_the_floor(self, model, cmu):
        _, grounded, poses, *_ = cmu
        lows = []
        for seg in ("left_foot", "right_foot"):
            sel = model.labels == SI[seg]
            P = poses[:, SI[seg]]
            lows.append((P[:, 2, :3] @ model.vertices[sel].T + P[:, 2, 3:4]).amin(-1))
        low = torch.stack(lows, -1)  # (T, 2)
        assert float(low.amin(-1).abs().max()) < 1e-9  # one foot touches z = 0 in every frame
        for k in range(2):  # each foot has a stance phase and a swing phase
            assert float((low[:, k] < 0.01).double().mean()) > 0.2
            assert 0.03 < float(low[:, k].max()) < 0.3
        every = model.pose_rigid(poses)[..., 2]  # nothing goes below the floor
        assert float(every.amin()) > -0.02

    def test_pelvis_walks_forward_along_x(self, model, cmu):
        motion, _, poses, bvh, pos, _ = cmu
        o = (poses[:, 0, :3, :3] @ model.rest_frames[0, :3, 3] + poses[:, 0, :3, 3]).numpy()
        dur = (motion.num_frames - 1) / motion.fps
        speed = (o[-1, 0] - o[0, 0]) / dur
        assert 0.6 < speed < 1.6
        assert abs(o[-1, 1] - o[0, 1]) < 0.05 * (o[-1, 0] - o[0, 0])
        assert np.all(np.diff(o[::12, 0]) > 0)  # forwards in every 0.1 s
        # the BVH's own hips speed, scaled by the leg-length ratio
        ix = {n: i for i, n in enumerate(bvh["names"])}
        mid = 0.5 * (pos[:, ix["LeftUpLeg"]] + pos[:, ix["RightUpLeg"]])
        bvh_speed = np.linalg.norm((mid[-1] - mid[0])[:2]) / dur
        assert speed == pytest.approx(motion.leg_ratio * bvh_speed, rel=1e-6)
        # the pelvis faces +X on average
        assert float(poses[:, 0, 0, 0].mean()) > 0.95
        # the stance foot barely slides: the root path is scaled consistently with the legs
        feet = [SI["left_foot"], SI["right_foot"]]
        ank = model.joints[[names.JOINT_INDEX["left_ankle"], names.JOINT_INDEX["right_ankle"]]]
        A = poses[:, feet]
        a = (A[..., :3, :3] @ ank.unsqueeze(-1)).squeeze(-1) + A[..., :3, 3]  # (T, 2, 3)
        v = (torch.diff(a[..., :2], dim=0).norm(dim=-1) * motion.fps).amin(-1)  # slower foot
        assert float(v.median()) < 0.25 * speed

    def test_resampled_and_sliced(self, model, cmu):
        # heading="path" follows the net displacement of the selected frames: keep the file's
        full = retarget_bvh(CMU, model, start=1, heading="rest")
        out = retarget_bvh(CMU, model, fps=60.0, start=1, stop=241, heading="rest")
        assert out.fps == 60.0 and out.num_frames == 120
        err = _angle_deg(out.local_rotations, full.local_rotations[0:240:2])
        assert float(err.max()) < 0.5  # the file's rate is 120.0005 Hz, not exactly 2 x 60
        step = retarget_bvh(CMU, model, start=10, stop=100, step=3)
        assert step.num_frames == 30 and step.fps == pytest.approx(40.0, rel=1e-4)

    def test_named_motion(self, model, cmu, monkeypatch):
        monkeypatch.setenv("TORCHMOCAP_DATA", str(SHARED))
        m = bvh_motion("cmu_walk", model, frames=50, fps=60.0)
        assert isinstance(m, Motion) and m.num_frames == 50 and m.name == "cmu_walk"
        ref = retarget_bvh(CMU, model, start=1, fps=60.0)  # skips the T-pose frame 0
        assert torch.allclose(m.local_rotations, ref.local_rotations[:50])
        monkeypatch.setenv("TORCHMOCAP_DATA", "/nonexistent")
        with pytest.raises(ConfigError, match="TORCHMOCAP_DATA"):
            bvh_motion("cmu_walk", model)
