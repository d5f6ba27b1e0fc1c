"""Tests of torchmocap.body: the articulated model, posing, FK, the repository and Figure 2.

Everything but the ``slow`` builder tests runs without anny.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import roma
import torch
import trimesh
from scipy.spatial import cKDTree

from torchmocap import names
from torchmocap.body import (
    ArticulatedModel,
    forward_kinematics,
    forward_kinematics_loop,
    lbs,
    load_repository,
    mesh_volume,
    rigid_transform,
    stature,
)
from torchmocap.errors import ShapeError, TorchmocapError

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
try:
    HAS_ANNY = importlib.util.find_spec("anny") is not None
except (ImportError, ValueError):
    HAS_ANNY = False


@pytest.fixture(scope="module")
def repo():
    return load_repository()


@pytest.fixture(scope="module")
def model(repo):
    return repo.model(len(repo) // 3, dtype=torch.float64)


def random_poses(batch, seed, angle=0.6, dtype=torch.float64):
    """Independent random rigid transforms (batch, S, 4, 4)."""
    g = torch.Generator().manual_seed(seed)
    rotvec = (torch.rand(batch, names.NUM_SEGMENTS, 3, generator=g, dtype=dtype) - 0.5) * 2 * angle
    out = torch.eye(4, dtype=dtype).repeat(batch, names.NUM_SEGMENTS, 1, 1)
    out[..., :3, :3] = roma.rotvec_to_rotmat(rotvec)
    out[..., :3, 3] = torch.randn(batch, names.NUM_SEGMENTS, 3, generator=g, dtype=dtype) * 0.3
    return out


def random_local_rotations(shape, seed, angle=0.5, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    rotvec = (torch.rand(*shape, names.NUM_SEGMENTS, 3, generator=g, dtype=dtype) - 0.5) * 2 * angle
    return roma.rotvec_to_rotmat(rotvec)


# --- The repository artefact ------------------------------------------------------------------

def test_every_model_is_complete_and_matches_trimesh(repo):
    assert len(repo) >= 100
    V = repo.vertices_q.shape[1]
    assert repo.labels.shape == (V,)
    assert repo.labels.min() >= 0 and repo.labels.max() < names.NUM_SEGMENTS
    assert set(np.unique(repo.labels)) == set(range(names.NUM_SEGMENTS))
    assert repo.joints.shape == (len(repo), names.NUM_JOINTS, 3)
    assert repo.rest_frames.shape == (len(repo), names.NUM_SEGMENTS, 4, 4)
    w = repo.skin_weights.astype(np.float64)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=5e-3)
    for i in range(len(repo)):
        v = repo.vertices(i)
        mesh = trimesh.Trimesh(v, repo.faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert repo.volume[i] == pytest.approx(mesh.volume, rel=1e-9)
        lo, hi = mesh.bounds
        assert repo.stature[i] == pytest.approx(hi[2] - lo[2], abs=1e-9)
        assert lo[2] == pytest.approx(0.0, abs=1e-4)  # feet on the floor


def test_model_buffers_and_device_dtype(repo):
    m = repo.model(0)
    assert isinstance(m, torch.nn.Module)
    buffers = dict(m.named_buffers())
    for key in ("vertices", "faces", "labels", "skin_weights", "joints", "rest_frames"):
        assert key in buffers
    assert m.vertices.dtype == torch.float32
    m64 = m.to(torch.float64)
    assert m64.vertices.dtype == torch.float64 and m64.joints.dtype == torch.float64
    assert m64.faces.dtype == torch.int64
    assert m.sex in ("male", "female") and set(m.phenotype) >= {"gender", "height", "weight"}
    assert float(m.stature) == pytest.approx(repo.stature[0], rel=1e-6)


def test_rest_frames_are_rigid_and_follow_the_convention(repo):
    F = torch.from_numpy(repo.rest_frames).double()
    R = F[..., :3, :3]
    eye = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye.expand_as(R), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=torch.float64),
                               atol=1e-5, rtol=0)
    J = torch.from_numpy(repo.joints).double()
    # Origins at the proximal joints (pelvis: hip midpoint).
    for s in range(1, names.NUM_SEGMENTS):
        torch.testing.assert_close(F[:, s, :3, 3], J[:, names.SEGMENT_JOINT[s]], atol=1e-6, rtol=0)
    hips = 0.5 * (J[:, names.JOINT_INDEX["left_hip"]] + J[:, names.JOINT_INDEX["right_hip"]])
    torch.testing.assert_close(F[:, 0, :3, 3], hips, atol=1e-6, rtol=0)
    # Subject faces +X, left is +Y, Z up: pelvis X ≈ +X, Y ≈ +Y; the thigh's Z points up.
    pelvis = F[:, names.SEGMENT_INDEX["pelvis"], :3, :3]
    assert (pelvis[:, 0, 0] > 0.95).all() and (pelvis[:, 1, 1] > 0.95).all()
    thigh = F[:, names.SEGMENT_INDEX["left_thigh"], :3, 2]
    assert (thigh[:, 2] > 0.9).all()
    # Left limbs on +Y, right limbs on -Y.
    assert (J[:, names.JOINT_INDEX["left_shoulder"], 1] > 0.1).all()
    assert (J[:, names.JOINT_INDEX["right_shoulder"], 1] < -0.1).all()
    # Toes in front of the ankles (facing +X).
    v = repo.vertices(0)
    foot = repo.labels == names.SEGMENT_INDEX["left_foot"]
    assert v[foot, 0].max() > repo.joints[0, names.JOINT_INDEX["left_ankle"], 0] + 0.1


# --- Posing -----------------------------------------------------------------------------------

def test_identity_pose_gives_the_rest_shape(model):
    eye = torch.eye(4, dtype=torch.float64).expand(names.NUM_SEGMENTS, 4, 4)
    torch.testing.assert_close(model.pose_rigid(eye), model.vertices)
    torch.testing.assert_close(model.pose_lbs(eye), model.vertices)
    rots = torch.eye(3, dtype=torch.float64).expand(2, names.NUM_SEGMENTS, 3, 3)
    T = model.forward_kinematics(rots, torch.zeros(2, 3, dtype=torch.float64))
    torch.testing.assert_close(T, torch.eye(4, dtype=torch.float64).expand(2, 15, 4, 4))


def test_rigid_pose_keeps_distances_within_each_segment(model):
    T = random_poses(3, seed=1)
    posed = model.pose_rigid(T)  # (3, V, 3)
    assert posed.shape == (3, model.vertices.shape[0], 3)
    g = torch.Generator().manual_seed(0)
    for s in range(names.NUM_SEGMENTS):
        idx = torch.nonzero(model.labels == s).flatten()
        idx = idx[torch.randperm(len(idx), generator=g)[:200]]
        d_rest = torch.cdist(model.vertices[idx], model.vertices[idx])
        d_posed = torch.cdist(posed[:, idx], posed[:, idx])
        torch.testing.assert_close(d_posed, d_rest.expand_as(d_posed), atol=1e-7, rtol=0)
    # Each point really moved with its own segment's transform (scipy/roma-free reference).
    i = 1234
    s = int(model.labels[i])
    ref = T[1, s, :3, :3] @ model.vertices[i] + T[1, s, :3, 3]
    torch.testing.assert_close(posed[1, i], ref)


def test_lbs_matches_rigid_posing_away_from_joints(model):
    rots = random_local_rotations((2,), seed=3, angle=0.4)
    T = model.forward_kinematics(rots, torch.tensor([[0.1, -0.2, 0.05], [0.0, 0.3, 0.0]],
                                                    dtype=torch.float64))
    own = model.skin_weights.gather(1, model.labels[:, None]).squeeze(1)
    rigid_only = own > 0.999
    assert rigid_only.sum() > 0.3 * len(own)
    torch.testing.assert_close(model.pose_lbs(T)[:, rigid_only], model.pose_rigid(T)[:, rigid_only],
                               atol=2e-3 * 0.5, rtol=0)
    # And where the weights blend, LBS differs from rigid posing (the test above is not vacuous).
    blended = own < 0.6
    diff = (model.pose_lbs(T)[:, blended] - model.pose_rigid(T)[:, blended]).norm(dim=-1)
    assert diff.max() > 0.01


def test_lbs_against_explicit_sum():
    g = torch.Generator().manual_seed(5)
    pts = torch.randn(7, 3, generator=g, dtype=torch.float64)
    w = torch.rand(7, names.NUM_SEGMENTS, generator=g, dtype=torch.float64)
    w = w / w.sum(1, keepdim=True)
    T = random_poses(2, seed=6)
    out = lbs(T, pts, w)
    ref = torch.zeros(2, 7, 3, dtype=torch.float64)
    for b in range(2):
        for v in range(7):
            for s in range(names.NUM_SEGMENTS):
                ref[b, v] += w[v, s] * (T[b, s, :3, :3] @ pts[v] + T[b, s, :3, 3])
    torch.testing.assert_close(out, ref)


def test_shape_errors_name_the_argument(model):
    with pytest.raises(ShapeError, match="transforms"):
        model.pose_rigid(torch.eye(4).expand(14, 4, 4))
    with pytest.raises(ShapeError, match="labels"):
        rigid_transform(torch.eye(4).expand(15, 4, 4), torch.zeros(5, 3), torch.zeros(4).long())
    with pytest.raises(ValueError, match="labels"):
        rigid_transform(torch.eye(4).expand(3, 4, 4), torch.zeros(5, 3), torch.full((5,), 3))
    with pytest.raises(ShapeError, match="joints"):
        ArticulatedModel(model.vertices, model.faces, model.labels, model.skin_weights,
                         model.joints[:13], model.rest_frames, 1.0, 1.0)
    with pytest.raises(ValueError, match="labels"):
        ArticulatedModel(model.vertices, model.faces, model.labels + 15, model.skin_weights,
                         model.joints, model.rest_frames, 1.0, 1.0)


# --- Forward kinematics -----------------------------------------------------------------------

def test_fk_vectorised_equals_loop(model):
    rots = random_local_rotations((2, 3), seed=7, angle=1.5)
    trans = torch.randn(2, 3, 3, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    T = forward_kinematics(rots, trans, model.rest_frames)
    T_loop = forward_kinematics_loop(rots, trans, model.rest_frames)
    assert T.shape == (2, 3, names.NUM_SEGMENTS, 4, 4)
    torch.testing.assert_close(T, T_loop)


def test_fk_keeps_joints_shared_and_rotates_in_anatomical_axes(model):
    rots = random_local_rotations((4,), seed=9, angle=1.0)
    T = model.forward_kinematics(rots, torch.zeros(4, 3, dtype=torch.float64))
    # Each joint is moved identically by its proximal and distal segments (no dislocation).
    for j, (p, c) in enumerate(names.JOINT_PAIRS):
        q = model.joints[j]
        qp = T[:, p, :3, :3] @ q + T[:, p, :3, 3]
        qc = T[:, c, :3, :3] @ q + T[:, c, :3, 3]
        torch.testing.assert_close(qp, qc)
    # A rotation of the left shank about its anatomical Y (left) axis flexes the knee: the ankle
    # moves posteriorly (-X) and up, and the thigh does not move.
    theta = 0.5
    rots = torch.eye(3, dtype=torch.float64).repeat(names.NUM_SEGMENTS, 1, 1)
    shank = names.SEGMENT_INDEX["left_shank"]
    rots[shank] = roma.rotvec_to_rotmat(torch.tensor([0.0, theta, 0.0], dtype=torch.float64))
    T = model.forward_kinematics(rots, torch.zeros(3, dtype=torch.float64))
    ankle = model.joints[names.JOINT_INDEX["left_ankle"]]
    knee = model.joints[names.JOINT_INDEX["left_knee"]]
    moved = T[shank, :3, :3] @ ankle + T[shank, :3, 3]
    assert moved[0] < ankle[0] - 0.1 and moved[2] > ankle[2]
    # The angle between the rest and the moved shank is theta (rotation about an axis through
    # the knee that is orthogonal to the shank).
    a, b = ankle - knee, moved - knee
    assert torch.arccos((a @ b) / (a.norm() * b.norm())) == pytest.approx(theta, abs=1e-9)
    torch.testing.assert_close(T[names.SEGMENT_INDEX["left_thigh"]], torch.eye(4, dtype=torch.float64))


def test_root_translation_moves_everything(model):
    rots = torch.eye(3, dtype=torch.float64).expand(names.NUM_SEGMENTS, 3, 3)
    t = torch.tensor([0.5, -1.0, 0.2], dtype=torch.float64)
    T = model.forward_kinematics(rots, t)
    torch.testing.assert_close(T[:, :3, 3], t.expand(names.NUM_SEGMENTS, 3))


# --- Mesh measures and sampling ---------------------------------------------------------------

def test_volume_and_stature_functions_match_trimesh(model):
    T = model.forward_kinematics(random_local_rotations((), seed=11, angle=0.2),
                                 torch.tensor([0.3, 0.1, 0.0], dtype=torch.float64))
    v = model.pose_lbs(T)
    mesh = trimesh.Trimesh(v.numpy(), model.faces.numpy(), process=False)
    assert float(mesh_volume(v, model.faces)) == pytest.approx(mesh.volume, rel=1e-9)
    assert float(stature(v)) == pytest.approx(mesh.extents[2], rel=1e-12)


def test_sample_points_deterministic_and_uniform_by_area(model):
    n = 20000
    p1, n1, l1 = model.sample_points(n, seed=4)
    p2, n2, l2 = model.sample_points(n, seed=4)
    p3, _, _ = model.sample_points(n, seed=5)
    assert p1.shape == (n, 3) and n1.shape == (n, 3) and l1.shape == (n,)
    torch.testing.assert_close(p1, p2)
    assert torch.equal(l1, l2) and torch.equal(n1, n2)
    assert not torch.allclose(p1, p3)
    torch.testing.assert_close(n1.norm(dim=-1), torch.ones(n, dtype=torch.float64))
    # Per-segment share of samples vs. trimesh's face areas (faces labelled by majority vote).
    mesh = trimesh.Trimesh(model.vertices.numpy(), model.faces.numpy(), process=False)
    lab = model.labels.numpy()[model.faces.numpy()]
    face_lab = np.array([np.bincount(r, minlength=15).argmax() for r in lab])
    area = np.bincount(face_lab, weights=mesh.area_faces, minlength=15) / mesh.area
    share = np.bincount(l1.numpy(), minlength=15) / n
    sigma = np.sqrt(area * (1 - area) / n)
    assert np.all(np.abs(share - area) < 5 * sigma + 0.01)
    # Samples lie on the surface: their nearest vertex is within one edge length and usually
    # carries the same label.
    tree = cKDTree(model.vertices.numpy())
    dist, nearest = tree.query(p1.numpy())
    assert dist.max() < mesh.edges_unique_length.max()
    assert (model.labels.numpy()[nearest] == l1.numpy()).mean() > 0.95
    # Normals are the outward face normals (trimesh's): the mesh is consistently wound outward.
    assert mesh.volume > 0


# --- Selection --------------------------------------------------------------------------------

def grid_neighbours(repo, i):
    """Models of the same sex whose phenotype differs from model i by one grid step in one axis."""
    P = repo.phenotype
    names_ = repo.phenotype_names
    same = np.flatnonzero(repo.sex == repo.sex[i])
    out = {i}
    for axis in ("height", "weight", "muscle"):
        a = names_.index(axis)
        values = np.unique(P[same, a])
        k = int(np.argmin(np.abs(values - P[i, a])))
        for kk in (k - 1, k + 1):
            if 0 <= kk < len(values):
                target = P[i].copy()
                target[a] = values[kk]
                match = same[np.all(np.isclose(P[same], target), axis=1)]
                out.update(int(m) for m in match)
    return out


@pytest.mark.parametrize("i", [0, 37, 64, 119])
def test_select_returns_the_model_or_a_grid_neighbour(repo, i):
    m = repo.model(i, dtype=torch.float64)
    # Moved rigidly as a whole (yaw + translation on the floor): exactly the same model.
    yaw = roma.rotvec_to_rotmat(torch.tensor([0.0, 0.0, 1.1], dtype=torch.float64))
    v = m.vertices @ yaw.T + torch.tensor([1.0, -2.0, 0.0], dtype=torch.float64)
    mesh = trimesh.Trimesh(v.numpy(), m.faces.numpy(), process=False)
    idx, dist = repo.select(mesh.extents[2], mesh.volume, sex=m.sex)
    assert idx[0] == i and dist[0] < 1e-6
    # Standing, arms moved with LBS (the hull's height is still the stature; the volume
    # changes a little): the model or one of its grid neighbours.
    rots = random_local_rotations((), seed=i, angle=0.4)
    arms = [names.SEGMENT_INDEX[f"{side}_{seg}"] for side in ("left", "right")
            for seg in ("upper_arm", "forearm", "hand")]
    keep = [s for s in range(names.NUM_SEGMENTS) if s not in arms]
    rots[keep] = torch.eye(3, dtype=torch.float64)
    T = m.forward_kinematics(rots, torch.zeros(3, dtype=torch.float64))
    v = m.pose_lbs(T)
    mesh = trimesh.Trimesh(v.numpy(), m.faces.numpy(), process=False)
    idx, _ = repo.select(mesh.extents[2], mesh.volume, sex=m.sex, k=1)
    assert int(idx[0]) in grid_neighbours(repo, i)
    idx_any, _ = repo.select(mesh.extents[2], mesh.volume, sex=None)
    assert int(idx_any[0]) in grid_neighbours(repo, i) | set(np.flatnonzero(repo.sex != m.sex))


def test_select_k_sex_and_errors(repo):
    idx, d = repo.select(1.75, 0.075, sex="female", k=5)
    assert len(idx) == 5 and np.all(np.diff(d) >= 0)
    assert np.all(repo.sex[idx] == "female")
    # The metric: normalised by the repository's spreads.
    s_sd, v_sd = np.std(repo.stature), np.std(repo.volume)
    ref = np.hypot((1.75 - repo.stature[idx]) / s_sd, (0.075 - repo.volume[idx]) / v_sd)
    np.testing.assert_allclose(d, ref)
    all_d = np.hypot((1.75 - repo.stature) / s_sd, (0.075 - repo.volume) / v_sd)
    assert d[0] == pytest.approx(all_d[repo.sex == "female"].min())
    with pytest.raises(TorchmocapError, match="sex"):
        repo.select(1.75, 0.075, sex="x")
    with pytest.raises(TorchmocapError, match="stature"):
        repo.select(float("nan"), 0.075)
    with pytest.raises(TorchmocapError, match="k must"):
        repo.select(1.75, 0.075, k=0)
    with pytest.raises(TorchmocapError, match="index"):
        repo.model(len(repo))


def test_missing_repository_file_names_it(tmp_path):
    with pytest.raises(TorchmocapError, match="nothere.npz"):
        load_repository(tmp_path / "nothere.npz")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_posing_on_cuda(repo):
    m = repo.model(3).to("cuda")
    rots = random_local_rotations((2,), seed=1).float().cuda()
    T = m.forward_kinematics(rots, torch.zeros(2, 3, device="cuda"))
    cpu = repo.model(3)
    T_cpu = cpu.forward_kinematics(rots.cpu(), torch.zeros(2, 3))
    torch.testing.assert_close(m.pose_lbs(T).cpu(), cpu.pose_lbs(T_cpu), atol=1e-4, rtol=0)


# --- Figure 2: upper-arm length vs stature over ANSUR II --------------------------------------

@pytest.fixture(scope="module")
def ansur():
    folder = SHARED_DATA / "anthropometry"
    if not (folder / "ansur2_male_public.csv").is_file():
        pytest.skip("../shared/data/anthropometry is absent")
    from torchmocap.body.ansur import read_ansur

    return read_ansur(folder)


def test_repository_spans_the_population_statures(repo, ansur):
    for sex in ("male", "female"):
        s = ansur[sex]["stature"] / 1000.0
        lo, hi = np.percentile(s, [5, 95])
        st = repo.stature[repo.sex == sex]
        assert st.min() <= lo and st.max() >= hi, sex


@pytest.fixture(scope="module")
def hanging_arm(repo):
    """The Figure 2 measure of every model, both sides (arms hanging, ANSUR landmark rule)."""
    return {side: repo.acromion_radiale(side) for side in ("left", "right")}


def test_fig2_upper_arm_trend_within_population(repo, ansur, hanging_arm):
    """The repository's acromion–radiale in ANSUR II's posture (arms hanging, elbows straight)
    trends within ±2 residual SD of ANSUR II's regression at every stature it spans."""
    from torchmocap.body.ansur import trend_vs_population

    for sex in ("male", "female"):
        m = repo.sex == sex
        t = trend_vs_population(repo.stature[m], hanging_arm["left"][m], ansur[sex]["stature"],
                                ansur[sex]["acromionradialelength"])
        assert np.all(np.abs(t["z"]) <= 2.0), (sex, t["z"].min(), t["z"].max())


