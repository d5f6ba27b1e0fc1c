"""Synthetic captures: rasteriser, scene, procedural motions, capture writer
(torchmocap.render, torchmocap.synthetic.scene/motions/synth)."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

from torchmocap.utils import torch_threads
from torchmocap import kinematics, names, render
from torchmocap.synthetic import motions, synth
from torchmocap.synthetic.scene import background_plates, make_scene, render_frames
from torchmocap.cameras import CameraRig, ring_rig
from torchmocap.errors import ConfigError, ShapeError

SMALL = (160, 120)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0


def distorted_ring(C: int = 4, k1: float = -0.12, size=SMALL) -> CameraRig:
    rig = ring_rig(C, radius=3.0, size=size)
    dist = torch.zeros(C, 5, dtype=rig.dtype)
    dist[:, 0] = k1
    dist[:, 1] = 0.03
    return CameraRig(rig.names, rig.K, rig.R, rig.t, dist, rig.sizes)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Rendering is many small tensor ops: on a shared CPU, one intra-op thread is several times
    faster than two that contend. Restored after this module."""
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def mann():
    return synth.mannequin(sections=12)


@pytest.fixture(scope="module")
def anny():
    from torchmocap.body import load_repository

    return load_repository().model(40, dtype=torch.float64)


# --------------------------------------------------------------------------- renderer
class TestMasks:
    def test_sphere_matches_analytic_silhouette_with_distortion(self):
        rig = distorted_ring()
        center = torch.tensor([0.2, -0.1, 1.0], dtype=torch.float64)
        r = 0.45
        m = trimesh.creation.icosphere(subdivisions=4, radius=r)
        v = torch.tensor(m.vertices) + center
        masks = render.render_masks(v, torch.tensor(m.faces), rig).numpy()
        # analytic: the pixel's (undistorted) ray passes within r of the sphere centre
        W, H = SMALL
        vv, uu = np.mgrid[0:H, 0:W]
        pix = torch.tensor(np.stack([uu, vv], -1).reshape(1, -1, 2), dtype=torch.float64).expand(4, -1, -1)
        o, d = rig.pixel_to_ray(pix)
        oc = center - o  # (C, 3)
        along = (d * oc[:, None]).sum(-1)
        dist2 = (oc[:, None] ** 2).sum(-1) - along ** 2
        ref = ((dist2 < r * r) & (along > 0)).reshape(4, H, W).numpy()
        for c in range(4):
            assert ref[c].sum() > 1000
            assert iou(masks[c], ref[c]) >= 0.98, c

    def test_cube_matches_ray_box_intersection(self):
        rig = ring_rig(3, radius=3.0, size=SMALL)
        lo, hi = np.array([-0.3, -0.4, 0.5]), np.array([0.3, 0.2, 1.4])
        box = trimesh.creation.box(bounds=np.stack([lo, hi]))
        masks = render.render_masks(torch.tensor(box.vertices), torch.tensor(box.faces), rig).numpy()
        W, H = SMALL
        vv, uu = np.mgrid[0:H, 0:W]
        pix = torch.tensor(np.stack([uu, vv], -1).reshape(1, -1, 2), dtype=torch.float64).expand(3, -1, -1)
        o, d = rig.pixel_to_ray(pix, undistort=False)
        o, d = o.numpy()[:, None], d.numpy()
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        tmin = np.minimum(t1, t2).max(-1)
        tmax = np.maximum(t1, t2).min(-1)
        ref = ((tmax >= tmin) & (tmax > 0)).reshape(3, H, W)
        for c in range(3):
            assert ref[c].sum() > 1000
            assert iou(masks[c], ref[c]) >= 0.98, c

    def test_backface_culling_same_silhouette_for_closed_mesh(self, mann):
        rig = ring_rig(2, size=SMALL)
        a = render.render_masks(mann.vertices, mann.faces, rig, cull_backfaces=False)
        b = render.render_masks(mann.vertices, mann.faces, rig, cull_backfaces=True)
        assert a.sum() > 500
        assert iou(a.numpy(), b.numpy()) >= 0.995

    def test_behind_camera_and_empty(self):
        rig = ring_rig(1, size=SMALL)
        # a triangle behind the camera (cam01 sits at +x looking towards -x)
        v = torch.tensor([[6.0, 0, 1], [6.0, 1, 1], [6.0, 0, 2]], dtype=torch.float64)
        m = render.render_masks(v, torch.tensor([[0, 1, 2]]), rig)
        assert m.shape == (1, SMALL[1], SMALL[0]) and not m.any()

    def test_depth_order_nearest_wins(self):
        rig = ring_rig(1, radius=3.0, size=SMALL)  # cam01 at (3, 0, 1.5) looking at (0, 0, 1)
        near = trimesh.creation.box(bounds=[[0.9, -0.1, 0.9], [1.1, 0.1, 1.1]])
        far = trimesh.creation.box(bounds=[[-0.5, -0.6, 0.4], [-0.3, 0.6, 1.6]])
        v = torch.tensor(np.concatenate([near.vertices, far.vertices]))
        f = torch.tensor(np.concatenate([near.faces, far.faces + len(near.vertices)]))
        r = render.rasterize(v, f, rig)
        uv, z = rig.project(torch.tensor([[1.1, 0.0, 1.0]], dtype=torch.float64))
        u, vv = (int(round(x)) for x in uv[0, 0].tolist())
        assert int(r.face[0, vv, u]) < len(near.faces)
        assert abs(float(r.depth[0, vv, u]) - float(z[0, 0])) < 1e-3

    def test_mixed_sizes_rejected(self):
        rig = ring_rig(2, size=SMALL)
        rig.sizes[1] = torch.tensor([80, 60])
        with pytest.raises(ShapeError, match="same image size"):
            render.render_masks(torch.zeros(3, 3, dtype=torch.float64), torch.tensor([[0, 1, 2]]), rig)


    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
    def test_cuda_matches_cpu(self, mann):
        rig = ring_rig(2, size=SMALL)
        a = render.rasterize(mann.vertices, mann.faces, rig)
        b = render.rasterize(mann.vertices.cuda(), mann.faces.cuda(), rig.to("cuda"))
        assert torch.equal(a.face, b.face.cpu())
        assert torch.allclose(a.bary, b.bary.cpu(), atol=1e-9)


