"""Capture folders: media listing, frame access against the written frames, streaming, errors.

Fixtures are written into ``tmp_path`` by OpenCV (PNG folders are lossless and compared exactly;
videos are compared within codec tolerance and must match the written frame better than any
other frame, which catches off-by-one seeks).
"""
from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchmocap.calibration import write_calibration
from torchmocap.cameras import CameraRig, ring_rig
from torchmocap.capture import DEFAULT_IMAGE_FPS, Capture, natural_key, read_mask
from torchmocap.errors import CaptureError, TorchmocapError

W, H = 64, 48


# ------------------------------------------------------------------------------ fixtures
def make_frames(T: int, w: int = W, h: int = H, seed: int = 0) -> np.ndarray:
    """(T, h, w, 3) uint8 RGB frames: a smooth per-camera gradient and a moving bright square."""
    rng = np.random.default_rng(seed)
    base = rng.integers(30, 200, size=3)
    yy, xx = np.mgrid[0:h, 0:w]
    frames = np.empty((T, h, w, 3), np.uint8)
    for i in range(T):
        for ch in range(3):
            frames[i, ..., ch] = (base[ch] + 0.6 * xx * (ch + 1) / 3 + 0.4 * yy + 4 * i) % 256
        x0 = (3 * i) % (w - 12)
        frames[i, 8:20, x0:x0 + 12] = (255, 255 - 10 * (i % 20), 40)
    return frames


def write_video(path: Path, frames: np.ndarray, fps: float = 25.0, fourcc: str = "MJPG") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    if not vw.isOpened():
        pytest.skip(f"OpenCV cannot write {fourcc} {path.suffix} here")
    for f in frames:
        vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()
    return path


def write_images(folder: Path, frames: np.ndarray, pattern: str = "{:06d}.png", first: int = 0) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        assert cv2.imwrite(str(folder / pattern.format(first + i)), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))


def write_rig(folder: Path, names, sizes) -> CameraRig:
    """A ring rig whose cameras have the given names and (w, h) sizes, written as calibration.toml."""
    rig = ring_rig(len(names), size=sizes[0], names=names).with_sizes(torch.tensor(sizes))
    write_calibration(rig, folder / "calibration.toml")
    return rig


def video_capture(root: Path, names=("cam01", "cam02", "cam03"), T: int = 12, fourcc: str = "MJPG",
                  ext: str = ".avi", fps: float = 25.0) -> dict[str, np.ndarray]:
    frames = {n: make_frames(T, seed=k) for k, n in enumerate(names)}
    for n, f in frames.items():
        write_video(root / "videos" / f"{n}{ext}", f, fps, fourcc)
    write_rig(root, list(names), [(W, H)] * len(names))
    return frames


def image_capture(root: Path, names=("cam01", "cam02"), T: int = 6, sizes=None) -> dict[str, np.ndarray]:
    sizes = sizes or [(W, H)] * len(names)
    frames = {n: make_frames(T, *sz, seed=k) for k, (n, sz) in enumerate(zip(names, sizes))}
    for n, f in frames.items():
        write_images(root / "images" / n, f)
    write_rig(root, list(names), sizes)
    return frames


def decode_all(path: Path) -> np.ndarray:
    """Reference: decode a whole video sequentially with a fresh cv2.VideoCapture, as RGB."""
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    cap.release()
    return np.stack(out)


def nchw(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 3, 1, 2)))


# ------------------------------------------------------------------------------ image folders
def test_png_folders_exact(tmp_path):
    frames = image_capture(tmp_path, names=("cam2", "cam10", "cam1"), T=6)
    (tmp_path / "capture.json").write_text('{"fps": 50}')
    cap = Capture.open(tmp_path)
    assert cap.cameras == ["cam1", "cam2", "cam10"]  # natural order
    assert cap.rig.names == cap.cameras
    assert cap.num_frames == 6 and len(cap) == 6
    assert cap.fps == 50.0
    torch.testing.assert_close(cap.times, torch.arange(6, dtype=torch.float64) * 0.02)
    assert cap.sizes.tolist() == [[W, H]] * 3
    assert cap.media_kind == "images"
    out = cap.read_frames([4, 0, 4])
    assert out.shape == (3, 3, 3, H, W) and out.dtype == torch.uint8
    for c, n in enumerate(cap.cameras):
        ref = nchw(frames[n])
        assert torch.equal(out[:, c], ref[[4, 0, 4]])
    assert torch.equal(cap[2], out.new_tensor(np.stack([nchw(frames[n])[2].numpy() for n in cap.cameras])))
    cap.close()


