"""Tests of torchmocap.colour_model: recovering camouflaged body parts with a colour model and a
graph cut, on rendered frames of a repository body against the renderer's exact masks.

The scenes: a repository body (rest pose and a gait stride: B = 2 frames) rendered at 320x240
over the procedural room of :func:`make_scene` in 4 cameras of the benchmark's ring, with
Gaussian sensor noise (sigma 2 uint8 levels in the frames, 1 in the plate, like a plate averaged
over a few frames). In the camouflaged scenes the trunk and the upper arms are coloured, per
camera, with the mean plate colour of the pixels they cover in that camera, so that the shaded
torso reads as the wall (or its shadow) to the plate subtraction.
"""
from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest
import scipy.ndimage as ndi
import torch
from skimage.morphology import convex_hull_image

from torchmocap import names, render
from torchmocap.cameras import ring_rig
from torchmocap.colour_model import floor_mask, graph_cut, refine_with_colour_model
from torchmocap.errors import ConfigError, ShapeError
from torchmocap.render import Raster, rasterize
from torchmocap.silhouettes import clean_masks, mask_iou, subtract_background
from torchmocap.synthetic import motions
from torchmocap.synthetic.scene import Scene, make_scene, render_frames
from torchmocap.utils import torch_threads

SIZE = (320, 240)
CAMOUFLAGED = ("trunk", "left_upper_arm", "right_upper_arm")
FRAME_NOISE, PLATE_NOISE = 2.0, 1.0  # uint8 levels


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Rendering is many small tensor ops: one intra-op thread is faster on a shared CPU."""
    with torch_threads(1):
        yield


@functools.lru_cache(maxsize=None)
def _body():
    from torchmocap.body import load_repository

    return load_repository().model(40, dtype=torch.float64)


@functools.lru_cache(maxsize=None)
def _setup(size: tuple[int, int] = SIZE):
    body = _body()
    rig = ring_rig(8, radius=4.0, height=1.6, target_height=0.9, size=size).select([0, 1, 3, 6])
    scene = make_scene(rig, seed=1)
    m = motions.ground(motions.get_motion("gait", 30, 30.0), body)
    stride = body.pose_lbs(body.forward_kinematics(m.local_rotations, m.root_translation)[7])
    return body, rig, scene, (body.vertices, stride)


@functools.lru_cache(maxsize=None)
def rendered(camouflage: bool, shadow: float = 0.0, size: tuple[int, int] = SIZE, light: float = 0.0):
    """frames (B, C, 3, H, W) uint8, plate (C, 3, H, W) uint8, exact masks (B, C, H, W) and the
    camouflaged segments' exact pixels (B, C, H, W).

    ``shadow``: the floor shadow's strength (``render_frames``). ``light``: a lighting change
    since the plate, the background multiplied by 1 + light · a Gaussian blob (radii 0.25 and
    0.35 of the subject's height) centred beside the subject's centroid."""
    body, rig, scene, poses = _setup(size)
    seg_of_face = body.labels[body.faces[:, 0].long()]
    camo_index = torch.tensor([names.SEGMENT_INDEX[s] for s in CAMOUFLAGED])
    gen = np.random.default_rng(7)

    def noisy(a: np.ndarray, sigma: float) -> np.ndarray:
        return np.clip(np.round(a.astype(np.float64) + gen.normal(0.0, sigma, a.shape)), 0, 255).astype(np.uint8)

    frames, exact, parts = [], [], []
    for verts in poses:
        ras = rasterize(verts, body.faces, rig, cull_backfaces=True)
        part = (ras.face >= 0) & torch.isin(seg_of_face[ras.face.clamp_min(0)], camo_index)
        per_cam, masks = [], []
        for c in range(len(rig)):
            colours = dict(render.SEGMENT_COLORS)
            if camouflage:
                mean = scene.plates[c][part[c]].double().mean(0)
                colours.update({s: tuple(int(round(float(v))) for v in mean) for s in CAMOUFLAGED})
            one = Scene(scene.plates[c:c + 1], scene.floor_xy[c:c + 1], scene.room_half)
            raster = Raster(ras.face[c:c + 1], ras.depth[c:c + 1], ras.bary[c:c + 1])
            fr, ex = render_frames(verts, body.faces, rig.select([c]), one,
                                   render.segment_vertex_colors(body.labels, colours), raster=raster,
                                   shadow_strength=shadow)
            if light:
                ys, xs = np.nonzero(ex[0])
                height = float(np.ptp(ys))
                yy, xx = np.mgrid[:ex.shape[1], :ex.shape[2]]
                blob = np.exp(-((yy - ys.mean()) / (0.35 * height)) ** 2
                              - ((xx - xs.mean() - 0.15 * height) / (0.25 * height)) ** 2)
                gain = np.where(ex[0], 1.0, 1.0 + light * blob)[..., None]
                fr = np.clip(np.round(fr[0] * gain), 0, 255).astype(np.uint8)[None]
            per_cam.append(fr[0])
            masks.append(ex[0])
        frames.append(noisy(np.stack(per_cam), FRAME_NOISE))
        exact.append(np.stack(masks))
        parts.append(part.numpy())
    frames = torch.from_numpy(np.stack(frames)).permute(0, 1, 4, 2, 3).contiguous()
    plate = torch.from_numpy(noisy(scene.plates.numpy(), PLATE_NOISE)).permute(0, 3, 1, 2).contiguous()
    return frames, plate, torch.from_numpy(np.stack(exact)), torch.from_numpy(np.stack(parts))


@functools.lru_cache(maxsize=None)
def refined(camouflage: bool, shadow: float = 0.0, floor: bool = True, size: tuple[int, int] = SIZE,
            light: float = 0.0, **options):
    """(plate-subtraction masks before the component selection, refined masks, CPU seconds of the
    refinement)."""
    import time

    frames, plate, _, _ = rendered(camouflage, shadow, size, light)
    raw = subtract_background(frames, plate, component_ratio=0.0)
    shadow_mask = floor_mask(_setup(size)[1]) if floor else None
    t0 = time.process_time()
    ref = refine_with_colour_model(frames, plate, raw, shadow_mask=shadow_mask, **options)
    return raw, ref, time.process_time() - t0


def recall(masks: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
    return (masks & part).flatten(-2).sum(-1) / part.flatten(-2).sum(-1).clamp_min(1)


# --------------------------------------------------------------------------------------------
# camouflage
# --------------------------------------------------------------------------------------------

def test_camouflaged_torso_is_lost_by_plate_subtraction():
    """The scene really is camouflaged: plate subtraction loses most of the torso (measured: IoU
    0.43-0.75, torso and upper-arm recall 0.02-0.14)."""
    frames, plate, exact, part = rendered(True)
    # the camouflaged parts are a large target: a fifth of the silhouette or more in every view
    assert (part.flatten(-2).sum(-1) > 0.2 * exact.flatten(-2).sum(-1)).all()
    base = subtract_background(frames, plate)
    assert mask_iou(base, exact).max() < 0.85
    assert recall(base, part).max() < 0.3
    raw, _, _ = refined(True)
    assert mask_iou(raw, exact).max() < 0.85 and recall(raw, part).max() < 0.3


def test_refinement_recovers_the_camouflaged_torso():
    """Measured: refined IoU 0.9946-0.9962 in the 8 images, camouflaged-part recall >= 0.987;
    0.986-0.997 after the clean-up."""
    frames, plate, exact, part = rendered(True)
    raw, ref, _ = refined(True)
    assert ref.shape == raw.shape and ref.dtype == torch.bool
    iou = mask_iou(ref, exact)
    assert (iou >= 0.98).all(), iou
    assert (iou > mask_iou(raw, exact) + 0.15).all()
    assert (recall(ref, part) >= 0.95).all(), recall(ref, part)
    final = clean_masks(ref)  # the clean-up after it keeps the recovered body in one piece
    assert (mask_iou(final, exact) >= 0.97).all(), mask_iou(final, exact)


def test_refinement_does_not_hurt_a_normally_coloured_body():
    """Measured: the refined masks gain 0.001-0.006 IoU (pixels the thresholds missed)."""
    frames, plate, exact, _ = rendered(False)
    raw, ref, _ = refined(False)
    before, after = mask_iou(raw, exact), mask_iou(ref, exact)
    assert (before >= 0.98).all()
    assert (after - before >= -0.005).all(), (before, after)
    base = mask_iou(subtract_background(frames, plate), exact)
    assert (mask_iou(clean_masks(ref), exact) - base >= -0.005).all()


def test_floor_shadows_with_the_floor_mask():
    """A soft floor shadow (darkening up to 50 %): with ``shadow_mask`` = the floor, the
    refinement adds none of it (measured IoU change +0.001 to +0.006) and still recovers the
    camouflaged torso (0.9946 or better). Without it, a shadow that ends within the band is
    attached to the feet (measured: worst image 0.79), which is why the option exists."""
    _, _, exact, _ = rendered(False, 0.5)
    raw, ref, _ = refined(False, 0.5)
    before, after = mask_iou(raw, exact), mask_iou(ref, exact)
    assert (after - before >= -0.005).all(), (before, after)
    _, no_floor, _ = refined(False, 0.5, floor=False)
    assert mask_iou(no_floor, exact).min() < after.min() - 0.05
    _, _, exact, part = rendered(True, 0.5)
    _, ref, _ = refined(True, 0.5)
    assert (mask_iou(ref, exact) >= 0.98).all() and (recall(ref, part) >= 0.95).all()


def test_lighting_change_near_the_subject():
    """The background brightened by up to 10 % beside the subject since the plate (below the plate
    subtraction's thresholds: its IoU stays >= 0.98). The refinement trusts the plate, so what of
    the change lies in the band is attached to the subject (a limitation, measured: worst image
    0.65); the colour mixture of the changed pixels around the band keeps some of it off
    (measured mean IoU 0.84 with it, 0.67 without, at 320x240)."""
    _, _, exact, _ = rendered(False, light=0.1)
    raw, with_colour, _ = refined(False, light=0.1)
    _, without, _ = refined(False, light=0.1, background_colour_weight=0.0)
    assert (mask_iou(raw, exact) >= 0.98).all()
    assert mask_iou(with_colour, exact).mean() > mask_iou(without, exact).mean() + 0.05


def _seed_and_confident(mask: np.ndarray, erosion: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The documented confident foreground of one (H, W) mask: its components with >= 1 % of the
    largest's area (8-connected), eroded by a disc of ``erosion`` px, not from the image border."""
    lab, n = ndi.label(mask, np.ones((3, 3)))
    area = np.bincount(lab.ravel())[1:]
    seed = np.isin(lab, 1 + np.flatnonzero(area >= 0.01 * area.max()))
    yy, xx = np.mgrid[-erosion:erosion + 1, -erosion:erosion + 1]
    return seed, ndi.binary_erosion(seed, xx * xx + yy * yy <= erosion * erosion, border_value=1)


def test_confident_foreground_kept_and_changes_bounded():
    raw, ref, _ = refined(True)
    changed = 0
    for b, c in itertools.product(range(raw.shape[0]), range(raw.shape[1])):
        m, r = raw[b, c].numpy(), ref[b, c].numpy()
        seed, sure = _seed_and_confident(m)
        assert (r | ~sure).all(), (b, c)
        ys, xs = np.nonzero(seed)
        reach = 0.15 * (max(np.ptp(ys), np.ptp(xs)) + 1) + 1  # the band, from the full bounding box
        band = ndi.distance_transform_edt(~seed) <= reach
        far = ~convex_hull_image(band)  # the band and what it encloses lie within its hull
        assert far.mean() > 0.5
        assert np.array_equal(r[far], m[far]), (b, c)
        changed += int((r != m).sum())
    assert changed > 1000  # the refinement did act


def test_uint8_and_float_inputs_agree_and_runs_repeat():
    frames, plate, _, _ = rendered(True)
    raw, _, _ = refined(True)
    f, p, m = frames[:, :2], plate[:2], raw[:, :2]
    floor = floor_mask(_setup()[1])[:2]
    got = refine_with_colour_model(f, p, m, shadow_mask=floor)
    assert torch.equal(got, refine_with_colour_model(f, p, m, shadow_mask=floor))  # deterministic
    assert torch.equal(got, refine_with_colour_model(f.float() / 255, p.double() / 255, m, shadow_mask=floor))
    per_frame = refine_with_colour_model(f, p.expand(2, 2, *p.shape[1:]), m.float(),
                                         shadow_mask=floor.expand(2, 2, *floor.shape[1:]))
    assert torch.equal(got, per_frame)
    assert got.device == m.device and got.dtype == torch.bool


def test_subject_touching_the_image_border():
    """The image cut off at the shins (row 180 of 240): the legs end at the border (the ring
    around the band and the erosion are clipped there). Measured IoU 0.993-0.999. The band
    scales with the visible subject: cut at the thighs (row 150) a view lost its torso again."""
    frames, plate, exact, _ = rendered(True)
    rows = 180
    f, p, e = frames[..., :rows, :], plate[..., :rows, :], exact[..., :rows, :]
    assert e[..., -1, :].any(-1).all()  # every view's subject touches the bottom border
    raw = subtract_background(f, p, component_ratio=0.0)
    ref = refine_with_colour_model(f, p, raw)
    assert (mask_iou(raw, e) < 0.9).all()
    assert (mask_iou(ref, e) >= 0.98).all(), mask_iou(ref, e)
    touching = 0
    for b, c in itertools.product(range(raw.shape[0]), range(raw.shape[1])):
        _, sure = _seed_and_confident(raw[b, c].numpy())  # not eroded from the border
        assert (ref[b, c].numpy() | ~sure).all(), (b, c)
        touching += bool(sure[-1].any())
    assert touching >= 2  # confident pixels on the border row itself (in the wider shins)


# --------------------------------------------------------------------------------------------
# graph cut, floor mask
# --------------------------------------------------------------------------------------------

def test_graph_cut_finds_the_exact_minimum():
    """Against exhaustive enumeration on 3x4 grids, with fixed pixels; costs and weights are
    multiples of 1/64 so that the cut's rounding is exact."""
    rng = np.random.default_rng(3)
    h, w = 3, 4
    from torchmocap.colour_model import _NEIGHBOURS, _pairs

    for trial in range(20):
        cost_fg = np.round(rng.normal(0, 2, (h, w)) * 64) / 64
        cost_bg = np.round(rng.normal(0, 2, (h, w)) * 64) / 64
        fixed = rng.choice([0, 0, 0, 1, 2], (h, w)).astype(np.int8)
        pairs = [(p, q, np.round(rng.uniform(0, 2, p.size) * 64) / 64)
                 for p, q in (_pairs(h, w, dy, dx) for dy, dx, _ in _NEIGHBOURS)]

        def energy(lab: np.ndarray) -> float:
            l = lab.ravel()
            e = np.where(l, cost_fg.ravel(), cost_bg.ravel()).sum()
            return e + sum(float((wt * (l[p] != l[q])).sum()) for p, q, wt in pairs)

        best = np.inf
        free = np.flatnonzero(fixed.ravel() == 0)
        for bits in itertools.product((False, True), repeat=free.size):
            lab = (fixed.ravel() == 1).copy()
            lab[free] = bits
            best = min(best, energy(lab))
        got = graph_cut(cost_fg, cost_bg, fixed, pairs)
        assert got[fixed == 1].all() and not got[fixed == 2].any()
        assert energy(got) == pytest.approx(best, abs=1e-9), trial


def test_floor_mask_matches_the_scene():
    _, rig, scene, _ = _setup()
    fm = floor_mask(rig, radius=3.0)
    assert fm.shape == (4, SIZE[1], SIZE[0]) and fm.dtype == torch.bool
    xy = scene.floor_xy.double()
    on_floor = torch.isfinite(xy[..., 0])
    near = on_floor & (xy.nan_to_num(1e9).norm(dim=-1) <= 3.0)
    assert not (fm & ~on_floor).any()
    assert (fm ^ near).sum() <= 1e-3 * near.numel()
    assert 0.1 * fm.numel() < fm.sum() < 0.9 * fm.numel()


# --------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------

def test_empty_masks_come_back_unchanged():
    frames, plate, _, _ = rendered(False)
    empty = torch.zeros(frames.shape[0], frames.shape[1], *frames.shape[-2:], dtype=torch.bool)
    out = refine_with_colour_model(frames, plate, empty)
    assert out.dtype == torch.bool and out.shape == empty.shape and not out.any()
    raw, ref, _ = refined(False)
    some = raw.clone()
    some[1] = False  # the second frame empty in every camera
    out = refine_with_colour_model(frames, plate, some, shadow_mask=floor_mask(_setup()[1]))
    assert not out[1].any() and out[0].any()
    assert torch.equal(refine_with_colour_model(frames, plate, raw, iterations=0), raw)


def test_bad_inputs_name_the_argument():
    frames, plate, _, _ = rendered(False)
    raw, _, _ = refined(False)
    with pytest.raises(ShapeError, match="frames"):
        refine_with_colour_model(frames[0], plate, raw)
    with pytest.raises(ShapeError, match="plates"):
        refine_with_colour_model(frames, plate[:2], raw)
    with pytest.raises(ShapeError, match="plates"):
        refine_with_colour_model(frames, plate[..., :100], raw)
    with pytest.raises(ShapeError, match="masks"):
        refine_with_colour_model(frames, plate, raw[0])
    with pytest.raises(ShapeError, match="masks"):
        refine_with_colour_model(frames, plate, raw[..., :100])
    with pytest.raises(ShapeError, match="shadow_mask"):
        refine_with_colour_model(frames, plate, raw, shadow_mask=raw[0, 0])
    with pytest.raises(ValueError, match="frames"):
        refine_with_colour_model(frames.float(), plate, raw)  # uint8-range floats
    with pytest.raises(TypeError, match="plates"):
        refine_with_colour_model(frames, plate.to(torch.int32), raw)
    with pytest.raises(TypeError, match="masks"):
        refine_with_colour_model(frames, plate, raw.numpy())
    for option, value in (("band", -0.1), ("iterations", 1.5), ("components", 0), ("smoothness", float("nan")),
                          ("shadow_weight", 1.2), ("confident_erosion", -1)):
        with pytest.raises(ConfigError, match=option):
            refine_with_colour_model(frames, plate, raw, **{option: value})


# --------------------------------------------------------------------------------------------
# measurements for docs/silhouettes.md:  python tests/test_colour_model.py [WxH ...]
# --------------------------------------------------------------------------------------------

def _measure(sizes: list[tuple[int, int]]) -> None:
    torch.set_num_threads(1)
    for size in sizes:
        print(f"{size[0]}x{size[1]}, 4 cameras x 2 frames; IoU against the exact masks, min / mean over the 8 images")
        for camouflage, shadow, light, floor, options in (
                (False, 0.0, 0.0, True, {}), (True, 0.0, 0.0, True, {}), (True, 0.0, 0.0, False, {}),
                (False, 0.5, 0.0, True, {}), (True, 0.5, 0.0, True, {}), (False, 0.5, 0.0, False, {}),
                (False, 0.0, 0.1, True, {}), (False, 0.0, 0.1, True, {"background_colour_weight": 0.0}),
                (True, 0.0, 0.0, True, {"band": 0.10}), (True, 0.0, 0.0, True, {"iterations": 1})):
            frames, plate, exact, part = rendered(camouflage, shadow, size, light)
            base = mask_iou(subtract_background(frames, plate), exact)
            raw, ref, seconds = refined(camouflage, shadow, floor, size, light, **options)
            iou, fin = mask_iou(ref, exact), mask_iou(clean_masks(ref), exact)
            label = (f"{'camouflaged' if camouflage else 'normal'}, shadow {shadow:.1f}, light {light:+.1f}, "
                     f"{'floor mask' if floor else 'no floor mask'} {options or ''}")
            print(f"  {label:68s} plate {base.min():.4f}/{base.mean():.4f}  refined {iou.min():.4f}/{iou.mean():.4f}"
                  f"  +clean_masks {fin.min():.4f}/{fin.mean():.4f}  part recall {recall(ref, part).min():.3f}"
                  f"  {1000 * seconds / exact[..., 0, 0].numel():.0f} ms/image")


if __name__ == "__main__":
    import sys

    _measure([tuple(int(v) for v in a.split("x")) for a in sys.argv[1:]] or [SIZE, (640, 480)])