class TestFrames:
    def test_frames_minus_plates_give_masks(self, anny):
        rig = ring_rig(4, size=SMALL)
        scene = make_scene(rig, seed=1)
        verts = anny.vertices
        frames, masks = render_frames(verts, anny.faces, rig, scene,
                                      render.segment_vertex_colors(anny.labels))
        plates = background_plates(scene)
        assert frames.shape == (4, SMALL[1], SMALL[0], 3) and frames.dtype == np.uint8
        diff = np.abs(frames.astype(int) - plates.astype(int)).max(-1)
        simple = diff > 8
        for c in range(4):
            assert masks[c].sum() > 300
            assert iou(simple[c], masks[c]) >= 0.98, c
        try:
            from torchmocap.silhouettes import foreground_mask
        except ImportError:  # pragma: no cover - the module is optional for this test
            return
        # the project's background subtraction thresholds (intensity, colour, shadow suppression)
        # at 160x120; the full clean-up is checked at VGA in the next test
        fr = torch.from_numpy(frames).permute(0, 3, 1, 2)[None]
        pl = torch.from_numpy(plates).permute(0, 3, 1, 2)
        sil = foreground_mask(fr, pl)[0].numpy()
        for c in range(4):
            assert iou(sil[c], masks[c]) >= 0.98, c

    def test_background_subtraction_matches_exact_masks_at_vga(self, anny):
        """The full ``subtract_background`` (thresholds, opening, closing, components, hole
        filling) with a run config's default ``silhouettes.params`` (the ``FIDELITY`` clean-up),
        against the renderer's exact masks, at VGA, on the benchmark's ring, in the views where
        the closed loops between limbs are largest. The clean-up of the first landings
        (``PIXEL_CLEANUP``: every hole filled, 3-pixel closing) is checked to be worse here, so
        that this test can fail."""
        from torchmocap.config import load_config
        from torchmocap.silhouettes import (FIDELITY, PIXEL_CLEANUP, SilhouetteParams, fill_holes, mask_iou,
                                            subtract_background)

        demo = Path(__file__).resolve().parents[1] / "torchmocap" / "configs" / "demo.yaml"
        cfg = load_config(demo, ["silhouettes.method=plate"])
        params = SilhouetteParams(**dict(cfg.silhouettes.params))  # as Pipeline._silhouette_params
        assert all(getattr(params, k) == v for k, v in FIDELITY.items())
        rig = ring_rig(8, radius=4.0, height=1.6, target_height=0.9, size=(640, 480)).select([1, 3, 6])
        scene = make_scene(rig, seed=1)
        plate = torch.from_numpy(background_plates(scene)).permute(0, 3, 1, 2)
        cols = render.segment_vertex_colors(anny.labels).float()
        rig32 = rig.to(dtype=torch.float32)
        poses = {"rest": anny.vertices}
        for name, T, t in (("gait", 30, 7), ("throw", 24, 14)):  # arms swinging / raised, a stride
            m = motions.ground(motions.get_motion(name, T, 30.0), anny)
            poses[f"{name}[{t}]"] = anny.pose_lbs(anny.forward_kinematics(m.local_rotations, m.root_translation)[t])
        old = SilhouetteParams(**PIXEL_CLEANUP)  # radii in pixels, every hole filled
        worst_old, loops = 1.0, 0.0
        for pose, verts in poses.items():
            frames, exact = render_frames(verts.float(), anny.faces, rig32, scene, cols, cull_backfaces=True)
            fr = torch.from_numpy(frames).permute(0, 3, 1, 2)[None]
            exact = torch.from_numpy(exact)
            assert (exact.flatten(1).sum(1) > 10000).all()
            got = subtract_background(fr, plate, params)[0]
            iou = mask_iou(got, exact)
            assert (iou >= 0.98).all(), (pose, iou)
            worst_old = min(worst_old, float(mask_iou(subtract_background(fr, plate, old)[0], exact).min()))
            loops = max(loops, float(((fill_holes(exact) & ~exact).flatten(1).sum(1) / exact.flatten(1).sum(1)).max()))
        # the scenes hold real loops between limbs (> 3 % of a mask) that the old clean-up
        # (every hole filled, a 3-pixel closing) gets wrong
        assert loops > 0.03
        assert worst_old < 0.98

    def test_shadow_only_darkens_the_floor(self, anny):
        rig = ring_rig(2, size=SMALL)
        scene = make_scene(rig, seed=2)
        cols = render.segment_vertex_colors(anny.labels)
        plain, m0 = render_frames(anny.vertices, anny.faces, rig, scene, cols)
        shad, m1 = render_frames(anny.vertices, anny.faces, rig, scene, cols, shadow_strength=0.5)
        assert (m0 == m1).all()
        bg = ~m0
        a, b = plain[bg].astype(float), shad[bg].astype(float)
        assert (b <= a + 1e-9).all()
        darker = (a - b).max(-1) > 3
        assert darker.sum() > 20  # a shadow is there
        # same chromaticity: channel ratios preserved up to rounding
        ratio = b[darker] / np.maximum(a[darker], 1)
        assert np.abs(ratio - ratio.mean(-1, keepdims=True)).max() < 0.05
        # only floor pixels are darkened
        floor = np.isfinite(scene.floor_xy.numpy()[..., 0])[bg]
        assert floor[darker].all()

    def test_scene_of_another_rig_rejected(self, mann):
        scene = make_scene(ring_rig(2, size=SMALL))
        with pytest.raises(ShapeError, match="make_scene"):
            render_frames(mann.vertices, mann.faces, ring_rig(3, size=SMALL), scene,
                          render.segment_vertex_colors(mann.labels))

    def test_scene_is_world_consistent_and_seeded(self):
        rig = ring_rig(2, size=SMALL)
        s1, s2, s3 = make_scene(rig, seed=4), make_scene(rig, seed=4), make_scene(rig, seed=5)
        assert torch.equal(s1.plates, s2.plates)
        assert not torch.equal(s1.plates, s3.plates)
        # a floor point seen by camera 0 projects where its floor_xy says
        fxy = s1.floor_xy[0]
        v, u = 100, 80
        p = torch.tensor([[float(fxy[v, u, 0]), float(fxy[v, u, 1]), 0.0]], dtype=torch.float64)
        uv, _ = rig.project(p)
        assert torch.allclose(uv[0, 0], torch.tensor([u, v], dtype=torch.float64), atol=1e-3)