def test_fig2_measure_is_symmetric_and_equals_posing_one_model(repo, hanging_arm):
    """The batched measure equals the per-model path through ArticulatedModel.pose_lbs /
    posed_joints (the repository's own skinning), and anny's symmetric body gives the same
    length on both sides."""
    from torchmocap.body import ansur, build

    # measured: mean |right - left| 0.09 mm, at most 1.9 mm (the heaviest, most muscular women)
    diff = np.abs(hanging_arm["right"] - hanging_arm["left"])
    assert diff.mean() < 2e-4 and diff.max() < 2.5e-3
    ref = build.reference_model_index(repo.phenotype)
    assert ref == 28 and np.allclose(repo.phenotype[ref, :6], build.REFERENCE_PHENOTYPE, atol=0.02)

    def posed(i):
        m = repo.model(i, dtype=torch.float64)
        T = ansur.hanging_arm_poses(m.joints)
        return m.pose_lbs(T).numpy(), m.posed_joints(T).numpy()

    marks = ansur.ansur_landmarks(*posed(ref), repo.faces)
    for i in (ref, 100):
        v, j = posed(i)
        for side in ("left", "right"):
            a, r = (np.einsum("kc,k->c", v[repo.faces[marks[f"{side}_{n}"][0]]],
                              marks[f"{side}_{n}"][1]) for n in ("acromion", "radiale"))
            axis = j[names.JOINT_INDEX[f"{side}_elbow"]] - j[names.JOINT_INDEX[f"{side}_shoulder"]]
            length = abs((r - a) @ axis) / np.linalg.norm(axis)
            assert length == pytest.approx(hanging_arm[side][i], abs=1e-9)
            assert 0.25 < length < 0.45


