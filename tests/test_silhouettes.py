"""Tests of torchmocap.silhouettes on small synthetic scenes (and the real demo video, if present).

The synthetic scene: a smooth textured background plate, a coloured elliptic "person" with
texture, a hole (a disc inside the person where it matches the plate), a cast shadow (the plate
darkened to 0.6 beside the person), a small distractor blob far away and Gaussian sensor noise.
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.ndimage as ndi
import torch

from torchmocap import silhouettes
from torchmocap.errors import ConfigError, ShapeError
from torchmocap.silhouettes import (
    MediaPipeSegmenter,
    MissingExtraError,
    SilhouetteParams,
    clean_masks,
    connected_components,
    disk_kernel,
    fill_holes,
    foreground_mask,
    keep_large_components,
    mask_iou,
    median_background,
    morphology,
    subtract_background,
)

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
H, W = 96, 128
NOISE = 0.02


def _plate(c: int, gen: torch.Generator) -> torch.Tensor:
    """(C, 3, H, W) smooth greyish-brown texture in [0.3, 0.75]."""
    low = torch.rand(c, 3, 6, 8, generator=gen)
    tex = torch.nn.functional.interpolate(low, size=(H, W), mode="bicubic", align_corners=False)
    grey = tex.mean(1, keepdim=True)
    tex = 0.8 * grey + 0.2 * tex  # mostly neutral colours, a little hue variation
    tex = tex + 0.04 * torch.rand(c, 3, H, W, generator=gen)  # fine grain
    return (0.3 + 0.4 * (tex - tex.amin()) / (tex.amax() - tex.amin())).clamp(0, 1)


def _ellipse(cy: float, cx: float, ry: float, rx: float) -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    return ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0


def make_scene(b: int = 2, c: int = 2, seed: int = 0, hole: bool = True, shadow: bool = True,
               distractor: bool = True):
    """Frames (B, C, 3, H, W) float, plate (C, 3, H, W), the exact person mask (B, C, H, W), the
    shadow region and the hole region (B, C, H, W)."""
    gen = torch.Generator().manual_seed(seed)
    plate_clean = _plate(c, gen)
    frames = plate_clean.expand(b, c, 3, H, W).clone()
    person = torch.zeros(b, c, H, W, dtype=torch.bool)
    shade = torch.zeros_like(person)
    holes = torch.zeros_like(person)
    colour = torch.tensor([0.80, 0.15, 0.20], dtype=torch.float64)
    for i in range(b):
        for j in range(c):
            cy, cx = 44.0 + 3 * i, 40.0 + 8 * i + 5 * j
            blob = _ellipse(cy, cx, 26.0, 14.0)
            sh = _ellipse(cy + 14.0, cx + 34.0, 14.0, 18.0) & ~blob  # the shadow beside the person
            frames[i, j][:, sh] *= 0.6
            tex = 0.06 * torch.rand(3, H, W, generator=gen, dtype=torch.float64)
            person_rgb = (colour[:, None, None] + tex).to(frames.dtype)
            frames[i, j] = torch.where(blob, person_rgb, frames[i, j])
            if hole:  # the person matches the background inside a disc: background subtraction misses it
                hl = _ellipse(cy - 4.0, cx, 6.0, 6.0)
                frames[i, j] = torch.where(hl, plate_clean[j], frames[i, j])
                holes[i, j] = hl
            if distractor:  # a small blue blob far from the person
                frames[i, j, :, 80:86, 110:116] = torch.tensor([0.1, 0.2, 0.9])[:, None, None]
            person[i, j] = blob
            shade[i, j] = sh
    frames = (frames + NOISE * torch.randn(frames.shape, generator=gen)).clamp(0, 1)
    plate = (plate_clean + 0.5 * NOISE * torch.randn(plate_clean.shape, generator=gen)).clamp(0, 1)
    return frames, plate, person, shade, holes


# --------------------------------------------------------------------------------------------
# background subtraction
# --------------------------------------------------------------------------------------------

def test_iou_with_exact_mask(dtype):
    frames, plate, person, _, _ = make_scene(hole=False)
    masks = subtract_background(frames.to(dtype), plate.to(dtype))
    assert masks.shape == person.shape and masks.dtype == torch.bool
    iou = mask_iou(masks, person)
    assert iou.shape == (2, 2)
    assert (iou >= 0.98).all(), iou
    # a person with a background-coloured patch (10 % of its area): exact once all holes are filled
    frames, plate, person, _, _ = make_scene()
    iou = mask_iou(subtract_background(frames.to(dtype), plate.to(dtype), max_hole_fraction=1.0), person)
    assert (iou >= 0.98).all(), iou


def test_uint8_input_matches_float():
    frames, plate, person, _, _ = make_scene(seed=1, hole=False)
    f8 = (frames * 255).round().to(torch.uint8)
    p8 = (plate * 255).round().to(torch.uint8)
    m8 = subtract_background(f8, p8)
    mf = subtract_background(f8.float() / 255, p8.float() / 255)
    assert torch.equal(m8, mf)
    assert (mask_iou(m8, person) >= 0.98).all()


def test_shadow_not_segmented():
    frames, plate, _, shade, _ = make_scene()
    masks = subtract_background(frames, plate)
    in_shadow = (masks & shade).flatten(-2).sum(-1).double() / shade.flatten(-2).sum(-1)
    assert (in_shadow < 0.01).all(), in_shadow
    # Without shadow suppression the same thresholds do segment the shadow (so this test can fail).
    raw = foreground_mask(frames, plate, shadow_color_threshold=0.0)
    in_shadow_raw = (raw & shade).flatten(-2).sum(-1).double() / shade.flatten(-2).sum(-1)
    assert (in_shadow_raw > 0.9).all(), in_shadow_raw


def test_holes_are_filled():
    frames, plate, person, _, holes = make_scene()
    raw = foreground_mask(frames, plate)
    assert (raw & holes).sum() < 0.1 * holes.sum()  # the hole really is missing from the raw mask
    unfilled = subtract_background(frames, plate, fill_holes=False, max_hole_fraction=1.0)
    assert (unfilled & holes).sum() < 0.5 * holes.sum()  # closing alone does not fill it
    masks = subtract_background(frames, plate, max_hole_fraction=1.0)
    assert (masks | ~holes).all()
    # The default (FIDELITY) fills only holes up to 0.2 % of the mask: this one (about 10 %)
    # could be a real loop between limbs and stays open, while the pixels around it are kept.
    frac = (holes.flatten(-2).sum(-1).double() / person.flatten(-2).sum(-1)).min()
    assert frac > silhouettes.FIDELITY["max_hole_fraction"]
    default = subtract_background(frames, plate)
    assert torch.equal(default, subtract_background(frames, plate, **silhouettes.FIDELITY))
    assert (default & holes).sum() < 0.1 * holes.sum()
    assert torch.equal(default & ~holes, masks & ~holes)
    # the clean-up of the first landings (PIXEL_CLEANUP) fills every hole
    assert torch.equal(masks, subtract_background(frames, plate, **{**silhouettes.PIXEL_CLEANUP,
                                                                  "reference_size": silhouettes.FIDELITY["reference_size"]}))
    assert (subtract_background(frames, plate, **silhouettes.PIXEL_CLEANUP) | ~holes).all()


def test_radii_scale_with_image_size():
    assert silhouettes.scaled_radius(3, (1080, 1920)) == 3
    assert silhouettes.scaled_radius(3, (480, 640)) == 1 and silhouettes.scaled_radius(1, (480, 640)) == 0
    assert silhouettes.scaled_radius(3, (1920, 1080), 640) == 9
    assert silhouettes.scaled_radius(3, (120, 160), 0) == 3  # 0: pixels as given
    with pytest.raises(ConfigError, match="reference_size"):
        SilhouetteParams(reference_size=-1)
    # clean_masks applies the scaled radii: a 3-pixel gap is bridged by a closing of 3 px, not of 1 px
    m = torch.zeros(1, 1, 60, 80, dtype=torch.bool)
    m[..., 10:50, 10:39] = True
    m[..., 10:50, 42:70] = True
    opts = dict(opening_radius=0, fill_holes=False)
    at_ref = clean_masks(m, closing_radius=3, reference_size=80, **opts)
    assert torch.equal(at_ref[0, 0], morphology(m[0], 3, "closing")[0]) and at_ref[..., 30, 39:42].all()
    scaled = clean_masks(m, closing_radius=3, reference_size=240, **opts)
    assert torch.equal(scaled[0, 0], morphology(m[0], 1, "closing")[0]) and not scaled[..., 30, 40].any()


def test_distractor_removed_by_largest_component():
    frames, plate, person, _, _ = make_scene()
    box = torch.zeros_like(person)
    box[..., 80:86, 110:116] = True
    kept = subtract_background(frames, plate, component_ratio=0.0)
    assert (kept & box).sum(dim=(-1, -2)).min() >= 30  # it survives the opening
    masks = subtract_background(frames, plate)
    assert not (masks & box).any()
    labels = connected_components(masks.reshape(-1, H, W))
    assert all(len(torch.unique(lab[lab > 0])) == 1 for lab in labels)


@pytest.mark.parametrize("backend", ["kornia", "opencv"])
def test_batched_equals_loop(backend):
    frames, plate, _, _, _ = make_scene(b=2, c=2, seed=2)
    batched = subtract_background(frames, plate, backend=backend)
    for i in range(2):
        for j in range(2):
            single = subtract_background(frames[i:i + 1, j:j + 1], plate[j:j + 1], backend=backend)
            assert torch.equal(batched[i, j], single[0, 0]), (i, j)


def test_per_frame_plate_broadcast():
    frames, plate, _, _, _ = make_scene(b=2, c=2, seed=3)
    a = subtract_background(frames, plate)
    b = subtract_background(frames, plate.expand(2, 2, 3, H, W))
    assert torch.equal(a, b)


@pytest.mark.parametrize("value", [0.0, 0.5, 1.0])
def test_no_difference_gives_empty_mask(value):
    frames = torch.full((2, 3, 3, 32, 40), value)
    raw = foreground_mask(frames, frames[0])
    masks = subtract_background(frames, frames[0])
    assert not raw.any() and not masks.any()
    iou = mask_iou(masks, torch.zeros_like(masks))
    assert torch.isfinite(iou).all() and (iou == 1).all()


def test_invalid_inputs():
    frames, plate, _, _, _ = make_scene(b=1, c=2)
    with pytest.raises(ShapeError, match="plate"):
        subtract_background(frames, plate[..., :-1])
    with pytest.raises(ShapeError, match="plate"):
        subtract_background(frames, plate[:1].expand(3, 3, H, W))
    with pytest.raises(ShapeError, match="frames"):
        subtract_background(frames[:, :, :2], plate)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        subtract_background(frames * 255, plate)
    with pytest.raises(ConfigError, match="unknown"):
        subtract_background(frames, plate, intensity_treshold=0.1)
    with pytest.raises(ConfigError, match="shadow_min_ratio"):
        SilhouetteParams(shadow_min_ratio=0.9, shadow_max_ratio=0.5)
    with pytest.raises(ConfigError, match="component_ratio"):
        SilhouetteParams(component_ratio=1.5)
    with pytest.raises(ConfigError, match="backend"):
        SilhouetteParams(backend="scipy")
    with pytest.raises(ConfigError, match="max_hole_fraction"):
        SilhouetteParams(max_hole_fraction=-0.1)
    with pytest.raises(ConfigError, match="opening_radius"):
        SilhouetteParams(opening_radius=1.5)


# --------------------------------------------------------------------------------------------
# cleanup, against scipy / OpenCV references
# --------------------------------------------------------------------------------------------

def _random_masks(n: int = 3, seed: int = 0, p: float = 0.5) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    low = torch.rand(n, 1, 12, 16, generator=gen)
    smooth = torch.nn.functional.interpolate(low, size=(60, 80), mode="bilinear", align_corners=False)[:, 0]
    return smooth + 0.15 * torch.rand(n, 60, 80, generator=gen) > 1 - p


@pytest.mark.parametrize("backend", ["kornia", "opencv"])
@pytest.mark.parametrize("op", ["opening", "closing"])
def test_morphology_matches_opencv(backend, op):
    m = _random_masks()
    kernel = disk_kernel(2).numpy().astype(np.uint8)
    cv_op = cv2.MORPH_OPEN if op == "opening" else cv2.MORPH_CLOSE
    ref = np.stack([cv2.morphologyEx(a, cv_op, kernel, borderType=cv2.BORDER_REPLICATE)
                    for a in m.numpy().astype(np.uint8)]) > 0
    out = morphology(m, 2, op, backend)
    assert not torch.equal(out, m)
    # Away from the image border every border rule agrees; the interior must match exactly.
    assert np.array_equal(out.numpy()[:, 4:-4, 4:-4], ref[:, 4:-4, 4:-4])


def test_morphology_backends_agree_at_border():
    m = _random_masks(seed=5)
    for op in ("opening", "closing"):
        assert torch.equal(morphology(m, 3, op, "kornia"), morphology(m, 3, op, "opencv"))


@pytest.mark.parametrize("backend", ["kornia", "opencv"])
def test_components_match_scipy(backend):
    m = _random_masks(seed=1, p=0.4)
    labels = connected_components(m, backend)
    for i in range(m.shape[0]):
        ref, count = ndi.label(m[i].numpy(), structure=np.ones((3, 3)))
        assert count > 1
        lab = labels[i].numpy()
        assert ((lab > 0) == (ref > 0)).all()
        # Same partition: a one-to-one map between our labels and scipy's.
        pairs = np.unique(np.stack([lab[ref > 0], ref[ref > 0]]), axis=1)
        assert pairs.shape[1] == count == len(np.unique(lab[lab > 0]))
    for ratio in (1.0, 0.3):
        kept = keep_large_components(m, ratio, backend=backend).numpy()
        for i in range(m.shape[0]):
            ref, count = ndi.label(m[i].numpy(), structure=np.ones((3, 3)))
            sizes = np.bincount(ref.ravel())[1:]
            want = np.isin(ref, 1 + np.flatnonzero(sizes >= ratio * sizes.max()))
            assert np.array_equal(kept[i], want)


@pytest.mark.parametrize("backend", ["kornia", "opencv"])
def test_fill_holes_matches_scipy(backend):
    m = _random_masks(seed=2, p=0.6)
    out = fill_holes(m, backend).numpy()
    ref = np.stack([ndi.binary_fill_holes(a, structure=np.ones((3, 3))) for a in m.numpy()])
    assert (ref & ~m.numpy()).any()  # there are holes to fill
    assert np.array_equal(out, ref)
    # Only the small holes: label scipy's holes and keep those up to 0.2 % of the mask area.
    frac = 0.002
    small = fill_holes(m, backend, max_fraction=frac).numpy()
    for i, a in enumerate(m.numpy()):
        lab, _ = ndi.label(ref[i] & ~a, structure=np.ones((3, 3)))
        sizes = np.bincount(lab.ravel())[1:]
        assert (sizes <= frac * a.sum()).any() and (sizes > frac * a.sum()).any()  # both kinds exist
        want = a | np.isin(lab, 1 + np.flatnonzero(sizes <= frac * a.sum()))
        assert np.array_equal(small[i], want)


def test_clean_masks_any_source_and_empty():
    m = _random_masks(n=4, seed=3).reshape(2, 2, 60, 80)
    a = clean_masks(m.to(torch.uint8) * 255, backend="kornia")
    b = clean_masks(m, backend="opencv")
    assert a.shape == m.shape and torch.equal(a, b)
    empty = clean_masks(torch.zeros(2, 3, 20, 30, dtype=torch.bool))
    assert empty.shape == (2, 3, 20, 30) and not empty.any()
    full = clean_masks(torch.ones(1, 1, 20, 30, dtype=torch.bool))
    assert full.all()


def test_mask_iou_reference():
    gen = torch.Generator().manual_seed(4)
    a = torch.rand(3, 2, 10, 12, generator=gen) > 0.5
    b = torch.rand(3, 2, 10, 12, generator=gen) > 0.5
    iou = mask_iou(a, b)
    an, bn = a.numpy(), b.numpy()
    ref = (an & bn).sum((-1, -2)) / (an | bn).sum((-1, -2))
    np.testing.assert_allclose(iou.numpy(), ref, rtol=1e-6)
    assert torch.equal(mask_iou(a, a), torch.ones(3, 2))
    with pytest.raises(ShapeError):
        mask_iou(a, b[:, :1])


# --------------------------------------------------------------------------------------------
# median plate
# --------------------------------------------------------------------------------------------

def _moving_blob_sequence(t: int = 9):
    gen = torch.Generator().manual_seed(7)
    plate = _plate(2, gen)
    frames = plate.expand(t, 2, 3, H, W).clone()
    for k in range(t):
        blob = _ellipse(48.0, 12.0 + 13.0 * k, 20.0, 20.0)  # moves right; covers a pixel in <= 4 of 9 frames
        frames[k][:, :, blob] = torch.tensor([0.85, 0.1, 0.15])[None, :, None]
    frames = (frames + NOISE * torch.randn(frames.shape, generator=gen)).clamp(0, 1)
    return frames, plate


def test_median_background_recovers_plate(monkeypatch):
    frames, plate = _moving_blob_sequence()
    monkeypatch.setattr(silhouettes, "_MEDIAN_ROWS", 7)  # several row blocks, the last one short
    est = median_background(frames)
    assert torch.equal(est, frames.median(dim=0).values)
    assert est.shape == plate.shape
    err = (est - plate).abs()
    assert err.max() < 5 * NOISE and err.mean() < NOISE
    assert (frames.mean(0) - plate).abs().max() > 0.1  # a mean would not do


def test_median_background_sources_agree():
    frames, _ = _moving_blob_sequence()
    f8 = (frames * 255).round().to(torch.uint8)
    a = median_background(f8, max_frames=5)
    b = median_background([x.numpy() for x in f8], max_frames=5)  # a sequence: same even sampling
    c = median_background(iter(f8), max_frames=5, stride=2)  # an iterator: frames 0, 2, 4, 6, 8
    assert a.dtype == torch.uint8 and torch.equal(a, b) and torch.equal(a, c)
    idx = [0, 2, 4, 6, 8]
    assert torch.equal(a, torch.from_numpy(np.median(f8[idx].numpy(), axis=0).astype(np.uint8)))
    with pytest.raises(ShapeError):
        median_background(f8[:0])


# --------------------------------------------------------------------------------------------
# devices
# --------------------------------------------------------------------------------------------

@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    frames, plate, person, _, _ = make_scene(seed=5)
    cpu = subtract_background(frames, plate, backend="kornia")
    gpu = subtract_background(frames.to("cuda"), plate.to("cuda"))
    assert gpu.device.type == "cuda"
    assert (mask_iou(gpu.cpu(), cpu) > 0.999).all()
    assert (mask_iou(gpu.cpu(), person) >= 0.98).all()


# --------------------------------------------------------------------------------------------
# MediaPipe (optional extra)
# --------------------------------------------------------------------------------------------

def test_mediapipe_missing_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "mediapipe", None)  # makes `import mediapipe` fail
    with pytest.raises(MissingExtraError, match="pip install"):
        MediaPipeSegmenter()
    with pytest.raises(ImportError):  # still an ImportError for callers that catch that
        MediaPipeSegmenter()


def _demo_frames(n: int) -> torch.Tensor:
    video = SHARED_DATA / "pose2sim_demo" / "videos" / "cam01.mp4"
    if not video.is_file():
        pytest.skip("../shared/data/pose2sim_demo is absent")
    cap = cv2.VideoCapture(str(video))
    frames = []
    for _ in range(n):
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cap.release()
    if len(frames) < n:
        pytest.fail(f"{video}: could decode only {len(frames)} of {n} frames")
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)[:, None]  # (B, 1, 3, H, W)


def test_mediapipe_on_demo_video():
    pytest.importorskip("mediapipe")
    frames = _demo_frames(3)
    with MediaPipeSegmenter() as seg:
        with pytest.raises(ShapeError, match="camera keys"):
            seg(frames, cameras=["cam01", "cam02"])
        raw = seg(frames, cameras=["cam01"])
    assert raw.shape == (3, 1, frames.shape[-2], frames.shape[-1])
    masks = clean_masks(raw)
    frac = masks.float().mean(dim=(-1, -2))
    assert (frac > 0.01).all() and (frac < 0.3).all(), frac
    for i in range(3):
        lab, count = ndi.label(raw[i, 0].numpy(), structure=np.ones((3, 3)))
        sizes = np.bincount(lab.ravel())[1:]
        assert count >= 1 and sizes.max() >= 0.95 * sizes.sum()  # essentially one person
        _, count_clean = ndi.label(masks[i, 0].numpy(), structure=np.ones((3, 3)))
        assert count_clean == 1
        rows = np.flatnonzero(masks[i, 0].numpy().any(1))
        assert rows.max() - rows.min() > 0.3 * frames.shape[-2]  # a standing person spans much of the height
    assert (mask_iou(masks, raw) > 0.95).all()


def test_landmark_pixels_uses_pixel_centres():
    """MediaPipe's normalised x in [0, 1] spans the image's edges: x = 0.5 is the image centre,
    (W - 1) / 2 in OpenCV pixel-centre coordinates."""
    from types import SimpleNamespace

    lms = SimpleNamespace(landmark=[SimpleNamespace(x=0.5, y=0.25, visibility=0.9),
                                    SimpleNamespace(x=0.0, y=1.0, visibility=0.1)])
    px, vis = silhouettes.landmark_pixels(lms, 640, 480)
    np.testing.assert_allclose(px, [[319.5, 119.5], [-0.5, 479.5]])
    np.testing.assert_allclose(vis, [0.9, 0.1])
