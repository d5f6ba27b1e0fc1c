"""Calibration readers, writers, validation and media matching.

References: ``cv2.projectPoints`` for projection, files written with ``cv2.FileStorage`` for the
EasyMocap/OpenCV readers, raw values parsed with ``tomllib`` for the Pose2Sim reader, and the
real Qualisys/caliscope files in ``../shared/data`` (skipped when absent).
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from torchmocap.cameras import CameraRig, ring_rig
from torchmocap.calibration import (
    cli_calib_convert, cli_calib_show, find_calibration, match_media, read_calibration, write_calibration,
)
from torchmocap.calibration.media import letterbox_intrinsics
from torchmocap.errors import CalibrationError

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

FIXTURES = Path(__file__).resolve().parent / "fixtures"
POSE2SIM_FIXTURE = FIXTURES / "pose2sim_calibration.toml"
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
QCA = SHARED / "pose2sim_demo" / "calibration" / "Calib.qca.txt"
CALISCOPE = SHARED / "calibration" / "caliscope_camera_array.toml"
VIDEOS = SHARED / "pose2sim_demo" / "videos"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} is absent (../shared/data not available)")
    return path


# ---------------------------------------------------------------------------- references
def cv2_project(rig: CameraRig, points: np.ndarray) -> np.ndarray:
    """(C, N, 2) pixels from cv2.projectPoints, camera by camera, in float64."""
    out = []
    for c in range(len(rig)):
        R = rig.R[c].detach().cpu().double().numpy()
        rvec = cv2.Rodrigues(R)[0]
        t = rig.t[c].detach().cpu().double().numpy()
        K = rig.K[c].detach().cpu().double().numpy()
        d = rig.dist[c].detach().cpu().double().numpy()
        uv, _ = cv2.projectPoints(points[c] if points.ndim == 3 else points, rvec, t, K, d)
        out.append(uv.reshape(-1, 2))
    return np.stack(out)


def points_in_front(rig: CameraRig, n: int = 64, seed: int = 0) -> np.ndarray:
    """(C, N, 3) world points in each camera's view: 1.5-5 m deep, inside ~80% of the image."""
    g = np.random.default_rng(seed)
    out = []
    for c in range(len(rig)):
        K = rig.K[c].double().numpy()
        w, h = rig.sizes[c].tolist()
        uv = np.stack([g.uniform(0.1 * w, 0.9 * w, n), g.uniform(0.1 * h, 0.9 * h, n), np.ones(n)], -1)
        z = g.uniform(1.5, 5.0, n)
        xc = (uv @ np.linalg.inv(K).T) * z[:, None]
        R, t = rig.R[c].double().numpy(), rig.t[c].double().numpy()
        out.append((xc - t) @ R)  # R^T (x - t)
    return np.stack(out)


def project_each(rig: CameraRig, pts: np.ndarray, dtype: torch.dtype, device: str = "cpu") -> np.ndarray:
    """(C, N, 2) pixels of ``pts[c]`` in camera c with CameraRig.project (in ``dtype``)."""
    r = rig.to(device=device, dtype=dtype)
    P = torch.as_tensor(pts, dtype=dtype, device=device)  # (C, N, 3) used as a batch B = C
    uv, _ = r.project(P)  # (B, C, N, 2)
    idx = torch.arange(len(rig))
    return uv[idx, idx].double().cpu().numpy()


def synthetic_rig() -> CameraRig:
    rig = ring_rig(num_cameras=3, size=(800, 600), dtype=torch.float64)
    dist = torch.tensor([[-0.25, 0.08, 0.001, -0.0015, -0.01],
                         [0.1, -0.05, -0.002, 0.001, 0.02],
                         [-0.05, 0.01, 0.0005, 0.0005, 0.0]], dtype=torch.float64)
    rig.K[1, 0, 2] += 7.5
    rig.K[2, 1, 1] *= 1.01
    return CameraRig(rig.names, rig.K, rig.R, rig.t, dist, rig.sizes)