def test_hanging_arm_poses_vertical_straight_and_rigid(repo):
    from torchmocap.body import ansur
    from torchmocap.body.model import posed_joints

    m = repo.model(100, dtype=torch.float64)
    T = ansur.hanging_arm_poses(m.joints)
    assert T.shape == (names.NUM_SEGMENTS, 4, 4)
    j = m.posed_joints(T)
    torch.testing.assert_close(posed_joints(T, m.joints), j, atol=1e-12, rtol=0)
    down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    J = names.JOINT_INDEX
    arm_segments = []
    for side in ("left", "right"):
        sh, el, wr = (J[f"{side}_{n}"] for n in ("shoulder", "elbow", "wrist"))
        upper, fore = j[el] - j[sh], j[wr] - j[el]
        torch.testing.assert_close(upper / upper.norm(), down, atol=1e-6, rtol=0)  # vertical
        torch.testing.assert_close(fore / fore.norm(), down, atol=1e-6, rtol=0)  # elbow straight
        torch.testing.assert_close(j[sh], m.joints[sh], atol=1e-12, rtol=0)
        # the forearm moves as one with the hand (the wrist it carries lands on the posed wrist)
        fore_pose = T[names.SEGMENT_INDEX[f"{side}_forearm"]]
        torch.testing.assert_close(fore_pose[:3, :3] @ m.joints[wr] + fore_pose[:3, 3], j[wr],
                                   atol=1e-12, rtol=0)
        for a, b in ((sh, el), (el, wr)):  # segment lengths kept
            assert float((j[b] - j[a]).norm()) == pytest.approx(
                float((m.joints[b] - m.joints[a]).norm()), abs=1e-12)
        # The upper-arm rotation is the minimal one: its axis is perpendicular to both the rest
        # arm and the vertical, and its angle is the angle between them.
        rest = m.joints[el] - m.joints[sh]
        rotvec = roma.rotmat_to_rotvec(T[names.SEGMENT_INDEX[f"{side}_upper_arm"], :3, :3])
        assert abs(float(rotvec @ rest)) < 1e-9 and abs(float(rotvec[2])) < 1e-9
        angle = torch.arccos(-rest[2] / rest.norm())
        assert float(rotvec.norm()) == pytest.approx(float(angle), abs=1e-9)
        assert float(angle) > np.radians(30)  # the A-pose arm really moved
        arm_segments += [names.SEGMENT_INDEX[f"{side}_{s}"] for s in ("upper_arm", "forearm", "hand")]
    eye = torch.eye(4, dtype=torch.float64)
    for s in set(range(names.NUM_SEGMENTS)) - set(arm_segments):
        torch.testing.assert_close(T[s], eye)
    # Skinned: each segment's rigid part (all weight on that segment) keeps its distances, and
    # the vertices with no weight on the arms do not move.
    v = m.pose_lbs(T)
    w = m.skin_weights
    for s in arm_segments:
        idx = torch.nonzero(w[:, s] >= 1.0 - 1e-12).flatten()[:300]  # upper arm: 48 vertices
        assert len(idx) > 20
        exact = dict(compute_mode="donot_use_mm_for_euclid_dist")
        torch.testing.assert_close(torch.cdist(v[idx], v[idx], **exact),
                                   torch.cdist(m.vertices[idx], m.vertices[idx], **exact),
                                   atol=1e-9, rtol=0)
    still = w[:, arm_segments].sum(1) == 0
    torch.testing.assert_close(v[still], m.vertices[still], atol=1e-12, rtol=0)
    assert (v - m.vertices).norm(dim=-1).max() > 0.2