# --------------------------------------------------------------------------- motions
class TestMotions:
    @pytest.mark.parametrize("name", sorted(motions.MOTIONS))
    def test_shapes_orthonormal_deterministic(self, name):
        m = motions.get_motion(name, 45, 30.0)
        assert m.local_rotations.shape == (45, names.NUM_SEGMENTS, 3, 3)
        assert m.root_translation.shape == (45, 3)
        R = m.local_rotations
        eye = torch.eye(3, dtype=R.dtype)
        assert (R @ R.transpose(-1, -2) - eye).abs().max() < 1e-12
        assert (torch.linalg.det(R) - 1).abs().max() < 1e-12
        m2 = motions.get_motion(name, 45, 30.0)
        assert torch.equal(m.local_rotations, m2.local_rotations)
        assert torch.equal(m.root_translation, m2.root_translation)
        assert m.times[-1] == pytest.approx(44 / 30.0)

    def test_gait_amplitudes(self):
        m = motions.gait(132, 120.0)  # one stride at 1.1 s
        knee = m.angles["left_knee"][:, 0]
        hip = m.angles["left_hip"][:, 0]
        assert 55 <= float(knee.max()) <= 70 and float(knee.min()) < 10
        assert 25 <= float(hip.max()) <= 35 and -15 <= float(hip.min()) <= -5
        # the ungrounded root path walks along +x at the requested speed
        v = (m.root_translation[-1, 0] - m.root_translation[0, 0]) / (m.times[-1] - m.times[0])
        assert float(v) == pytest.approx(1.3, rel=1e-6)

    def test_planted_gait_does_not_slide(self, anny):
        m = motions.ground(motions.gait(150, 60.0), anny)
        assert m.contact == "walk"
        poses = anny.forward_kinematics(m.local_rotations, m.root_translation)
        ank = anny.posed_joints(poses)[:, [names.JOINT_INDEX["left_ankle"], names.JOINT_INDEX["right_ankle"]]]
        vx = torch.diff(ank[..., 0], dim=0) * 60.0  # (T-1, 2) m/s
        assert vx.min() > -1e-9  # no foot ever slides backwards
        assert vx.abs().amin(-1).max() < 1e-9  # one foot is always still along x
        speed = float((m.root_translation[-1, 0] - m.root_translation[0, 0]) / m.times[-1])
        assert 0.8 < speed < 1.4
        # swing feet move forwards at several times the walking speed
        assert float(vx.max()) > 3 * speed

    def test_turn_is_a_full_pivot(self, anny):
        m = motions.ground(motions.turn(181, 60.0, duration=3.0), anny)
        poses = anny.forward_kinematics(m.local_rotations, m.root_translation)
        fwd = poses[:, 0, :3, 0]  # pelvis x axis in the world
        ang = torch.atan2(fwd[:, 1], fwd[:, 0])
        total = torch.diff(ang).remainder(2 * math.pi)
        total = torch.where(total > math.pi, total - 2 * math.pi, total).sum()
        assert math.degrees(float(total)) == pytest.approx(360.0, abs=1.0)

    def test_pivot_turns_120_degrees_with_a_knee_lifted(self, anny):
        m = motions.ground(motions.pivot(121, 60.0, duration=2.0), anny)
        poses = anny.forward_kinematics(m.local_rotations, m.root_translation)
        fwd = poses[:, 0, :3, 0]
        ang = torch.rad2deg(torch.atan2(fwd[:, 1], fwd[:, 0]))
        assert float(ang[0]) == pytest.approx(30.0, abs=0.5) and float(ang[-1]) == pytest.approx(150.0, abs=0.5)
        J = anny.posed_joints(poses)
        ji = names.JOINT_INDEX
        # mid-turn the left knee is lifted above its hip's height minus a thigh (the hip flexed ~70 deg)
        knee_lift = J[:, ji["left_knee"], 2] - J[0, ji["left_knee"], 2]
        assert 0.15 < float(knee_lift.max()) < 0.45
        # the right wrist rises above the head's base (the neck) while the pelvis stays near the origin
        assert float((J[:, ji["right_wrist"], 2] - J[:, ji["neck"], 2]).max()) > 0.1
        assert float(poses[:, 0, :2, 3].norm(dim=-1).max()) < 0.15

    def test_jacks_raise_the_arms_and_spread_the_feet_in_place(self, anny):
        m = motions.ground(motions.jacks(37, 30.0, period=1.2), anny)
        poses = anny.forward_kinematics(m.local_rotations, m.root_translation)
        J = anny.posed_joints(poses)
        ji = names.JOINT_INDEX
        wrists = J[:, [ji["left_wrist"], ji["right_wrist"]], 2]
        shoulders = J[:, [ji["left_shoulder"], ji["right_shoulder"]], 2]
        top = 18  # t = 0.6 s, half a period: arms up, legs spread
        assert (wrists[0] < shoulders[0] - 0.3).all()  # hanging at the start
        assert (wrists[top] > J[top, ji["neck"], 2] + 0.1).all()  # above the head at the top
        # the ankles spread by about 2 * leg length * sin(15 deg) (a slight knee bend shortens it)
        gap = (J[:, ji["left_ankle"], :2] - J[:, ji["right_ankle"], :2]).norm(dim=-1)
        leg = float((anny.joints[ji["left_hip"]] - anny.joints[ji["left_ankle"]]).norm())
        assert float(gap[top] - gap[0]) == pytest.approx(2 * leg * math.sin(math.radians(15.0)), rel=0.3)
        # standing in place: the pelvis does not travel, and the second repetition repeats the first
        pelvis = poses[:, 0, :2, 3]
        assert float((pelvis - pelvis[0]).norm(dim=-1).max()) < 0.02
        assert torch.allclose(J[36], J[0], atol=1e-6)

    def test_lunge_flexes_both_knees_deeply_with_the_feet_planted(self, anny):
        m = motions.ground(motions.lunge(41, 20.0, period=2.0), anny)
        a = m.angles
        bottom = 20  # t = 1 s, half a period
        assert float(a["left_knee"][bottom, 0]) == pytest.approx(95.0)
        assert float(a["right_knee"][bottom, 0]) == pytest.approx(95.0)
        assert float(a["left_hip"][bottom, 0]) == pytest.approx(80.0)
        assert float(a["right_hip"][0, 0]) == pytest.approx(-20.0)  # the rear leg behind at the top
        poses = anny.forward_kinematics(m.local_rotations, m.root_translation)
        J = anny.posed_joints(poses)
        ji = names.JOINT_INDEX
        ank = J[:, [ji["left_ankle"], ji["right_ankle"]], :2].mean(1)
        assert float((ank - ank[0]).norm(dim=-1).max()) < 1e-9  # contact "feet": the ankles' midpoint stays
        # the front foot is ahead of the rear one (a stride), and the pelvis goes down at the bottom
        assert float(J[0, ji["left_ankle"], 0] - J[0, ji["right_ankle"], 0]) > 0.3
        assert float(poses[0, 0, 2, 3] - poses[bottom, 0, 2, 3]) > 0.15
        with pytest.raises(ConfigError, match="front"):
            motions.lunge(5, front="middle")

    def test_rom_turns_every_joint_about_two_axes(self):
        # a joint centre is identifiable from the motion only if it rotates about more than one
        # axis: the rotation vectors of every joint's local rotation must span at least a plane
        from scipy.spatial.transform import Rotation

        m = motions.rom(61, 10.0)
        for joint in names.JOINTS:
            seg = names.SEGMENT_INDEX[names.JOINT_SEGMENTS[joint][1]]
            rv = Rotation.from_matrix(m.local_rotations[:, seg].numpy()).as_rotvec()  # (T, 3)
            sv = np.linalg.svd(rv - rv.mean(0), compute_uv=False) / math.sqrt(len(rv))
            assert math.degrees(sv[1]) > 1.5, (joint, np.degrees(sv))  # rms over the trial
        # the legs take turns: each lifted leg starts and ends at rest, the other knee stays at 5°
        lk, rk = m.angles["left_knee"][:, 0], m.angles["right_knee"][:, 0]
        assert float(lk[:31].max()) > 50 and float(lk[31:].max()) == pytest.approx(5.0)
        assert float(rk[:30].max()) == pytest.approx(5.0) and float(rk[30:].max()) > 50
        assert float(lk[0]) == pytest.approx(5.0) and float(rk[-1]) == pytest.approx(5.0)

    def test_rom_stands_on_one_foot(self, anny):
        m = motions.ground(motions.rom(61, 10.0), anny)
        poses = anny.forward_kinematics(m.local_rotations, m.root_translation)
        verts = anny.pose_rigid(poses)
        lab = anny.labels
        low = {f: verts[:, lab == names.SEGMENT_INDEX[f], 2].amin(-1) for f in ("left_foot", "right_foot")}
        mid_left, mid_right = 15, 45  # the middle of each leg's half
        assert float(low["right_foot"][mid_left]) == pytest.approx(0.0, abs=1e-9)
        assert float(low["left_foot"][mid_left]) > 0.05
        assert float(low["left_foot"][mid_right]) == pytest.approx(0.0, abs=1e-9)
        assert float(low["right_foot"][mid_right]) > 0.05

    @pytest.mark.parametrize("joint", ["left_knee", "right_knee", "left_hip", "right_shoulder", "left_elbow"])
    def test_joint_rotation_inverts_kinematics(self, joint):
        g = torch.Generator().manual_seed(3)
        a = (torch.rand(20, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([2.0, 1.0, 1.0])
        R = motions.joint_rotation(joint, a[:, 0], a[:, 1], a[:, 2])
        eye = torch.eye(3, dtype=torch.float64).expand(20, 3, 3)
        got = kinematics.joint_angles(eye, R, joint)
        assert torch.allclose(got, torch.rad2deg(a), atol=1e-9)

    def test_ankle_rotation_inverts_kinematics(self):
        a = torch.tensor([[0.2, 0.1, -0.05], [-0.3, -0.15, 0.1]], dtype=torch.float64)
        R = motions.joint_rotation("right_ankle", a[:, 0], a[:, 1], a[:, 2])
        foot_rest = motions._ry(torch.tensor(-math.pi / 2, dtype=torch.float64))  # X up, Z posterior
        eye = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
        got = kinematics.joint_angles(eye, foot_rest @ R, "right_ankle")
        assert torch.allclose(got, torch.rad2deg(a), atol=1e-9)

    def test_ground_puts_feet_on_floor_and_plants_squat(self, anny):
        m = motions.ground(motions.squat(90, 30.0), anny)
        poses = anny.forward_kinematics(m.local_rotations, m.root_translation)
        feet = torch.isin(anny.labels, torch.tensor([11, 14]))
        pts = anny.pose_lbs(poses)[:, feet]
        assert pts[..., 2].amin(-1).abs().max() < 1e-9
        ank = anny.posed_joints(poses)[:, [names.JOINT_INDEX["left_ankle"], names.JOINT_INDEX["right_ankle"]]]
        mid = ank[..., :2].mean(-2)
        assert (mid - mid[0]).abs().max() < 1e-9
        assert float(m.root_translation[:, 2].min()) < -0.2  # the pelvis goes down

    def test_squat_valgus_reads_back_as_knee_abduction(self, anny):
        m = motions.ground(motions.squat(46, 30.0, period=3.0, valgus_deg=12.0), anny)
        poses = anny.forward_kinematics(m.local_rotations, m.root_translation)
        world = kinematics.segment_frames(poses, anny.rest_frames)
        rest = anny.rest_frames
        for side in ("left", "right"):
            th, sh = names.SEGMENT_INDEX[f"{side}_thigh"], names.SEGMENT_INDEX[f"{side}_shank"]
            got = kinematics.joint_angles(world[:, th], world[:, sh], f"{side}_knee")
            offset = kinematics.joint_angles(rest[th], rest[sh], f"{side}_knee")
            want = m.angles[f"{side}_knee"]
            assert (got[:, :2] - offset[:2] - want[:, :2]).abs().max() < 1.5
            bottom = int(want[:, 0].argmax())
            assert float(want[bottom, 0]) == pytest.approx(100.0, abs=0.5)
            assert float(got[bottom, 1] - offset[1]) == pytest.approx(-12.0, abs=1.5)  # valgus

    def test_bad_inputs(self):
        with pytest.raises(ConfigError, match="unknown motion"):
            motions.get_motion("moonwalk", 10)
        with pytest.raises(ConfigError, match="frames"):
            motions.gait(0)
        with pytest.raises(ConfigError, match="limb joint"):
            motions.joint_rotation("lumbar", 0.1)


# --------------------------------------------------------------------------- synth
def _hash_tree(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


class TestSynth:
    def test_layout_and_parse(self, tmp_path, anny):
        rig = ring_rig(2, size=SMALL)
        subject = synth.subject_with_own_chain(anny, 0.015, seed=1)
        mo = motions.gait(3, 30.0)
        out = synth.synthesize(tmp_path / "cap", subject, mo, rig, seed=0)
        for cam in rig.names:
            for t in range(3):
                img = cv2.imread(str(out / "images" / cam / f"{t:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert img.shape == (SMALL[1], SMALL[0], 3)
                m = cv2.imread(str(out / "silhouettes" / cam / f"{t:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert m.shape == (SMALL[1], SMALL[0]) and set(np.unique(m)) <= {0, 255} and (m > 0).sum() > 100
            plate = cv2.imread(str(out / "background" / f"{cam}.png"))
            assert plate.shape == (SMALL[1], SMALL[0], 3)
        # ground truth: posed rest joints of the grounded motion
        joints, times = synth.read_ground_truth(out / "ground_truth.csv")
        _, truth = synth.pose_sequence(subject, motions.ground(mo, subject))
        assert joints.shape == (3, 14, 3)
        assert torch.allclose(joints, truth, atol=1e-12)
        assert torch.allclose(times, torch.arange(3, dtype=torch.float64) / 30.0, atol=1e-6)
        info = json.loads((out / "subject.json").read_text())
        assert info["stature_m"] == pytest.approx(float(anny.stature))
        offs = torch.tensor([info["joint_offsets_m"][j] for j in names.JOINTS], dtype=torch.float64)
        assert torch.allclose(offs, subject.joints - anny.joints, atol=1e-12)
        npz = np.load(out / "truth" / "segment_poses.npz")
        assert npz["poses"].shape == (3, 15, 4, 4)
        assert json.loads((out / "capture.json").read_text())["fps"] == 30.0
        # calibration written through the calibration module reads back as the rendering rig
        from torchmocap.calibration import read_calibration

        back = read_calibration(out / "calibration.toml")
        assert back.names == rig.names
        assert torch.allclose(back.K, rig.K) and torch.allclose(back.R, rig.R, atol=1e-12)
        assert torch.allclose(back.t, rig.t, atol=1e-12)
        # the capture reader opens it
        from torchmocap.capture import Capture

        cap = Capture.open(out)
        assert cap.num_frames == 3 and cap.fps == 30.0
        fr = cap.read_frames([0])
        assert tuple(fr.shape[-2:]) == (SMALL[1], SMALL[0])
        assert cap.has_masks and cap.has_background
        m0 = cap.read_masks([0])[0, 0].numpy()
        png = cv2.imread(str(out / "silhouettes" / "cam01" / "000000.png"), cv2.IMREAD_UNCHANGED) > 0
        assert (m0[: png.shape[0], : png.shape[1]] == png).all()

    def test_deterministic_given_seed(self, tmp_path, mann):
        rig = ring_rig(2, size=(96, 72))
        noise = synth.NoiseOptions.parse("hard")
        mo = motions.squat(2, 30.0)
        a = _hash_tree(synth.synthesize(tmp_path / "a", mann, mo, rig, seed=5, noise=noise))
        b = _hash_tree(synth.synthesize(tmp_path / "b", mann, mo, rig, seed=5, noise=noise))
        c = _hash_tree(synth.synthesize(tmp_path / "c", mann, mo, rig, seed=6, noise=noise))
        assert a == b
        assert a["images/cam01/000000.png"] != c["images/cam01/000000.png"]
        assert a["calibration.toml"] != c["calibration.toml"]

    def test_truth_knee_flexion_matches_motion(self, tmp_path, mann):
        # the mannequin's hip, knee and ankle are collinear at rest: the knee angle read from the
        # truth joints is the motion's knee flexion
        rig = ring_rig(1, size=(64, 48))
        mo = motions.gait(8, 30.0)
        out = synth.synthesize(tmp_path / "k", mann, mo, rig, seed=0, write_masks=False)
        J, _ = synth.read_ground_truth(out / "ground_truth.csv")
        for side in ("left", "right"):
            hip, knee, ank = (J[:, names.JOINT_INDEX[f"{side}_{n}"]] for n in ("hip", "knee", "ankle"))
            a, b = hip - knee, ank - knee
            cos = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))
            flex = 180.0 - torch.rad2deg(torch.acos(cos.clamp(-1, 1)))
            assert torch.allclose(flex, mo.angles[f"{side}_knee"][:, 0], atol=1e-5)
        # and the written truth angles reproduce the prescribed knee flexion
        import csv

        rows = [r for r in csv.DictReader((out / "truth" / "angles.csv").open()) if r["joint"] == "left_knee"]
        got = torch.tensor([float(r["flexion"]) for r in rows], dtype=torch.float64)
        assert torch.allclose(got, mo.angles["left_knee"][:, 0], atol=1e-6)

    def test_calibration_error_has_requested_size(self):
        rig = ring_rig(4)
        p = synth.perturb_rig(rig, 0.5, 0.01, 0.02, seed=3)
        dR = p.R @ rig.R.transpose(-1, -2)
        ang = torch.rad2deg(torch.acos(((dR.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
        assert torch.allclose(ang, torch.full((4,), 0.5, dtype=torch.float64), atol=1e-6)
        assert torch.allclose((p.centers - rig.centers).norm(dim=-1), torch.full((4,), 0.01, dtype=torch.float64))
        ratio = p.K[:, 0, 0] / rig.K[:, 0, 0]
        assert torch.allclose((ratio - 1).abs(), torch.full((4,), 0.02, dtype=torch.float64))
        p.validate()

    def test_segmentation_errors_stay_near_the_edge(self):
        mask = np.zeros((120, 160), bool)
        cv2.circle(mask.view(np.uint8), (80, 60), 35, 1, -1)
        rng = np.random.default_rng(0)
        bad = synth.segmentation_errors(mask, 6, 5.0, rng)
        changed = bad != mask
        assert changed.sum() > 20
        dist_in = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
        dist_out = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
        assert np.maximum(dist_in, dist_out)[changed].max() <= 2 * 1.5 * 5.0 + 1.5
        again = synth.segmentation_errors(mask, 6, 5.0, np.random.default_rng(0))
        assert (again == bad).all()

    def test_own_chain_and_clothing(self, mann):
        s = synth.subject_with_own_chain(mann, 0.02, seed=4)
        off = s.joints - mann.joints
        assert torch.allclose(off, s.joint_offsets, atol=1e-14) and off.abs().max() > 0.005
        assert torch.equal(s.vertices, mann.vertices)
        assert torch.allclose(s.rest_frames[names.SEGMENT_INDEX["left_shank"], :3, 3],
                              s.joints[names.JOINT_INDEX["left_knee"]])
        hip, knee = s.joints[names.JOINT_INDEX["left_hip"]], s.joints[names.JOINT_INDEX["left_knee"]]
        z = s.rest_frames[names.SEGMENT_INDEX["left_thigh"], :3, 2]
        assert torch.allclose(z, (hip - knee) / (hip - knee).norm(), atol=1e-12)
        R = s.rest_frames[:, :3, :3]
        assert (R.transpose(-1, -2) @ R - torch.eye(3, dtype=R.dtype)).abs().max() < 1e-12
        s2 = synth.subject_with_own_chain(mann, 0.02, seed=4)
        assert torch.equal(s2.joints, s.joints)
        # no offset: the body module's frames come back
        s0 = synth.subject_with_own_chain(mann, 0.0)
        assert torch.allclose(s0.rest_frames, mann.rest_frames, atol=1e-12)
        c = synth.clothed(mann, 0.01)
        rig = ring_rig(2, size=SMALL)
        a = render.render_masks(mann.vertices, mann.faces, rig).sum()
        b = render.render_masks(c.vertices, c.faces, rig).sum()
        assert b > a

    def test_noise_parse(self):
        n = synth.NoiseOptions.parse("sensor_sigma=2,seg_blobs=3,shadow=0.4")
        assert (n.sensor_sigma, n.seg_blobs, n.shadow) == (2.0, 3, 0.4)
        assert synth.NoiseOptions.parse("none") == synth.NoiseOptions()
        assert synth.NoiseOptions.parse("mild").sensor_sigma > 0
        with pytest.raises(ConfigError, match="key=value"):
            synth.NoiseOptions.parse("bogus=1")
        with pytest.raises(ConfigError, match="number"):
            synth.NoiseOptions.parse("sensor_sigma=abc")
        with pytest.raises(ConfigError, match="shadow"):
            synth.NoiseOptions(shadow=1.5).validate()

    def test_cli_synth(self, tmp_path):
        out = synth.cli_synth(["--out", str(tmp_path / "cli"), "--motion", "turn", "--cameras", "2",
                               "--frames", "2", "--size", "64x48", "--subject", "mannequin",
                               "--noise", "mild"])
        assert (out / "images" / "cam02" / "000001.png").is_file()
        assert (out / "ground_truth.csv").is_file()
        with pytest.raises(ConfigError, match="--size"):
            synth.cli_synth(["--out", str(tmp_path / "x"), "--size", "64by48"])