def max_projection_diff(a: CameraRig, b: CameraRig, pts: np.ndarray) -> float:
    return float(np.abs(project_each(a, pts, torch.float64) - project_each(b, pts, torch.float64)).max())


# ---------------------------------------------------------------------------- real files
def test_qca_demo_geometry():
    rig = read_calibration(_need(QCA))
    assert rig.names == ["cam01", "cam02", "cam03", "cam04"]
    assert rig.dtype == torch.float64
    assert rig.sizes.tolist() == [[1088, 1920]] * 4
    fx = rig.K[:, 0, 0]
    assert bool(((fx > 1600) & (fx < 1760)).all()), fx  # about 1681 px once divided by 64
    d = rig.centers.norm(dim=-1)
    assert bool(((d > 2.0) & (d < 5.0)).all()), d
    assert bool((rig.centers[:, 2] > 1.0).all()), "cameras should be above the floor (Z up)"
    # the world origin (on the treadmill) projects inside every image, in front of the camera
    pts = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    uv, z = rig.project(pts)
    assert bool(rig.in_view(uv[:, :1], z[:, :1]).all()), uv[:, 0]
    # world up is image up (v decreases) in the upright portrait videos
    assert bool((uv[:, 1, 1] < uv[:, 0, 1] - 100).all()), uv[:, :, 1]


def test_caliscope_geometry():
    rig = read_calibration(_need(CALISCOPE))
    assert rig.names == ["port_0", "port_1", "port_2", "port_3"]
    assert rig.sizes.tolist() == [[1280, 720]] * 4
    assert rig.dist.shape == (4, 5)
    # world-to-camera: the four optical axes converge on a point that every camera sees
    C = rig.centers.numpy()
    D = rig.R[:, 2].numpy()  # optical axes in the world
    A = sum(np.eye(3) - np.outer(d, d) for d in D)
    b = sum((np.eye(3) - np.outer(d, d)) @ c for c, d in zip(C, D))
    X = np.linalg.solve(A, b)
    uv, z = rig.project(torch.as_tensor(X[None]))
    assert bool(rig.in_view(uv, z).all()), (uv, z)
    assert bool(((z > 0.3) & (z < 3.0)).all())
    # and they agree on a vertical: the two cameras with rotation_count 0 share image-down,
    # and the two mounted sideways (rotation_count -1 and +1) have their x axes along it, opposite
    counts = {n: rig.meta["cameras"][n]["rotation_count"] for n in rig.names}
    assert counts == {"port_0": 0, "port_1": -1, "port_2": 1, "port_3": 0}
    down0, down3 = rig.R[0, 1].numpy(), rig.R[3, 1].numpy()
    assert down0 @ down3 > math.cos(math.radians(15))
    down = (down0 + down3) / np.linalg.norm(down0 + down3)
    x1, x2 = rig.R[1, 0].numpy() @ down, rig.R[2, 0].numpy() @ down
    assert abs(x1) > 0.95 and abs(x2) > 0.95 and x1 * x2 < 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_projection_matches_opencv_qca(dtype):
    rig = read_calibration(_need(QCA))
    pts = points_in_front(rig)
    ref = cv2_project(rig, pts)
    ours = project_each(rig, pts, dtype)
    assert np.abs(ours - ref).max() < 1e-3