def _box_arms(stretch=1.0, abduct_deg=0.0):
    """Two box arms hanging from shoulders at y = ±0.19 m, each with an inner box (so the
    outermost hit is not the first), optionally stretched along z and abducted in the coronal
    plane about the shoulder. Returns vertices (V, 3), faces (F, 3), joints (J, 3), weights (V, S)."""
    parts, weights = [], []
    joints = np.zeros((names.NUM_JOINTS, 3))
    for side, sign in (("left", 1.0), ("right", -1.0)):
        seg = names.SEGMENT_INDEX[f"{side}_upper_arm"]
        for lo, hi in (((-0.04, 0.15, 0.90), (0.04, 0.23, 1.50)),
                       ((-0.02, 0.17, 1.00), (0.02, 0.21, 1.47))):
            lo, hi = np.array(lo), np.array(hi)
            box = trimesh.creation.box(extents=hi - lo)
            box.apply_translation((lo + hi) / 2)
            box.vertices[:, 1] *= sign
            box.vertices[:, 2] *= stretch
            parts.append(box)
            w = np.zeros((len(box.vertices), names.NUM_SEGMENTS))
            w[:, seg] = 1.0
            weights.append(w)
        for n, z in (("shoulder", 1.45), ("elbow", 1.15), ("wrist", 0.90)):
            joints[names.JOINT_INDEX[f"{side}_{n}"]] = (0.0, sign * 0.19, z * stretch)
    mesh = trimesh.util.concatenate(parts)
    v, f, w = np.array(mesh.vertices), np.array(mesh.faces), np.concatenate(weights)
    if abduct_deg:
        for side, sign in (("left", 1.0), ("right", -1.0)):
            seg = names.SEGMENT_INDEX[f"{side}_upper_arm"]
            sh = joints[names.JOINT_INDEX[f"{side}_shoulder"]].copy()
            R = roma.rotvec_to_rotmat(torch.tensor([sign * np.radians(abduct_deg), 0.0, 0.0],
                                                   dtype=torch.float64)).numpy()
            on = w[:, seg] == 1
            v[on] = (v[on] - sh) @ R.T + sh
            for n in ("elbow", "wrist"):
                k = names.JOINT_INDEX[f"{side}_{n}"]
                joints[k] = R @ (joints[k] - sh) + sh
    return v, f, joints, w