def test_image_folder_natural_frame_order_and_default_fps(tmp_path):
    frames = make_frames(12)
    # unpadded numbers: lexicographic order would put 10.png before 2.png
    write_images(tmp_path / "images" / "camA", frames, pattern="{}.png")
    write_rig(tmp_path, ["camA"], [(W, H)])
    cap = Capture.open(tmp_path)
    assert cap.fps == DEFAULT_IMAGE_FPS
    assert any("assuming" in w for w in cap.warnings)
    assert torch.equal(cap.read_frames(range(12))[:, 0], nchw(frames))
    assert Capture.open(tmp_path, fps=120).fps == 120.0
    assert sorted(["f10", "f9", "f100"], key=natural_key) == ["f9", "f10", "f100"]


def test_image_folder_gap_names_camera_and_files(tmp_path):
    image_capture(tmp_path, names=("cam01", "cam02"), T=6)
    (tmp_path / "images" / "cam02" / "000003.png").unlink()
    with pytest.raises(CaptureError, match=r"cam02.*000002\.png.*000004\.png"):
        Capture.open(tmp_path)


# ------------------------------------------------------------------------------ videos
@pytest.mark.parametrize("fourcc,ext", [("MJPG", ".avi"), ("mp4v", ".mp4")])
def test_video_frames_match_written(tmp_path, fourcc, ext):
    T = 12
    frames = video_capture(tmp_path, T=T, fourcc=fourcc, ext=ext, fps=30.0)
    cap = Capture.open(tmp_path)
    assert cap.media_kind == "video" and cap.num_frames == T and cap.fps == pytest.approx(30.0)
    assert cap.warnings == []
    torch.testing.assert_close(cap.times, torch.arange(T, dtype=torch.float64) / 30.0)
    order = [7, 3, 11, 0, 1, 2, 9]  # backward jumps, forward jumps, sequential runs
    out = cap.read_frames(order)
    for c, n in enumerate(cap.cameras):
        written = nchw(frames[n]).float()
        for b, i in enumerate(order):
            err = (out[b, c].float() - written).abs().mean(dim=(1, 2, 3))  # vs every written frame
            assert int(err.argmin()) == i
            assert float(err[i]) < 8.0  # lossy codec tolerance (mean abs, 0..255)
        # bit-exact against an independent sequential decode
        ref = nchw(decode_all(cap.media_paths[c]))
        assert torch.equal(out[:, c], ref[order])
    cap.close()
    assert torch.equal(cap.read_frames(order), out)  # decoders reopen after close


def test_iter_batches_stream_in_order(tmp_path):
    video_capture(tmp_path, T=10)
    cap = Capture.open(tmp_path)
    ref = torch.stack([nchw(decode_all(p)) for p in cap.media_paths], dim=1)  # (T, C, 3, H, W)
    for prefetch in (True, False):
        got = list(cap.iter_batches(3, start=1, stop=9, prefetch=prefetch))
        assert [ix.tolist() for ix, _ in got] == [[1, 2, 3], [4, 5, 6], [7, 8]]
        for ix, fr in got:
            assert ix.dtype == torch.long and fr.shape == (len(ix), 3, 3, H, W)
            assert torch.equal(fr, ref[ix])
    # stopping early leaves the capture usable
    for ix, fr in cap.iter_batches(4):
        break
    assert torch.equal(cap.read_frames([9, 0]), ref[[9, 0]])
    with pytest.raises(IndexError, match="10 frames"):
        cap.read_frames([10])
    with pytest.raises(IndexError):
        next(cap.iter_batches(2, start=0, stop=11))


