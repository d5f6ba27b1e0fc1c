"""The animated GLB: trimesh loads it, it has one key per frame, and glTF's own skinning formula,
evaluated on the file's accessors, gives the model's linear-blend-skinned vertices."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchmocap import names
from torchmocap.io.gltf import Z_UP_TO_Y_UP, read_glb_json, skin_influences, write_glb

_NP = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}
_N = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _accessor(doc, binary, i):
    a = doc["accessors"][i]
    v = doc["bufferViews"][a["bufferView"]]
    arr = np.frombuffer(binary, dtype=_NP[a["componentType"]], count=a["count"] * _N[a["type"]],
                        offset=v["byteOffset"])
    return arr.reshape(a["count"], _N[a["type"]]) if _N[a["type"]] > 1 else arr


def _trs(t, q):
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(q).as_matrix()
    m[:3, 3] = t
    return m


@pytest.fixture(scope="module")
def body():
    from torchmocap.body import load_repository
    from torchmocap.synthetic.motions import get_motion, ground

    m = load_repository().model(10).double()
    mo = ground(get_motion("gait", 12, 30), m)
    P = m.forward_kinematics(mo.local_rotations.double(), mo.root_translation.double())
    return m, P


def test_glb_skinning_reproduces_the_model(body, tmp_path):
    import trimesh

    m, P = body
    T = P.shape[0]
    valid = np.ones(T, bool)
    valid[5] = False  # holds frame 4's pose
    path = tmp_path / "body.glb"
    origins = m.rest_frames[:, :3, 3].numpy()
    write_glb(path, m.vertices.numpy(), m.faces.numpy(), m.skin_weights.numpy(), origins, P.numpy(),
              np.arange(T) / 30.0, names.SEGMENTS, valid=valid)
    # trimesh opens it: one body mesh with the model's vertices and faces
    scene = trimesh.load(path)
    geoms = list(scene.geometry.values())
    assert len(geoms) == 1 and len(geoms[0].vertices) == len(m.vertices) and len(geoms[0].faces) == len(m.faces)
    doc, binary = read_glb_json(path)
    anim = doc["animations"][0]
    assert len(anim["channels"]) == 2 * names.NUM_SEGMENTS
    times = _accessor(doc, binary, anim["samplers"][0]["input"])
    np.testing.assert_allclose(times, np.arange(T) / 30.0, atol=1e-6)  # one key per frame
    # glTF skinning on the file's data: v' = root @ sum_i w_i (node_i(t) @ IBM_i) v
    prim = doc["meshes"][0]["primitives"][0]
    V = _accessor(doc, binary, prim["attributes"]["POSITION"]).astype(np.float64)
    J = _accessor(doc, binary, prim["attributes"]["JOINTS_0"]).astype(int)
    W = _accessor(doc, binary, prim["attributes"]["WEIGHTS_0"]).astype(np.float64)
    skin = doc["skins"][0]
    ibm = _accessor(doc, binary, skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    root = _trs([0, 0, 0], doc["nodes"][0]["rotation"])
    np.testing.assert_allclose(doc["nodes"][0]["rotation"], Z_UP_TO_Y_UP)
    node_of = {c["target"]["node"]: {} for c in anim["channels"]}
    for c in anim["channels"]:
        node_of[c["target"]["node"]][c["target"]["path"]] = _accessor(doc, binary, anim["samplers"][c["sampler"]]["output"])
    jw, ww = skin_influences(m.skin_weights.numpy())
    for t in (0, 5, 9):
        G = np.stack([root @ _trs(node_of[n]["translation"][t], node_of[n]["rotation"][t]) @ ibm[k]
                      for k, n in enumerate(skin["joints"])])
        M = (W[:, :, None, None] * G[J]).sum(1)  # (V, 4, 4)
        got = (M[:, :3, :3] @ V[:, :, None])[..., 0] + M[:, :3, 3]
        src = 4 if t == 5 else t
        # the model with the same 4 influences, in glTF's Y-up world
        wt = np.zeros_like(m.skin_weights.numpy())
        np.put_along_axis(wt, jw.astype(int), ww.astype(np.float64), 1)
        want = torch.einsum("vs,sij->vij", torch.as_tensor(wt), P[src, :, :3]).numpy()
        want = (want[:, :, :3] @ m.vertices.numpy()[:, :, None])[..., 0] + want[:, :, 3]
        want = want @ root[:3, :3].T
        np.testing.assert_allclose(got, want, atol=2e-5)  # float32 storage, metres
    # the repository's bodies have at most 4 influences per vertex: the GLB is their exact skinning
    full = m.pose_lbs(P[0]).numpy() @ root[:3, :3].T
    G0 = np.stack([root @ _trs(node_of[n]["translation"][0], node_of[n]["rotation"][0]) @ ibm[k]
                   for k, n in enumerate(skin["joints"])])
    M0 = (W[:, :, None, None] * G0[J]).sum(1)
    got0 = (M0[:, :3, :3] @ V[:, :, None])[..., 0] + M0[:, :3, 3]
    assert int((m.skin_weights > 0).sum(1).max()) <= 4
    assert np.abs(got0 - full).max() < 5e-5