def test_ansur_landmark_rule_on_box_arms():
    """Analytic: on a vertical box arm (top z = 1.50, lateral face y = ±0.23, shoulder at
    z = 1.45, elbow at z = 1.15) the acromion is (0, ±0.20, 1.50), the radiale (0, ±0.23, 1.14),
    and acromion–radiale 0.36 m; the landmarks, carried as face points to a copy stretched by k
    along z, give 0.36 k, also when that copy is abducted by 40° (the posing brings it down)."""
    from torchmocap.body import ansur

    v, f, j, w = _box_arms()
    marks = ansur.ansur_landmarks(v, j, f)
    assert set(marks) == set(ansur.ANSUR_LANDMARKS)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        for n, expected in (("acromion", (0.0, sign * 0.20, 1.50)), ("radiale", (0.0, sign * 0.23, 1.14))):
            face, bary = marks[f"{side}_{n}"]
            assert bary.min() >= 0 and bary.sum() == pytest.approx(1.0)
            np.testing.assert_allclose(bary @ v[f[face]], expected, atol=1e-12)
    k = 1.1
    models = [_box_arms(), _box_arms(stretch=k), _box_arms(stretch=k, abduct_deg=40.0)]
    V = np.stack([m[0] for m in models])
    J = np.stack([m[2] for m in models])
    for side in ("left", "right"):
        length = ansur.ansur_arm_length(V, J, f, w, reference=0, side=side)
        np.testing.assert_allclose(length, [0.36, 0.36 * k, 0.36 * k], atol=1e-9)
    # Picked on the abducted copy instead, the rule sees the same posed geometry (re-picked on the
    # stretched arm: acromion at 1.5 k, radiale 1 cm below the elbow at 1.15 k).
    length = ansur.ansur_arm_length(V, J, f, w, reference=2)
    np.testing.assert_allclose(length[1:], 1.5 * k - (1.15 * k - 0.01), atol=1e-9)
    with pytest.raises(ValueError, match="misses"):
        ansur.ray_outermost_hit(v, f, np.array([5.0, 0, 0]), np.array([0, 0, 1.0]))
    with pytest.raises(ValueError, match="side"):
        ansur.ansur_arm_length(V, J, f, w, reference=0, side="up")