def test_pickled_capture_reads_the_same(tmp_path):
    video_capture(tmp_path, T=5)
    cap = Capture.open(tmp_path)
    a = cap.read_frames([3])
    cap2 = pickle.loads(pickle.dumps(cap))
    assert torch.equal(cap2.read_frames([3]), a)


def test_frame_counts_differ_trim_with_warning(tmp_path):
    names = ["cam01", "cam02"]
    write_video(tmp_path / "videos" / "cam01.avi", make_frames(9, seed=0))
    write_video(tmp_path / "videos" / "cam02.avi", make_frames(6, seed=1))
    write_rig(tmp_path, names, [(W, H)] * 2)
    cap = Capture.open(tmp_path)
    assert cap.num_frames == 6 and cap.times.shape == (6,)
    assert any("cam01=9" in w and "cam02=6" in w for w in cap.warnings)
    with pytest.raises(IndexError):
        cap.read_frames([6])


def test_fps_disagreement_is_an_error_unless_forced(tmp_path):
    write_video(tmp_path / "videos" / "cam01.avi", make_frames(4, seed=0), fps=25)
    write_video(tmp_path / "videos" / "cam02.avi", make_frames(4, seed=1), fps=30)
    write_rig(tmp_path, ["cam01", "cam02"], [(W, H)] * 2)
    with pytest.raises(CaptureError, match="frame rates disagree"):
        Capture.open(tmp_path)
    cap = Capture.open(tmp_path, fps=30)
    assert cap.fps == 30.0 and any("cam01" in w and "25" in w for w in cap.warnings)


def test_cameras_subset_in_given_order(tmp_path):
    frames = video_capture(tmp_path, T=4)
    cap = Capture.open(tmp_path, cameras=["cam03", "cam01"])
    assert cap.cameras == ["cam03", "cam01"] and cap.rig.names == ["cam03", "cam01"]
    out = cap.read_frames([2])
    assert float((out[0, 0].float() - nchw(frames["cam03"])[2].float()).abs().mean()) < 8
    with pytest.raises(CaptureError, match="cam09"):
        Capture.open(tmp_path, cameras=["cam09"])


def test_repr_summarises(tmp_path):
    video_capture(tmp_path, T=4, fps=25)
    r = repr(Capture.open(tmp_path))
    assert "3 cameras" in r and "cam02 64x48" in r and "4 frames at 25 fps" in r


# ------------------------------------------------------------------------------ errors
def test_missing_calibration(tmp_path):
    video_capture(tmp_path, T=3)
    (tmp_path / "calibration.toml").unlink()
    with pytest.raises(TorchmocapError, match="calibration"):
        Capture.open(tmp_path)


def test_no_media(tmp_path):
    write_rig(tmp_path, ["cam01"], [(W, H)])
    with pytest.raises(CaptureError, match="no media"):
        Capture.open(tmp_path)


def test_camera_names_not_matching_media(tmp_path):
    video_capture(tmp_path, T=3)
    write_rig(tmp_path, ["cam01", "cam02", "side"], [(W, H)] * 3)
    with pytest.raises(TorchmocapError) as e:
        Capture.open(tmp_path)
    assert "cam03" in str(e.value) and "side" in str(e.value)


def test_corrupt_video_names_camera(tmp_path):
    video_capture(tmp_path, T=3)
    bad = tmp_path / "videos" / "cam02.avi"
    bad.write_bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(CaptureError) as e:
        Capture.open(tmp_path)
    assert "'cam02'" in str(e.value) and "cam02.avi" in str(e.value)


