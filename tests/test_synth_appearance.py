"""Appearance of synthetic captures (torchmocap.synthetic.appearance, synthesize(appearance=...)):
camouflage colours, dark floor, lighting change, exact masks under truth/."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchmocap import names, render
from torchmocap.cameras import ring_rig
from torchmocap.errors import ConfigError
from torchmocap.synthetic import motions, synth
from torchmocap.synthetic.appearance import (BOTTOM_SEGMENTS, TOP_SEGMENTS, Appearance,
                                             appearance_vertex_colors, background_mean_colors)
from torchmocap.synthetic.scene import make_scene, render_frames
from torchmocap.utils import torch_threads

SIZE = (96, 72)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def mann():
    return synth.mannequin(sections=12)


def _hash_tree(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _posed(model, motion):
    poses, _ = synth.pose_sequence(model, motions.ground(motion, model))
    return [model.pose_lbs(poses[t]) for t in range(motion.num_frames)]


class TestDefaultPath:
    def test_none_is_byte_identical_and_equals_a_segment_colour_render(self, tmp_path, mann):
        rig = ring_rig(2, size=SIZE)
        mo = motions.gait(2, 30.0)
        a = synth.synthesize(tmp_path / "a", mann, mo, rig, seed=3)
        b = synth.synthesize(tmp_path / "b", mann, mo, rig, seed=3, appearance=None)
        ha, hb = _hash_tree(a), _hash_tree(b)
        assert ha == hb
        assert not any(k.startswith("truth/masks") for k in ha)
        assert "appearance" not in json.loads((a / "subject.json").read_text())
        # an independent render with the segment colours gives the written frames
        scene = make_scene(rig, seed=3)
        rig32 = rig.to(dtype=torch.float32)
        light = torch.tensor(render.DEFAULT_LIGHT, dtype=torch.float64)
        cols = render.segment_vertex_colors(mann.labels).float()
        for t, v in enumerate(_posed(mann, mo)):
            frames, _ = render_frames(v.float(), mann.faces, rig32, scene, cols, light,
                                      cull_backfaces=synth._is_closed(mann.faces))
            for c, cam in enumerate(rig.names):
                assert np.array_equal(_rgb(a / "images" / cam / f"{t:06d}.png"), frames[c]), (t, cam)
        # an Appearance with every default: the same images, plates and masks; subject.json says so
        d = synth.synthesize(tmp_path / "d", mann, mo, rig, seed=3, appearance=Appearance())
        hd = _hash_tree(d)
        assert {k: v for k, v in hd.items() if k != "subject.json"} == \
               {k: v for k, v in ha.items() if k != "subject.json"}
        info = json.loads((d / "subject.json").read_text())
        assert info["appearance"]["top"] is None and info["appearance"]["top_rgb"] is None


class TestColours:
    def test_wall_top_and_floor_bottom_are_the_plates_mean_colours(self, tmp_path, mann):
        rig = ring_rig(2, size=SIZE, height=1.0, target_height=0.9)  # sees wall and floor
        mo = motions.stand(1, 30.0)
        app = Appearance(top="wall", bottom="floor")
        out = synth.synthesize(tmp_path / "w", mann, mo, rig, seed=4, appearance=app)
        # measured from the written plates, wall pixels = where the pixel ray misses the floor
        floor_xy = make_scene(rig, seed=4).floor_xy.numpy()
        plates = np.stack([_rgb(out / "background" / f"{cam}.png") for cam in rig.names]).astype(np.float64)
        wall = ~np.isfinite(floor_xy[..., 0])
        assert wall.any() and (~wall).any()
        wall_mean, floor_mean = plates[wall].mean(0), plates[~wall].mean(0)
        info = json.loads((out / "subject.json").read_text())["appearance"]
        assert np.allclose(info["top_rgb"], wall_mean, atol=1e-9)
        assert np.allclose(info["bottom_rgb"], floor_mean, atol=1e-9)
        assert np.allclose(info["wall_mean_rgb"], wall_mean, atol=1e-9)
        # the albedo of every shirt vertex is exactly that colour, the others keep theirs
        means = background_mean_colors(make_scene(rig, seed=4).plates, floor_xy)
        alb, resolved = appearance_vertex_colors(mann.labels, app, means)
        for s in names.SEGMENTS:
            sel = mann.labels == names.SEGMENT_INDEX[s]
            want = wall_mean if s in TOP_SEGMENTS else floor_mean if s in BOTTOM_SEGMENTS \
                else np.array(render.SEGMENT_COLORS[s], float)
            assert np.allclose(alb[sel].numpy(), want / 255.0, atol=1e-12), s
        # rendered shirt pixels have the wall's chromaticity (shading only scales the albedo)
        v = _posed(mann, mo)[0]
        ras = render.rasterize(v, mann.faces, rig)
        img = np.stack([_rgb(out / "images" / cam / "000000.png") for cam in rig.names]).astype(np.float64)
        face_lab = mann.labels[mann.faces].numpy()  # (F, 3)
        trunk = names.SEGMENT_INDEX["trunk"]
        f = ras.face.numpy()
        on_trunk = (f >= 0) & (face_lab[np.clip(f, 0, None)] == trunk).all(-1)
        px = img[on_trunk]
        px = px[px.sum(-1) > 150]
        assert len(px) > 20
        chroma = px / np.linalg.norm(px, axis=-1, keepdims=True)
        assert np.abs(chroma - wall_mean / np.linalg.norm(wall_mean)).max() < 0.02

    def test_rgb_triple_texture_and_dark_floor(self, mann):
        rig = ring_rig(2, size=SIZE, height=1.0)
        s1, s035 = make_scene(rig, seed=2), make_scene(rig, seed=2, floor_gain=0.35)
        on_floor = np.isfinite(s1.floor_xy.numpy()[..., 0])
        a, b = s1.plates.numpy().astype(float), s035.plates.numpy().astype(float)
        assert np.array_equal(a[~on_floor], b[~on_floor])  # the walls do not change
        assert np.abs(b[on_floor] - 0.35 * a[on_floor]).max() <= 1.0  # the floor, within rounding
        means = background_mean_colors(s1.plates, s1.floor_xy)
        alb, res = appearance_vertex_colors(mann.labels, Appearance(bottom=(10, 20, 30)), means)
        assert res == {"top": None, "bottom": (10.0, 20.0, 30.0)}
        sel = mann.labels == names.SEGMENT_INDEX["left_thigh"]
        assert np.allclose(alb[sel].numpy(), np.array([10, 20, 30]) / 255.0)
        tex, _ = appearance_vertex_colors(mann.labels, Appearance(texture_sigma=5.0), means, seed=1)
        plain = render.segment_vertex_colors(mann.labels)
        d = (tex - plain) * 255
        assert 3.5 < float(d.std()) < 6.5 and float(d.abs().max()) < 40
        again, _ = appearance_vertex_colors(mann.labels, Appearance(texture_sigma=5.0), means, seed=1)
        assert torch.equal(tex, again)

    @pytest.mark.parametrize("bad", [dict(top="ceiling"), dict(bottom=(1, 2)), dict(top=(0, 0, 300)),
                                     dict(texture_sigma=-1.0), dict(floor_gain=0.0),
                                     dict(light_change_frame=-1), dict(light_change_frame=1.5),
                                     dict(light_change_gain=float("nan"))])
    def test_bad_options_are_refused(self, bad):
        with pytest.raises(ConfigError, match="appearance"):
            Appearance(**bad).validate()


class TestLightChange:
    def test_frames_from_the_change_are_scaled_by_the_gain(self, tmp_path, mann):
        rig = ring_rig(2, size=SIZE)
        mo = motions.gait(4, 30.0)
        ref = synth.synthesize(tmp_path / "ref", mann, mo, rig, seed=1, noise=synth.NoiseOptions(shadow=0.4))
        lc = synth.synthesize(tmp_path / "lc", mann, mo, rig, seed=1, noise=synth.NoiseOptions(shadow=0.4),
                              appearance=Appearance(light_change_frame=2, light_change_gain=0.8))
        for cam in rig.names:
            # the plates keep the first lighting
            assert np.array_equal(_rgb(ref / "background" / f"{cam}.png"), _rgb(lc / "background" / f"{cam}.png"))
            for t in range(4):
                a = _rgb(ref / "images" / cam / f"{t:06d}.png").astype(np.float64)
                b = _rgb(lc / "images" / cam / f"{t:06d}.png").astype(np.float64)
                if t < 2:
                    assert np.array_equal(a, b), (cam, t)
                else:  # room and subject alike, within rounding
                    assert np.abs(b - 0.8 * a).max() <= 0.5 + 1e-9, (cam, t)
                    assert b.mean() < 0.85 * a.mean()


class TestTruthMasks:
    def test_exact_masks_are_written_under_truth_and_not_read_as_silhouettes(self, tmp_path, mann):
        from torchmocap.capture import Capture

        rig = ring_rig(2, size=SIZE)
        mo = motions.gait(2, 30.0)
        noise = synth.NoiseOptions(seg_blobs=4, seg_blob_radius=4.0)
        out = synth.synthesize(tmp_path / "m", mann, mo, rig, seed=2, noise=noise, write_masks=True,
                               write_truth_masks=True)
        changed = 0
        for t, v in enumerate(_posed(mann, mo)):
            exact = render.render_masks(v.float(), mann.faces, rig.to(dtype=torch.float32),
                                        cull_backfaces=synth._is_closed(mann.faces)).numpy()
            for c, cam in enumerate(rig.names):
                m = cv2.imread(str(out / "truth" / "masks" / cam / f"{t:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert m.shape == (SIZE[1], SIZE[0]) and set(np.unique(m)) <= {0, 255}
                assert np.array_equal(m > 0, exact[c]), (t, cam)
                seg = cv2.imread(str(out / "silhouettes" / cam / f"{t:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
                changed += int((seg != exact[c]).sum())
        assert changed > 0  # the silhouettes/ masks carry the segmentation errors, truth/masks not
        assert json.loads((out / "subject.json").read_text())["truth_masks"] == "truth/masks"
        # without silhouettes/, the capture has no masks: truth/masks is never taken for them
        out2 = synth.synthesize(tmp_path / "n", mann, mo, rig, seed=2, write_masks=False, write_truth_masks=True)
        cap = Capture.open(out2)
        assert not cap.has_masks and cap.has_background