def test_fig2_trend_function_against_numpy(ansur):
    """trend_vs_population against an independent computation (a population's own trend is 0 SD)."""
    from torchmocap.body.ansur import trend_vs_population

    s, a = ansur["male"]["stature"], ansur["male"]["acromionradialelength"]
    t = trend_vs_population(s / 1000.0, a / 1000.0, s, a)
    np.testing.assert_allclose(t["z"], 0.0, atol=1e-8)
    shifted = trend_vs_population(s / 1000.0, a / 1000.0 + 0.021, s, a)
    resid = a - np.polyval(np.polyfit(s, a, 1), s)
    np.testing.assert_allclose(shifted["z"], 21.0 / resid.std(ddof=2), rtol=1e-9)


# --- Builder (needs anny) ---------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.skipif(not HAS_ANNY, reason="anny is not installed")
def test_builder_rebuilds_a_model_that_matches_the_artefact(repo):
    from torchmocap.body import build

    i = 77
    phen = dict(zip(repo.phenotype_names, map(float, repo.phenotype[i])))
    anny_model = build.load_anny()
    built = build.build_models(anny_model, [phen])
    assert np.array_equal(built.faces, repo.faces) and np.array_equal(built.labels, repo.labels)
    assert np.abs(built.vertices_q[0].astype(int) - repo.vertices_q[i].astype(int)).max() <= 1
    np.testing.assert_allclose(built.joints[0], repo.joints[i], atol=1e-5)
    np.testing.assert_allclose(built.rest_frames[0], repo.rest_frames[i], atol=1e-5)
    assert built.stature[0] == pytest.approx(repo.stature[i], abs=2e-4)
    assert built.volume[0] == pytest.approx(repo.volume[i], rel=1e-4)