def test_truncated_video_is_trimmed_at_open(tmp_path):
    T = 30
    frames = video_capture(tmp_path, T=T)
    path = tmp_path / "videos" / "cam02.avi"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    decodable = len(decode_all(path))  # independent count
    assert 0 < decodable < T
    assert int(cv2.VideoCapture(str(path)).get(cv2.CAP_PROP_FRAME_COUNT)) == T  # the header lies
    cap = Capture.open(tmp_path)
    # the last decodable frame is the one the file was cut in: dropped
    assert cap.num_frames == decodable - 1
    assert any("'cam02'" in w and f"reports {T} frames" in w and f"only {decodable} decode" in w
               for w in cap.warnings)
    out = cap.read_frames(range(decodable - 1))[:, 1].float()
    for i in range(decodable - 1):
        err = (out[i] - nchw(frames["cam02"]).float()).abs().mean(dim=(1, 2, 3))
        assert int(err.argmin()) == i and float(err[i]) < 8.0


def test_truncated_video_without_check_raises_on_read(tmp_path):
    T = 30
    video_capture(tmp_path, T=T)
    path = tmp_path / "videos" / "cam02.avi"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    cap = Capture.open(tmp_path, verify=False)
    assert cap.num_frames == T  # trusts the header
    cap.read_frames([0, 1])
    with pytest.raises(CaptureError, match=r"'cam02'.*cam02\.avi.*frame 29"):
        cap.read_frames([T - 1])
    with pytest.raises(CaptureError, match="'cam02'"):
        list(cap.iter_batches(8))


# ------------------------------------------------------------------------------ mixed sizes, plates, masks
def test_mixed_sizes_pad_like_1080_1088(tmp_path):
    # the pose2sim demo mixes 1080x1920 and 1088x1920 portrait videos; same shape here, 1/16 scale
    sizes = [(68, 120), (67, 120), (68, 121)]
    names = ("cam01", "cam02", "cam03")
    frames = image_capture(tmp_path, names=names, T=3, sizes=sizes)
    cap = Capture.open(tmp_path, fps=60)
    assert cap.frame_shape == (121, 68)
    assert cap.sizes.tolist() == [list(s) for s in sizes]
    assert cap.rig.sizes.tolist() == [list(s) for s in sizes]
    out = cap.read_frames([2, 0])
    assert out.shape == (2, 3, 3, 121, 68)
    for c, (n, (w, h)) in enumerate(zip(names, sizes)):
        assert torch.equal(out[:, c, :, :h, :w], nchw(frames[n])[[2, 0]])
        pad = out[:, c].clone()
        pad[:, :, :h, :w] = 0
        assert not pad.any()  # zero padding outside the valid area
    # plates and masks pad the same way
    (tmp_path / "background").mkdir()
    plates = {}
    for k, (n, (w, h)) in enumerate(zip(names, sizes)):
        plates[n] = make_frames(1, w, h, seed=10 + k)[0]
        cv2.imwrite(str(tmp_path / "background" / f"{n}.png"), cv2.cvtColor(plates[n], cv2.COLOR_RGB2BGR))
        (tmp_path / "silhouettes" / n).mkdir(parents=True)
        for i in range(3):
            m = np.zeros((h, w), np.uint8)
            m[10 + i:40, 5:30 + k] = 255
            cv2.imwrite(str(tmp_path / "silhouettes" / n / f"{i:06d}.png"), m)
    cap = Capture.open(tmp_path, fps=60)
    bg = cap.background()
    masks = cap.read_masks([1])
    for c, (n, (w, h)) in enumerate(zip(names, sizes)):
        assert torch.equal(bg[c, :, :h, :w], torch.from_numpy(plates[n]).permute(2, 0, 1))
        assert not bg[c, :, h:].any() and not bg[c, :, :, w:].any()
        assert masks[0, c, :h, :w].sum() == (40 - 11) * (25 + c)
        assert not masks[0, c, h:].any() and not masks[0, c, :, w:].any()