def _check_synthetic(dtype: torch.dtype, device: str) -> None:
    rig = synthetic_rig()
    pts = points_in_front(rig, seed=1)
    ref = cv2_project(rig, pts)
    ours = project_each(rig, pts, dtype, device)
    assert np.abs(ours - ref).max() < 1e-3


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_projection_matches_opencv_synthetic(dtype):
    _check_synthetic(dtype, "cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_projection_matches_opencv_cuda(dtype):
    _check_synthetic(dtype, "cuda")


# ---------------------------------------------------------------------------- readers vs raw values
def test_pose2sim_reader_matches_raw_values():
    raw = tomllib.loads(POSE2SIM_FIXTURE.read_text())
    rig = read_calibration(POSE2SIM_FIXTURE)
    assert rig.names == ["cam01", "cam02"]
    assert rig.meta["format"] == "pose2sim"
    pts = points_in_front(rig, seed=2)
    for c, key in enumerate(["cam_01", "cam_02"]):
        cam = raw[key]
        ref, _ = cv2.projectPoints(pts[c], np.array(cam["rotation"]), np.array(cam["translation"]),
                                   np.array(cam["matrix"]), np.array(cam["distortions"]))
        ours = project_each(rig, pts, torch.float64)[c]
        assert np.abs(ours - ref.reshape(-1, 2)).max() < 1e-6
        assert rig.sizes[c].tolist() == [int(v) for v in cam["size"]]


def test_anipose_names_and_metadata(tmp_path):
    text = POSE2SIM_FIXTURE.read_text().replace("[cam_01]", "[cam_0]").replace("[cam_02]", "[cam_1]")
    text = text.replace('name = "cam01"', 'name = "left"').replace('name = "cam02"', 'name = "right"')
    p = tmp_path / "calibration.toml"
    p.write_text(text)
    rig = read_calibration(p)
    assert rig.names == ["left", "right"]
    assert rig.meta["metadata"] == {"adjusted": False, "error": 0.0}


def test_round_trip_toml_yaml_json_toml(tmp_path):
    rigs = [read_calibration(POSE2SIM_FIXTURE), synthetic_rig()]
    if QCA.exists():
        rigs.append(read_calibration(QCA))
    for i, rig in enumerate(rigs):
        pts = points_in_front(rig, seed=3)
        chain = [tmp_path / f"r{i}.toml", tmp_path / f"r{i}.yaml", tmp_path / f"r{i}.json", tmp_path / f"r{i}b.toml"]
        cur = rig
        for p in chain:
            write_calibration(cur, p)
            cur = read_calibration(p)
            assert cur.names == rig.names and torch.equal(cur.sizes, rig.sizes)
            assert cur.dtype == torch.float64
            assert max_projection_diff(rig, cur, pts) < 1e-6, p
    assert read_calibration(chain[2]).meta["format"] == "opencv"


def test_cli_convert_and_show(tmp_path, capsys):
    out = tmp_path / "calibration.yaml"
    assert cli_calib_convert(POSE2SIM_FIXTURE, out) == 0
    assert cli_calib_show(out) == 0
    text = capsys.readouterr().out
    rig = read_calibration(POSE2SIM_FIXTURE)
    for row, c in zip(rig.summary_rows(), rig.centers):
        line = next(ln for ln in text.splitlines() if ln.startswith(row["camera"] + " "))
        assert f"{row['width']}x{row['height']}" in line
        assert f"{row['fx']:.2f}" in line and f"{row['cx']:.2f}" in line
        assert f"{float(c.norm()):.3f}" in line and f"{float(c[2]):.3f}" in line


def _write_easymocap(folder: Path, rig: CameraRig, with_size: bool, rvec_only: bool = False) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    fi = cv2.FileStorage(str(folder / "intri.yml"), cv2.FILE_STORAGE_WRITE)
    fe = cv2.FileStorage(str(folder / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    for fs in (fi, fe):
        fs.startWriteStruct("names", cv2.FileNode_SEQ)
        for n in rig.names:
            fs.write("", n)
        fs.endWriteStruct()
    for c, n in enumerate(rig.names):
        fi.write(f"K_{n}", rig.K[c].numpy())
        fi.write(f"dist_{n}", rig.dist[c].numpy().reshape(1, -1))
        if with_size:
            fi.write(f"H_{n}", int(rig.sizes[c, 1]))
            fi.write(f"W_{n}", int(rig.sizes[c, 0]))
        R = rig.R[c].numpy()
        fe.write(f"R_{n}", cv2.Rodrigues(R)[0])
        if not rvec_only:
            fe.write(f"Rot_{n}", R)
        fe.write(f"T_{n}", rig.t[c].numpy().reshape(3, 1))
    fi.release()
    fe.release()


def test_easymocap_reader(tmp_path):
    src = synthetic_rig()
    src = CameraRig(["01", "02", "03"], src.K, src.R, src.t, src.dist, src.sizes)
    pts = points_in_front(src, seed=4)
    _write_easymocap(tmp_path / "a", src, with_size=True)
    for p in (tmp_path / "a", tmp_path / "a" / "intri.yml", tmp_path / "a" / "extri.yml"):
        rig = read_calibration(p)
        assert rig.names == src.names and rig.meta["format"] == "easymocap"
        assert torch.equal(rig.sizes, src.sizes)
        assert torch.allclose(rig.K, src.K, atol=1e-12) and torch.allclose(rig.R, src.R, atol=1e-12)
        assert torch.allclose(rig.t, src.t, atol=1e-12)
        assert max_projection_diff(src, rig, pts) < 1e-6
        assert rig.meta["warnings"] == []
    # Rodrigues only, no image size: the size is guessed with a warning, then taken from the media
    _write_easymocap(tmp_path / "b", src, with_size=False, rvec_only=True)
    rig = read_calibration(tmp_path / "b")
    assert max_projection_diff(src, rig, pts) < 1e-6
    assert any("no image size" in w and "'01'" in w for w in rig.meta["warnings"])
    matched, warns = match_media(rig, {n: (800, 600) for n in src.names}, "intri.yml")
    assert rig.sizes[1].tolist() == [815, 600]  # cx moved by 7.5 px: guessed 2 * cx + 1
    assert matched.meta["media_maps"]["02"]["rule"] == "size_from_media"
    assert torch.equal(matched.sizes, src.sizes) and torch.equal(matched.K, src.K)
    assert any("taken from the media" in w for w in warns)


def test_opencv_flat_layout(tmp_path):
    src = synthetic_rig()
    p = tmp_path / "calibration.json"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("names", cv2.FileNode_SEQ)
    for n in src.names:
        fs.write("", n)
    fs.endWriteStruct()
    for c, n in enumerate(src.names):
        fs.write(f"K_{n}", src.K[c].numpy())
        fs.write(f"dist_{n}", src.dist[c].numpy())
        fs.write(f"rvec_{n}", cv2.Rodrigues(src.R[c].numpy())[0])
        fs.write(f"t_{n}", src.t[c].numpy())
        fs.write(f"width_{n}", int(src.sizes[c, 0]))
        fs.write(f"height_{n}", int(src.sizes[c, 1]))
    fs.release()
    rig = read_calibration(p)
    assert rig.names == src.names and torch.equal(rig.sizes, src.sizes)
    assert max_projection_diff(src, rig, points_in_front(src, seed=5)) < 1e-6


# ---------------------------------------------------------------------------- bad inputs
def _toml_with(tmp_path: Path, cam: str, **changes) -> Path:
    """The fixture with camera ``cam``'s keys replaced (values written as TOML literals)."""
    lines, current = [], None
    for ln in POSE2SIM_FIXTURE.read_text().splitlines():
        if ln.startswith("[") and ln.endswith("]"):
            current = ln[1:-1]
        key = ln.split("=")[0].strip()
        if current == cam and key in changes:
            ln = f"{key} = {changes[key]}"
        lines.append(ln)
    p = tmp_path / "calibration.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def _yaml_with_R(tmp_path: Path, c: int, R: np.ndarray) -> Path:
    rig = synthetic_rig()
    p = tmp_path / "calibration.yaml"
    # the flat layout, camera c's rotation replaced
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("names", cv2.FileNode_SEQ)
    for n in rig.names:
        fs.write("", n)
    fs.endWriteStruct()
    for i, n in enumerate(rig.names):
        fs.write(f"K_{n}", rig.K[i].numpy())
        fs.write(f"dist_{n}", rig.dist[i].numpy())
        fs.write(f"R_{n}", R if i == c else rig.R[i].numpy())
        fs.write(f"T_{n}", rig.t[i].numpy())
        fs.write(f"size_{n}", rig.sizes[i].numpy().astype(np.int32))
    fs.release()
    return p


def _raises(path: Path, *fragments: str) -> str:
    with pytest.raises(CalibrationError) as e:
        read_calibration(path)
    msg = str(e.value)
    assert path.name in msg, msg
    for f in fragments:
        assert f in msg, msg
    return msg


def test_non_orthonormal_rotation(tmp_path):
    R = synthetic_rig().R[1].numpy() * 1.05
    _raises(_yaml_with_R(tmp_path, 1, R), "'cam02'", "orthonormal")


def test_reflection_det_minus_one(tmp_path):
    R = np.diag([1.0, 1.0, -1.0]) @ synthetic_rig().R[2].numpy()
    _raises(_yaml_with_R(tmp_path, 2, R), "'cam03'", "det")


def test_non_positive_focal(tmp_path):
    p = _toml_with(tmp_path, "cam_02", matrix="[[-1000.0, 0.0, 650.0], [0.0, 1000.0, 350.0], [0.0, 0.0, 1.0]]")
    _raises(p, "'cam02'", "focal")


def test_principal_point_far_outside(tmp_path):
    p = _toml_with(tmp_path, "cam_01", matrix="[[800.0, 0.0, 5000.0], [0.0, 805.0, 240.25], [0.0, 0.0, 1.0]]")
    _raises(p, "'cam01'", "principal point")


def test_camera_2000_m_away(tmp_path):
    # the translation written in millimetres: |t| = |centre| ~ 4000 m
    p = _toml_with(tmp_path, "cam_01", translation="[100.0, 900.0, 4000.0]")
    _raises(p, "'cam01'", "millimetres", f"{np.linalg.norm([100.0, 900.0, 4000.0]):.0f} m")
    p = _toml_with(tmp_path, "cam_02", translation="[0.0, 0.0, 2000.0]")
    _raises(p, "'cam02'", "2000 m")


def test_validate_false_and_warnings(tmp_path, capsys):
    p = _toml_with(tmp_path, "cam_02", matrix="[[-1000.0, 0.0, 650.0], [0.0, 1000.0, 350.0], [0.0, 0.0, 1.0]]")
    rig = read_calibration(p, validate=False)  # no check: the caller asked for the raw file
    assert float(rig.K[1, 0, 0]) == -1000.0
    # fx and fy 50% apart: valid, but warned about, naming the file and the camera
    p = _toml_with(tmp_path, "cam_02", matrix="[[1500.0, 0.0, 650.0], [0.0, 1000.0, 350.0], [0.0, 0.0, 1.0]]")
    rig = read_calibration(p)
    assert len(rig.meta["warnings"]) == 1
    assert p.name in rig.meta["warnings"][0] and "'cam02'" in rig.meta["warnings"][0]
    cli_calib_show(p)
    row = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("cam02 "))
    assert "differ by more than 20%" in row


def test_duplicate_names(tmp_path):
    p = _toml_with(tmp_path, "cam_02", name='"cam01"')
    _raises(p, "'cam01'", "duplicate")


def test_missing_key_and_wrong_shapes(tmp_path):
    p = _toml_with(tmp_path, "cam_02", translation="[0.0, 1.0]")
    _raises(p, "'cam02'", "translation")
    p = tmp_path / "calibration.toml"
    p.write_text(POSE2SIM_FIXTURE.read_text().replace("rotation = [ -0.3, 2.5, 0.4,]\n", ""))
    _raises(p, "'cam02'", "rotation")
    p = _toml_with(tmp_path, "cam_01", distortions="[0.1, 0.2, 0.3]")
    _raises(p, "'cam01'", "distortion")
    p = _toml_with(tmp_path, "cam_01", fisheye="true")
    _raises(p, "'cam01'", "fisheye")


@pytest.mark.parametrize("name,content", [
    ("calibration.toml", b"\x00\xff\xfe garbage \x89PNG"),
    ("calibration.toml", b"[cam_01\nname = "),
    ("Calib.qca.txt", b"<?xml version='1.0'?><calibration><cameras><camera serial='x'>"),
    ("calibration.yaml", b"%YAML:1.0\n---\nK_a: [1, 2\n  : : ]]]\n"),
    ("calibration.json", b"{\"names\": [\"a\", "),
    ("calibration.yml", b"\x00\x01\x02\x03\xff"),
])
def test_garbled_files(tmp_path, name, content):
    p = tmp_path / name
    p.write_bytes(content)
    _raises(p)


def test_easymocap_errors_name_the_files(tmp_path):
    src = synthetic_rig()
    _write_easymocap(tmp_path, src, with_size=True)
    (tmp_path / "extri.yml").unlink()
    with pytest.raises(CalibrationError, match="extri.yml"):
        read_calibration(tmp_path / "intri.yml")
    bad = CameraRig(src.names, src.K, src.R, src.t, src.dist, src.sizes)
    bad.R[1] = 1.1 * bad.R[1]
    _write_easymocap(tmp_path, bad, with_size=True)
    with pytest.raises(CalibrationError) as e:
        read_calibration(tmp_path)
    assert "intri.yml" in str(e.value) and "extri.yml" in str(e.value) and "'cam02'" in str(e.value)


def test_qca_bad_camera(tmp_path):
    qca = tmp_path / "bad.qca.txt"
    src = _need(QCA).read_text()
    qca.write_text(src.replace('focalLengthU="107118.695313"', 'focalLengthU="abc"'))
    _raises(qca, "'cam02'", "focalLengthU")
    qca.write_text(src.replace('x="2582.0136248568124"', 'x="2582013.6248568124"'))
    _raises(qca, "'cam02'", "millimetres")


def test_missing_and_unknown_files(tmp_path):
    _raises(tmp_path / "nothere.toml", "not found")
    p = tmp_path / "calib.bin"
    p.write_bytes(b"1234")
    _raises(p, "unknown calibration format")


def test_find_calibration(tmp_path):
    with pytest.raises(CalibrationError, match="no calibration file"):
        find_calibration(tmp_path)
    (tmp_path / "videos").mkdir()
    (tmp_path / "calibration.toml").write_text(POSE2SIM_FIXTURE.read_text())
    assert find_calibration(tmp_path) == tmp_path / "calibration.toml"
    assert read_calibration(tmp_path).names == ["cam01", "cam02"]
    (tmp_path / "lab.qca.txt").write_text("<calibration/>")
    with pytest.raises(CalibrationError, match="several calibration files") as e:
        find_calibration(tmp_path)
    assert "lab.qca.txt" in str(e.value) and "calibration.toml" in str(e.value)
    sub = tmp_path / "p2s"
    (sub / "calibration").mkdir(parents=True)
    (sub / "calibration" / "Calib.qca.txt").write_text("<calibration/>")
    assert find_calibration(sub) == sub / "calibration" / "Calib.qca.txt"
    (sub / "calibration" / "Calib_qualisys.toml").write_text(POSE2SIM_FIXTURE.read_text())
    with pytest.raises(CalibrationError, match="several calibration files"):
        find_calibration(sub)
    (sub / "calibration" / "Calib.qca.txt").unlink()
    assert read_calibration(sub).names == ["cam01", "cam02"]


# ---------------------------------------------------------------------------- media
def test_media_names_must_match():
    rig = read_calibration(POSE2SIM_FIXTURE)
    with pytest.raises(CalibrationError) as e:
        match_media(rig, {"cam01": (640, 480), "cam09": (1280, 720)}, "calibration.toml")
    msg = str(e.value)
    assert "calibration.toml" in msg and "'cam09'" in msg and "'cam02'" in msg
    # a subset of the cameras is allowed, reordered to the media order, with a warning
    three = synthetic_rig()
    out, warns = match_media(three, {"cam03": (800, 600), "cam01": (800, 600)}, "calibration.toml")
    assert out.names == ["cam03", "cam01"]
    assert torch.equal(out.K[0], three.K[2]) and torch.equal(out.t[1], three.t[0])
    assert any("'cam02'" in w and "no media" in w for w in warns)
    assert warns[0] in out.meta["warnings"]


def test_media_same_aspect_scales_K():
    rig = synthetic_rig()  # 800x600
    pts = points_in_front(rig, seed=6)
    out, warns = match_media(rig, {"cam01": (400, 300), "cam02": (800, 600), "cam03": (1600, 1200)}, "calib.toml")
    assert out.sizes.tolist() == [[400, 300], [800, 600], [1600, 1200]]
    s = np.array([0.5, 1.0, 2.0])[:, None, None]
    expected = (project_each(rig, pts, torch.float64) + 0.5) * s - 0.5  # pixel-centre convention
    assert np.abs(project_each(out, pts, torch.float64) - expected).max() < 1e-9
    assert len(warns) == 2 and all("intrinsics scaled" in w for w in warns)
    assert "'cam01'" in warns[0] and "calib.toml" in warns[0]


def test_media_other_aspect_letterbox_crop_error():
    rig = read_calibration(POSE2SIM_FIXTURE)  # cam01 640x480
    pts = points_in_front(rig, seed=7)
    base = project_each(rig, pts, torch.float64)
    media = {"cam01": (640, 400), "cam02": (1280, 720)}
    out, warns = match_media(rig, media, "calibration.toml")
    s, oy = 400 / 480, 0.0
    ox = (640 - s * 640) / 2
    expected = np.stack([(base[0, :, 0] + 0.5) * s + ox - 0.5, (base[0, :, 1] + 0.5) * s + oy - 0.5], -1)
    assert np.abs(project_each(out, pts, torch.float64)[0] - expected).max() < 1e-9
    assert len(warns) == 1 and "'cam01'" in warns[0] and "letterbox" in warns[0]
    assert out.meta["media_maps"]["cam01"] == {"rule": "letterbox", "scale": (s, s), "offset": (ox, oy)}
    assert out.meta["media_maps"]["cam02"]["rule"] == "same"
    out, warns = match_media(rig, media, "calibration.toml", aspect="crop")
    expected = base[0] + np.array([0.0, -40.0])
    assert np.abs(project_each(out, pts, torch.float64)[0] - expected).max() < 1e-9
    with pytest.raises(CalibrationError, match="'cam01'.*aspect ratio"):
        match_media(rig, media, "calibration.toml", aspect="error")
    with pytest.raises(CalibrationError, match="transposed"):
        match_media(rig, {"cam01": (480, 640), "cam02": (1280, 720)}, "calibration.toml")


def test_demo_1080_videos_are_letterboxed():
    """The rule chosen for the demo: cam01's 1080x1920 video is the 1088x1920 image scaled by
    1080/1088 with ~7 black rows at the top and bottom. Check the bars where the rule puts them."""
    rig = read_calibration(_need(QCA))
    video = _need(VIDEOS / "cam01.mp4")
    cap = cv2.VideoCapture(str(video))
    ok, frame = cap.read()
    cap.release()
    if not ok:
        pytest.skip("cannot decode cam01.mp4 with this OpenCV build")
    h, w = frame.shape[:2]
    assert (w, h) == (1080, 1920)
    out, warns = match_media(rig, {"cam01": (w, h), "cam03": (1088, 1920)}, QCA.name)
    assert any("'cam01'" in x and "letterbox" in x for x in warns)
    assert torch.equal(out.K[1], rig.K[2])  # cam03 unchanged
    s = 1080 / 1088
    bar = (1920 - s * 1920) / 2  # ~7.06 rows
    rows = frame.astype(float).mean(axis=(1, 2))
    top, bottom = int(math.floor(bar)), int(math.ceil(1920 - bar))
    assert rows[:top].max() < 15 and rows[bottom:].max() < 15  # the bars are black
    assert rows[top + 1: top + 20].min() > 40 and rows[bottom - 20: bottom - 1].min() > 40  # content starts there
    # K follows the same map as letterbox_intrinsics
    assert torch.allclose(out.K[0], letterbox_intrinsics(rig.K[0], (1088, 1920), (1080, 1920)))
    assert abs(float(out.K[0, 1, 2]) - ((float(rig.K[0, 1, 2]) + 0.5) * s + bar - 0.5)) < 1e-9