@pytest.mark.slow
@pytest.mark.skipif(not HAS_ANNY, reason="anny is not installed")
def test_upper_arm_calibration_meets_the_ratio_and_keeps_the_rest(repo):
    """The optional upper-arm calibration (anny's measure-upperarm-length local change): the
    shoulder->elbow joint distance becomes 0.186 x stature on both sides, the stature and the
    forearm do not change, and anny's own arm comes back with the change at 0."""
    from torchmocap.body import build

    anny_model = build.load_anny()
    phen = [dict(zip(build.PHENOTYPE_NAMES, map(float, repo.phenotype[i][:6]))) for i in (5, 100)]
    cal = build.calibrate_upper_arm(anny_model, phen, build.WINTER_UPPER_ARM_RATIO)
    before, after = build.build_models(anny_model, phen), build.build_models(anny_model, cal)
    J = names.JOINT_INDEX
    for side in ("left", "right"):
        sh, el, wr = J[f"{side}_shoulder"], J[f"{side}_elbow"], J[f"{side}_wrist"]
        arm = np.linalg.norm(after.joints[:, el] - after.joints[:, sh], axis=-1)
        np.testing.assert_allclose(arm / after.stature, build.WINTER_UPPER_ARM_RATIO, atol=2e-4)
        fore = lambda b: np.linalg.norm(b.joints[:, wr] - b.joints[:, el], axis=-1)  # noqa: E731
        np.testing.assert_allclose(fore(after), fore(before), atol=1e-3)
        assert (np.linalg.norm(before.joints[:, el] - before.joints[:, sh], axis=-1) < arm - 0.03).all()
    np.testing.assert_allclose(after.stature, before.stature, atol=2e-4)
    zero = build.build_models(anny_model, [dict(p, **{build.UPPER_ARM_KEY: 0.0}) for p in phen])
    np.testing.assert_allclose(zero.joints, before.joints, atol=1e-6)
    with pytest.raises(ValueError):
        build.calibrate_upper_arm(anny_model, phen, 1.5)