def test_background_plates(tmp_path):
    image_capture(tmp_path, names=("cam01", "cam02"), T=2)
    cap = Capture.open(tmp_path, fps=30)
    assert not cap.has_background and cap.background() is None
    (tmp_path / "background").mkdir()
    plate = make_frames(1, seed=5)[0]
    cv2.imwrite(str(tmp_path / "background" / "cam01.jpg"), cv2.cvtColor(plate, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, 98])
    cap = Capture.open(tmp_path, fps=30)
    assert cap.has_background
    with pytest.raises(CaptureError, match=r"\['cam02'\]"):
        cap.background()
    cv2.imwrite(str(tmp_path / "background" / "cam02.png"), np.zeros((H + 1, W, 3), np.uint8))
    with pytest.raises(CaptureError, match=r"'cam02'.*cam02\.png.*64x49.*expected 64x48"):
        Capture.open(tmp_path, fps=30).background()
    cv2.imwrite(str(tmp_path / "background" / "cam02.png"), cv2.cvtColor(plate, cv2.COLOR_RGB2BGR))
    bg = Capture.open(tmp_path, fps=30).background()
    assert bg.shape == (2, 3, H, W) and bg.dtype == torch.uint8
    ref = torch.from_numpy(plate).permute(2, 0, 1)
    assert torch.equal(bg[1], ref)
    assert (bg[0].float() - ref.float()).abs().mean() < 3  # JPEG