@pytest.mark.slow
@pytest.mark.skipif(not HAS_ANNY, reason="anny is not installed")
def test_fit_phenotype_reaches_a_stature_and_volume(repo):
    from torchmocap.body import build, fit_phenotype

    target_s, target_v = 1.80, 0.078
    phen, m = fit_phenotype(target_s, target_v, sex="male", model=build.load_anny(), steps=80)
    mesh = trimesh.Trimesh(m.vertices.double().numpy(), m.faces.numpy(), process=False)
    assert mesh.extents[2] == pytest.approx(target_s, rel=0.01)
    assert mesh.volume == pytest.approx(target_v, rel=0.03)


def test_hull_volume_factor_by_camera_count():
    from torchmocap.body.repository import HULL_VOLUME_FACTORS, hull_volume_factor

    assert hull_volume_factor(8) == HULL_VOLUME_FACTORS[8] and hull_volume_factor(12) == HULL_VOLUME_FACTORS[8]
    assert hull_volume_factor(2) == HULL_VOLUME_FACTORS[4]
    f5, f6, f4 = hull_volume_factor(5)[0], HULL_VOLUME_FACTORS[6][0], HULL_VOLUME_FACTORS[4][0]
    assert f5 == pytest.approx((f4 + f6) / 2)
    assert HULL_VOLUME_FACTORS[4][0] > HULL_VOLUME_FACTORS[6][0] > HULL_VOLUME_FACTORS[8][0] > 1


@pytest.mark.parametrize("i", [0, 37, 64, 119])
def test_select_from_a_carved_hull(repo, i):
    """Carve the visual hull of a posed repository model from 8 rendered views, then select.

    The hull is a superset of the body (phantom volume between the legs and arms, voxel
    quantisation), so its volume is divided by the pipeline's 8-camera ``hull_volume_factor``
    (``auto``: :func:`hull_volume_factor`) before matching; the model itself or one of its grid
    neighbours must come back.
    """
    from torchmocap.cameras import ring_rig
    from torchmocap.body.repository import hull_volume_factor
    from torchmocap.hull import VoxelGrid, carve_coarse_to_fine, hull_stats
    from torchmocap.render import render_masks
    from torchmocap.utils import torch_threads

    m = repo.model(i, dtype=torch.float64)
    # standing (the hull's top is then the stature), arms moved by LBS
    rots = random_local_rotations((), seed=i, angle=0.4)
    arms = [names.SEGMENT_INDEX[f"{side}_{seg}"] for side in ("left", "right")
            for seg in ("upper_arm", "forearm", "hand")]
    rots[[s for s in range(names.NUM_SEGMENTS) if s not in arms]] = torch.eye(3, dtype=torch.float64)
    T = m.forward_kinematics(rots, torch.zeros(3, dtype=torch.float64))
    v = m.pose_lbs(T)
    rig = ring_rig(8, radius=4.0, height=1.6, target_height=0.9, size=(480, 360))
    with torch_threads(1):
        masks = render_masks(v.float(), m.faces, rig.to(dtype=torch.float32))[None]
        lo = (v.min(0).values - 0.1).tolist()
        hi = (v.max(0).values + 0.1).tolist()
        lo[2] = 0.0
        carved = carve_coarse_to_fine(masks, rig, VoxelGrid.from_bounds(lo, hi, 0.01), min_views=2)
    st = hull_stats(carved)
    assert bool(st.valid[0])
    volume = float(st.volume[0]) / hull_volume_factor(8)[0]
    assert float(st.volume[0]) >= 0.95 * float(trimesh.Trimesh(v.numpy(), m.faces.numpy()).volume)
    idx, _ = repo.select(float(st.top[0]), volume, sex=m.sex)
    # Stature and volume cannot tell weight from muscle (one step more muscle and one step less
    # weight give nearly the same volume), so the selected model must lie within one grid step
    # on every axis (height, weight, muscle) of the source; measured: 3 of the 4 return the
    # source or a one-axis neighbour, model 64 returns 62 (+1 muscle, -1 weight).
    P, n = repo.phenotype, repo.phenotype_names
    k = int(idx[0])
    assert repo.sex[k] == m.sex
    for axis in ("height", "weight", "muscle"):
        a = n.index(axis)
        values = np.unique(P[repo.sex == m.sex, a])
        step = np.abs(np.searchsorted(values, P[k, a] - 1e-9) - np.searchsorted(values, P[i, a] - 1e-9))
        assert step <= 1, (i, k, axis, float(st.top[0]), float(st.volume[0]))


def test_sample_surface_interpolates_vertex_values(model):
    # interpolating the vertex positions themselves must give the sampled points back
    from torchmocap.body.model import sample_surface

    v = model.vertices.double()
    pts, nrm, lab = sample_surface(v, model.faces, model.labels, 500, seed=2)
    p2, n2, l2, at = sample_surface(v, model.faces, model.labels, 500, seed=2, weights=v)
    assert torch.equal(pts, p2) and torch.equal(nrm, n2) and torch.equal(lab, l2)
    torch.testing.assert_close(at, pts, atol=1e-12, rtol=0)
    _, _, _, w = sample_surface(v, model.faces, model.labels, 500, seed=2, weights=model.skin_weights.double())
    torch.testing.assert_close(w.sum(1), torch.ones(500, dtype=torch.float64), atol=1e-3, rtol=0)