def write_masks(root: Path, names, T: int, w: int = W, h: int = H, first: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    masks = {}
    for n in names:
        m = rng.random((T, h, w)) > 0.5
        (root / "silhouettes" / n).mkdir(parents=True, exist_ok=True)
        for i in range(T):
            img = np.zeros((h, w, 3), np.uint8)
            img[m[i]] = (0, 0, 7)  # any non-zero channel is person
            cv2.imwrite(str(root / "silhouettes" / n / f"mask_{first + i:04d}.png"), img)
        masks[n] = m
    return masks


def test_masks_read_back(tmp_path):
    video_capture(tmp_path, names=("cam01", "cam02"), T=5)
    cap = Capture.open(tmp_path)
    assert not cap.has_masks
    with pytest.raises(CaptureError, match="silhouettes"):
        cap.read_masks([0])
    masks = write_masks(tmp_path, ["cam01", "cam02"], 5)
    cap = Capture.open(tmp_path)
    assert cap.has_masks
    out = cap.read_masks([4, 1])
    assert out.shape == (2, 2, H, W) and out.dtype == torch.bool
    for c, n in enumerate(cap.cameras):
        assert torch.equal(out[:, c], torch.from_numpy(masks[n][[4, 1]]))
    assert torch.equal(read_mask_tensor(tmp_path / "silhouettes" / "cam02" / "mask_0001.png"), out[1, 1])


def read_mask_tensor(path: Path) -> torch.Tensor:
    return torch.from_numpy(read_mask(path))


def test_missing_mask_names_camera_and_frame(tmp_path):
    video_capture(tmp_path, names=("cam01", "cam02"), T=5)
    write_masks(tmp_path, ["cam01", "cam02"], 5)
    (tmp_path / "silhouettes" / "cam02" / "mask_0003.png").unlink()
    cap = Capture.open(tmp_path)
    cap.read_masks([0, 4])
    with pytest.raises(CaptureError, match=r"'cam02'.*frame 3"):
        cap.read_masks([2, 3])


def test_mask_of_wrong_size_names_camera_and_file(tmp_path):
    video_capture(tmp_path, names=("cam01", "cam02"), T=3)
    write_masks(tmp_path, ["cam01", "cam02"], 3)
    cv2.imwrite(str(tmp_path / "silhouettes" / "cam02" / "mask_0002.png"), np.zeros((H, W // 2), np.uint8))
    cap = Capture.open(tmp_path)
    with pytest.raises(CaptureError, match=r"'cam02'.*mask_0002\.png.*32x48.*expected 64x48"):
        cap.read_masks([2])


def test_masks_follow_image_file_numbers(tmp_path):
    # images numbered from 1: the mask of frame 0 is the one numbered 1
    frames = make_frames(4)
    write_images(tmp_path / "images" / "cam01", frames, pattern="img{:03d}.png", first=1)
    write_rig(tmp_path, ["cam01"], [(W, H)])
    masks = write_masks(tmp_path, ["cam01"], 4, first=1)
    cap = Capture.open(tmp_path, fps=30)
    assert torch.equal(cap.read_masks([0, 3])[:, 0], torch.from_numpy(masks["cam01"][[0, 3]]))


# ------------------------------------------------------------------------------ real data
@pytest.mark.slow
def test_pose2sim_demo(shared_data):
    folder = shared_data / "pose2sim_demo"
    if not folder.is_dir():
        pytest.skip("pose2sim_demo is absent")
    cap = Capture.open(folder)
    assert cap.cameras == ["cam01", "cam02", "cam03", "cam04"]
    assert cap.num_frames == 100 and cap.fps == pytest.approx(60.0)
    # decoded sizes (width, height): cam01/cam02 are 1080x1920, cam03/cam04 1088x1920 (portrait)
    assert cap.sizes.tolist() == [[1080, 1920], [1080, 1920], [1088, 1920], [1088, 1920]]
    assert cap.rig.sizes.tolist() == cap.sizes.tolist()
    assert cap.frame_shape == (1920, 1088)
    out = cap.read_frames([0, 99])
    assert out.shape == (2, 4, 3, 1920, 1088)
    for c in range(4):
        w = int(cap.sizes[c, 0])
        assert out[:, c, :, :, :w].float().std() > 10  # real image content, not padding
        assert not out[:, c, :, :, w:].any()
        assert (out[0, c].float() - out[1, c].float()).abs().mean() > 1  # the person moved
    # frame 99 of cam01 equals an independent sequential decode's last frame
    ref = cv2.VideoCapture(str(cap.media_paths[0]))
    for _ in range(99):
        assert ref.grab()
    ok, last = ref.read()
    assert ok and not ref.read()[0]  # exactly 100 frames
    ref.release()
    assert torch.equal(out[1, 0, :, :, :1080], torch.from_numpy(cv2.cvtColor(last, cv2.COLOR_BGR2RGB)).permute(2, 0, 1))


def test_unreadable_image_names_camera_file_and_frame(tmp_path):
    image_capture(tmp_path, names=("cam01", "cam02"), T=4)
    (tmp_path / "images" / "cam02" / "000002.png").write_bytes(b"not a png")
    cap = Capture.open(tmp_path, fps=30)  # only the first image is decoded at open
    cap.read_frames(torch.tensor([0, 1, 3]))
    with pytest.raises(CaptureError, match=r"'cam02'.*000002\.png.*frame 2"):
        cap.read_frames([2])


def test_videos_and_images_together_is_ambiguous(tmp_path):
    video_capture(tmp_path, names=("cam01",), T=2)
    write_images(tmp_path / "images" / "cam01", make_frames(2))
    with pytest.raises(CaptureError, match="both videos/"):
        Capture.open(tmp_path)


def test_masks_for_some_cameras_only(tmp_path):
    video_capture(tmp_path, names=("cam01", "cam02"), T=2)
    write_masks(tmp_path, ["cam01"], 2)
    cap = Capture.open(tmp_path)
    assert not cap.has_masks
    assert any("['cam02']" in w for w in cap.warnings)
    with pytest.raises(CaptureError, match=r"\['cam02'\]"):
        cap.read_masks([0])


def test_iter_batches_decodes_at_most_one_batch_ahead(tmp_path):
    video_capture(tmp_path, names=("cam01", "cam02"), T=12)
    cap = Capture.open(tmp_path)
    decoded = []
    for src in cap._sources:  # count decodes per camera
        orig = src.read
        src.read = lambda i, orig=orig, name=src.name: decoded.append((name, i)) or orig(i)
    seen = []
    for ix, _ in cap.iter_batches(3):
        seen += ix.tolist()
        ahead = max(i for _, i in decoded)
        assert ahead < seen[-1] + 1 + 3  # the current batch plus at most one prefetched batch
    assert seen == list(range(12))
    assert sorted(decoded) == sorted((n, i) for n in ("cam01", "cam02") for i in range(12))  # each once


def test_image_numbering_offset_between_cameras_warns(tmp_path):
    frames = make_frames(3)
    write_images(tmp_path / "images" / "cam01", frames, first=0)
    write_images(tmp_path / "images" / "cam02", frames, first=1)
    write_rig(tmp_path, ["cam01", "cam02"], [(W, H)] * 2)
    cap = Capture.open(tmp_path, fps=30)
    assert any("first image numbers differ" in w and "'cam02': 1" in w for w in cap.warnings)
    out = cap.read_frames([0])
    assert torch.equal(out[0, 0], out[0, 1])  # matched by position


def test_rig_setter_takes_refined_cameras_and_refuses_others(tmp_path):
    image_capture(tmp_path, names=("cam01", "cam02"))
    cap = Capture.open(tmp_path)
    turned = cap.rig.rotated(torch.full((2, 3), 0.01, dtype=cap.rig.dtype))
    cap.rig = turned
    assert torch.equal(cap.rig.R, turned.R)
    with pytest.raises(CaptureError, match=r"cameras \['cam02', 'cam01'\]"):
        cap.rig = turned.select([1, 0])
    with pytest.raises(CaptureError, match="image sizes"):
        cap.rig = turned.with_sizes(torch.tensor([[32, 24], [32, 24]]))


def test_camera_names_map_calibration_names_onto_the_media(tmp_path):
    """`capture.camera_names`: a calibration naming its cameras otherwise than the videos
    (`cam01` against `Camera_1.avi`) is refused, and opens with the map, each camera keeping its
    own calibration."""
    video_capture(tmp_path, names=("Camera_1", "Camera_2", "Camera_3"), T=3)
    calib = write_rig(tmp_path, ["cam01", "cam02", "cam03"], [(W, H)] * 3)
    with pytest.raises(TorchmocapError, match="Camera_1"):
        Capture.open(tmp_path)
    names = {"cam01": "Camera_1", "cam02": "Camera_2", "cam03": "Camera_3"}
    cap = Capture.open(tmp_path, camera_names=names)
    assert cap.cameras == ["Camera_1", "Camera_2", "Camera_3"]
    for k in range(3):
        assert torch.allclose(cap.rig.R[k], calib.R[k].to(cap.rig.dtype)) and torch.allclose(cap.rig.t[k], calib.t[k].to(cap.rig.dtype))
    # through the run config, with a subset of the cameras in another order
    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline

    cfg = load_config(None, [f"capture.camera_names.{a}={b}" for a, b in names.items()] + ["capture.cameras=[Camera_3,Camera_1]"])
    cap = Pipeline(cfg, progress=False).open_capture(tmp_path)
    assert cap.cameras == ["Camera_3", "Camera_1"]
    assert torch.allclose(cap.rig.t[0], calib.t[2].to(cap.rig.dtype))
    # a map that names no calibrated camera, or gives two cameras one name, names the file
    with pytest.raises(TorchmocapError, match=r"calibration.toml.*\['side'\]"):
        Capture.open(tmp_path, camera_names={"side": "Camera_1"})
    with pytest.raises(TorchmocapError, match="two cameras one name"):
        Capture.open(tmp_path, camera_names={"cam01": "cam02"})


def test_aspect_rule_from_the_config(tmp_path):
    """`capture.aspect` reaches the size reconciliation: media of another aspect ratio than the
    calibration are letterboxed by default and refused with `capture.aspect=error`."""
    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline

    image_capture(tmp_path, names=("cam01", "cam02"), T=2)
    write_rig(tmp_path, ["cam01", "cam02"], [(2 * W, H)] * 2)  # calibrated for twice the width
    cap = Pipeline(load_config(), progress=False).open_capture(tmp_path)
    assert any("capture.aspect=crop or stretch" in w for w in cap.warnings)
    with pytest.raises(TorchmocapError, match="another aspect ratio"):
        Pipeline(load_config(None, ["capture.aspect=error"]), progress=False).open_capture(tmp_path)
