"""Silhouette benchmark: how good the cut masks and the visual hull are on captures that stress them.

Synthetic captures (:func:`torchmocap.synthetic.synth.synthesize` with an
:class:`~torchmocap.synthetic.appearance.Appearance`) where the silhouettes are hard the way real
rooms and clothing make them hard: a shirt the colour of the wall, dark trousers on a dark floor,
floor shadows, the light changing halfway through the trial, sensor noise and fabric texture;
4, 6 and 8 cameras at 0.8, 1.5 and 2.5 m. Each capture is cut by the pipeline's own background
subtraction (``silhouettes.method=plate``) and carved by its own volume and carve, with the
project's default config, and measured against the capture's truth.

The fixed split (decided before any tuning; nothing is tuned on HELD-OUT)
--------------------------------------------------------------------------
Both parts have both sexes, heavy and light bodies from about 1.55 to 1.92 m, a 3 m walk (gait)
and an in-place motion; no subject, in-place motion, or (look, cameras, camera height) triple is
shared between them.

TUNING (repository index: sex, stature, volume)::

    73  female 1.55 m 0.040 m^3 (light)   walk, shirt = wall colour   4 cameras at 0.8 m
                                          jacks, sensor noise+texture  4 cameras at 2.5 m
    45  male   1.83 m 0.140 m^3 (heavy)   walk, dark trousers = floor colour on a dark floor  8 at 2.5 m
    117 female 1.81 m 0.111 m^3 (heavy)   walk, floor shadow 0.5      6 cameras at 1.5 m
    48  male   1.92 m 0.058 m^3 (light)   walk, light x0.8 halfway    8 cameras at 1.5 m
                                          walk, clean (reference)     6 cameras at 0.8 m

HELD-OUT::

    108 female 1.81 m 0.045 m^3 (light)   walk, shirt = wall colour   8 cameras at 1.5 m
    47  male   1.91 m 0.116 m^3 (heavy)   walk, dark grey trousers (28, 28, 32) on a dark floor  4 at 1.5 m
    12  male   1.66 m 0.041 m^3 (light)   walk, floor shadow 0.5      4 cameras at 2.5 m
                                          turn, sensor noise+texture  8 cameras at 0.8 m
    81  female 1.55 m 0.081 m^3 (heavy)   squat, light x0.85 halfway  6 cameras at 2.5 m
                                          walk, clean (reference)     6 cameras at 1.5 m

What the looks are, honestly: the room's walls are a light blue-grey (mean RGB about 148, 168, 181
in these rigs), not white, so "white-on-white" is a shirt of exactly the mean wall colour; the
floor is a mid-grey checker (about 127, 125, 120), so "dark-on-dark" darkens the floor to 0.35
of its colour (about 45, 44, 42) and dresses the trousers in that mean floor colour (tuning) or in
a dark grey (held-out). Shading only scales a body colour (ambient 0.5), so a camouflaged part
differs from the background by a brightness ratio in [0.5, 1], which is what shadow suppression
treats as a shadow.

Protocol of one capture
-----------------------
1. The subject is repository model ``i`` with its own chain (joint centres displaced by
   N(0, 15 mm^2), as in ``benchmark_accuracy.py``). The walk is the planted ``gait`` with its
   span chosen so that the root covers :data:`WALK_DISTANCE_M` (checked: ``walk_distance_m``),
   at ``fps = frames / span``; the in-place motions cover :data:`MOTION_SPAN_S`.
2. The ring of cameras (:data:`RIGS`: radius 5 m, 60 deg field of view for the walk) sees the
   whole walk: ``out_of_view_max`` is the largest fraction of the posed mesh's vertices outside
   an image (0 everywhere is the check).
3. The capture writes colour frames, empty plates and the exact masks under ``truth/masks``
   (never read as silhouettes); the pipeline cuts the masks from the plates.
4. Measured per capture, frame and camera (``silhouettes.json``):

   - mask IoU of the cut masks against the exact ones (mean, and the minimum over cameras x
     frames, with where), the missed and extra pixels as % of the true mask;
   - the fraction of the 14 true joint centres (``ground_truth.csv``) inside the carved hull per
     frame (mean and minimum over frames), and of the 15 segments' centroids (posed mesh), with
     the joints and segments that were lost and in how many frames. A subject's own chain moves
     some wrist or ankle centres out of the skin (a 15 mm offset against a 25 mm wrist), so the
     headline is the fraction among the points inside the posed mesh (generalised winding
     number), which a hull that contains the body must hold; the raw fraction is kept too;
   - hull stature error: the hull's top minus the posed mesh's top per frame (cm and %);
   - hull volume error: the hull's volume against the **posed** mesh's volume per frame
     (``mesh_volume`` of the skinned mesh; the rest body's volume is recorded too), in %;
   - whether the carving volume cut the subject: frames with posed-mesh vertices outside the
     batch's grid by more than 0.1 mm (our check) and the frames the pipeline itself reports as cut;
   - the end-to-end joint-centre error of ``Pipeline.run`` against the truth (``report.json``'s
     evaluation), tracked with the repository without the subject's model (as
     ``benchmark_accuracy.py``), unless ``--no-run``;
   - with ``--reference``, the hull measurements and the run again with the exact masks as
     silhouettes (``silhouettes.method=masks``): what a perfect cut gives at this frame rate and
     in this carving volume, so the difference is the cut's doing. (A walk of 3 m in 12 or 24
     frames moves 12-25 cm a frame: the tracker's error there is not the one of 60 fps.)

Usage::

    python scripts/benchmark_silhouettes.py --quick --out /tmp/silq        # smoke test
    python scripts/benchmark_silhouettes.py --split tuning --frames 12 --size 480x360 --out runs/silhouettes
    python scripts/benchmark_silhouettes.py --split tuning --reference ...  # + the exact-mask reference
    python scripts/benchmark_silhouettes.py --split heldout ...            # only once frozen
    python scripts/benchmark_silhouettes.py --quick --method masks --no-run  # exact masks: IoU 1

Writes ``OUT/silhouettes.json`` (one record per capture, rewritten after each) and
``OUT/silhouettes.md`` (a table per split); captures go to ``OUT/captures`` (reused when they
match), runs to ``OUT/runs``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import sys
import time
import traceback
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "scripts"):
    if str(_p) not in sys.path:  # run from a checkout without installing; benchmark_accuracy beside us
        sys.path.insert(0, str(_p))

from torchmocap import names  # noqa: E402

# --------------------------------------------------------------------------- the fixed split
#: The distance the walk's root covers, metres.
WALK_DISTANCE_M = 3.0
#: Seconds covered by the in-place motions (as in benchmark_accuracy.py).
MOTION_SPAN_S = {"jacks": 2.4, "squat": 3.0, "turn": 3.0}
#: Camera rings: a wide one that sees the whole 3 m walk, a closer one for motions in place.
RIGS = {"walk": {"radius": 5.0, "fov_deg": 60.0, "target_height": 0.9},
        "inplace": {"radius": 4.5, "fov_deg": 55.0, "target_height": 1.0}}
#: Std of the subject's own joint-centre displacements (metres), as in benchmark_accuracy.py.
JOINT_OFFSET_STD = 0.015
DARK_FLOOR = 0.35
#: A posed-mesh vertex counts as outside the carving volume when it is this far outside its box.
CUT_TOLERANCE_M = 1e-4

#: The looks: Appearance keyword arguments (``light_change_at`` is the fraction of the frames
#: after which the light changes) and NoiseOptions.
LOOKS: dict[str, dict[str, Any]] = {
    "clean": {"appearance": {}, "noise": ""},
    "wall_top": {"appearance": {"top": "wall"}, "noise": ""},
    "dark_bottom": {"appearance": {"bottom": "floor", "floor_gain": DARK_FLOOR}, "noise": ""},
    "dark_grey_bottom": {"appearance": {"bottom": (28, 28, 32), "floor_gain": DARK_FLOOR}, "noise": ""},
    "shadow": {"appearance": {}, "noise": "shadow=0.5"},
    "light_x0.8": {"appearance": {"light_change_at": 0.5, "light_change_gain": 0.8}, "noise": ""},
    "light_x0.85": {"appearance": {"light_change_at": 0.5, "light_change_gain": 0.85}, "noise": ""},
    "sensor": {"appearance": {"texture_sigma": 6.0}, "noise": "sensor_sigma=4"},
}

#: (look, subject, motion, cameras, camera height m) per split, in a fixed order.
SPLIT_CAPTURES: dict[str, tuple[tuple[str, int, str, int, float], ...]] = {
    "tuning": (
        ("wall_top", 73, "gait", 4, 0.8),
        ("dark_bottom", 45, "gait", 8, 2.5),
        ("shadow", 117, "gait", 6, 1.5),
        ("light_x0.8", 48, "gait", 8, 1.5),
        ("sensor", 73, "jacks", 4, 2.5),
        ("clean", 48, "gait", 6, 0.8),
    ),
    "heldout": (
        ("wall_top", 108, "gait", 8, 1.5),
        ("dark_grey_bottom", 47, "gait", 4, 1.5),
        ("shadow", 12, "gait", 4, 2.5),
        ("light_x0.85", 81, "squat", 6, 2.5),
        ("sensor", 12, "turn", 8, 0.8),
        ("clean", 81, "gait", 6, 1.5),
    ),
}

DEFAULT_FRAMES = 24
DEFAULT_SIZE = (480, 360)
QUICK_FRAMES = 4
QUICK_SIZE = (160, 120)

#: Pipeline overrides of every capture (on top of the default config): background subtraction,
#: no overlays or plots.
BASE_OVERRIDES = ("output.overlays=false", "output.plots=false")


@dataclass(frozen=True)
class Spec:
    """One capture of the benchmark; ``name`` identifies it on disk."""

    split: str
    look: str
    subject: int
    motion: str
    cameras: int
    height: float
    frames: int = DEFAULT_FRAMES
    size: tuple[int, int] = DEFAULT_SIZE

    @property
    def name(self) -> str:
        w, h = self.size
        return (f"{self.split}_{self.look}_s{self.subject:03d}_{self.motion}_c{self.cameras}"
                f"_h{int(round(self.height * 10)):02d}_t{self.frames}_{w}x{h}")

    @property
    def seed(self) -> int:
        return zlib.crc32(f"{self.look}/{self.subject}/{self.motion}/{self.cameras}/{self.height}".encode()) % (2 ** 31)

    @property
    def rig_kind(self) -> str:
        return "walk" if self.motion == "gait" else "inplace"

    def appearance(self):
        from torchmocap.synthetic.appearance import Appearance

        kw = dict(LOOKS[self.look]["appearance"])
        at = kw.pop("light_change_at", None)
        if at is not None:
            kw["light_change_frame"] = int(math.floor(at * self.frames))
        return Appearance(**kw)

    def noise(self):
        from torchmocap.synthetic.synth import NoiseOptions

        return NoiseOptions.parse(LOOKS[self.look]["noise"])


def split_specs(split: str = "tuning", frames: int = DEFAULT_FRAMES,
                size: tuple[int, int] = DEFAULT_SIZE) -> list[Spec]:
    """The captures of ``split`` (``tuning``, ``heldout`` or ``all``), in a fixed order."""
    parts = ("tuning", "heldout") if split == "all" else (split,)
    out = []
    for p in parts:
        if p not in SPLIT_CAPTURES:
            raise ValueError(f"--split: expected tuning, heldout or all, got {split!r}")
        out += [Spec(p, look, s, m, c, h, frames, tuple(size)) for look, s, m, c, h in SPLIT_CAPTURES[p]]
    return out


def quick_specs() -> list[Spec]:
    """The smoke test: one tiny capture (jacks, the light changing halfway, 4 cameras at 1.5 m)."""
    return [Spec("quick", "light_x0.8", 73, "jacks", 4, 1.5, QUICK_FRAMES, QUICK_SIZE)]


# --------------------------------------------------------------------------- captures
def walk_motion(model, frames: int, distance: float = WALK_DISTANCE_M):
    """The planted gait whose grounded root covers ``distance`` metres in ``frames`` frames.

    The planted walk's speed follows from the subject's legs (about 0.8-1.0 m/s), and the grounding
    of a sparsely sampled walk shortens it a little; the span is rescaled until the grounded
    walk covers the distance (to 1 %).
    """
    from torchmocap.synthetic import motions

    span = distance / 1.0
    for _ in range(6):
        mo = motions.gait(frames, frames / span)
        r = motions.ground(mo, model).root_translation
        d = float(r[-1, 0] - r[0, 0])
        if abs(d - distance) < 0.01 * distance or d <= 0:
            break
        span *= distance / d
    return mo


def spec_motion(spec: Spec, model):
    from torchmocap.synthetic.motions import get_motion

    if spec.motion == "gait":
        return walk_motion(model, spec.frames)
    return get_motion(spec.motion, spec.frames, spec.frames / MOTION_SPAN_S[spec.motion])


def spec_rig(spec: Spec):
    from torchmocap.cameras import ring_rig

    return ring_rig(spec.cameras, height=spec.height, size=tuple(spec.size), **RIGS[spec.rig_kind])


def spec_subject(spec: Spec, repo):
    from torchmocap.synthetic.synth import subject_with_own_chain

    return subject_with_own_chain(repo.model(spec.subject).double(), JOINT_OFFSET_STD, seed=spec.subject)


def _capture_ok(folder: Path, spec: Spec, subject_name: str, need_masks: bool) -> bool:
    """Whether ``folder`` is a complete capture of this spec (``subject.json`` is written last)."""
    p = folder / "subject.json"
    if not p.is_file() or not (folder / "truth" / "masks").is_dir():
        return False
    if need_masks and not (folder / "silhouettes").is_dir():
        return False
    try:
        info = json.loads(p.read_text())
    except ValueError:
        return False
    app = info.get("appearance") or {}
    return (info.get("model") == subject_name and info.get("motion") == spec.motion
            and info.get("frames") == spec.frames and len(info.get("cameras", [])) == spec.cameras
            and info.get("image_size") == list(spec.size) and info.get("seed") == spec.seed
            and info.get("noise") == dataclasses.asdict(spec.noise())
            and {k: app.get(k) for k in spec.appearance().to_dict()} == spec.appearance().to_dict()
            and info.get("rig") == {"height": spec.height, **RIGS[spec.rig_kind]})


def make_capture(spec: Spec, out: Path, repo, reuse: bool = True, need_masks: bool = False) -> tuple[Path, float]:
    """Synthesise the spec's capture into ``out/captures/<name>`` (or reuse a complete one).

    ``need_masks`` also writes the exact masks as ``silhouettes/`` (for ``--method masks``).

    Returns:
        (capture folder, synthesis seconds; 0 when reused).
    """
    from torchmocap.synthetic.synth import synthesize

    folder = out / "captures" / spec.name
    subject = spec_subject(spec, repo)
    if reuse and _capture_ok(folder, spec, subject.name, need_masks):
        return folder, 0.0
    t0 = time.perf_counter()
    synthesize(folder, subject, spec_motion(spec, subject), spec_rig(spec), seed=spec.seed, noise=spec.noise(),
               appearance=spec.appearance(), write_masks=need_masks, write_truth_masks=True)
    info = json.loads((folder / "subject.json").read_text())
    info["rig"] = {"height": spec.height, **RIGS[spec.rig_kind]}
    (folder / "subject.json").write_text(json.dumps(info, indent=2))
    return folder, time.perf_counter() - t0


# --------------------------------------------------------------------------- carving
def carved_batches(pipe, capture, indices: np.ndarray) -> Iterator[tuple[list[int], torch.Tensor, Any, dict]]:
    """The pipeline's own silhouettes and carve, batch by batch: ``(frames, masks (B, C, H, W),
    carved VoxelGrid, {frame: faces cut})``.

    Uses :meth:`Pipeline.carved_batches` when the pipeline has it (each batch its own volume);
    else the older stages (``prepare_silhouettes``, ``grid``, ``silhouettes``, ``carve``) the way
    ``Pipeline.hulls`` called them.
    """
    indices = np.asarray(indices)
    if hasattr(pipe, "carved_batches"):
        for idx, masks, batch in pipe.carved_batches(capture, indices):
            yield list(idx), masks, getattr(batch, "carved", batch), dict(getattr(batch, "cut", {}) or {})
        return
    state = pipe.prepare_silhouettes(capture, indices)
    grid, _ = pipe.grid(capture, state, indices)
    bs = pipe.config.batch_size
    for s in range(0, len(indices), bs):
        idx = indices[s:s + bs].tolist()
        masks = pipe.silhouettes(capture, idx, state)
        yield idx, masks, pipe.carve(masks, capture.rig, grid, frame_ids=idx), {}


def points_in_hull(points: torch.Tensor, carved, tolerance_voxels: int = 0) -> torch.Tensor:
    """Whether points lie in a kept voxel of a carved grid (or within ``tolerance_voxels`` voxels of one,
    in the max norm: a joint within a voxel of a thin limb's skin can fall in a carved voxel).

    Args:
        points: (B, N, 3) world points, metres, one set per carved frame.
        carved: a carved :class:`~torchmocap.hull.VoxelGrid` with occupancy (B, X, Y, Z).
        tolerance_voxels: dilate the occupancy by this many voxels first.

    Returns:
        (B, N) bool (False outside the grid).
    """
    occ = carved.occupancy
    if tolerance_voxels > 0:
        k = 2 * tolerance_voxels + 1
        occ = torch.nn.functional.max_pool3d(occ.to(torch.float32).unsqueeze(1), k, stride=1,
                                             padding=tolerance_voxels)[:, 0] > 0
    p = points.to(device=occ.device, dtype=torch.float64)
    lo = torch.tensor(carved.bounds_min, dtype=torch.float64, device=occ.device)
    ijk = torch.floor((p - lo) / carved.voxel_size).long()
    shape = torch.tensor(carved.shape, device=occ.device)
    ok = ((ijk >= 0) & (ijk < shape)).all(-1)
    ijk = torch.where(ok.unsqueeze(-1), ijk, torch.zeros_like(ijk))
    b = torch.arange(p.shape[0], device=occ.device).unsqueeze(1).expand(-1, p.shape[1])
    return ok & occ[b, ijk[..., 0], ijk[..., 1], ijk[..., 2]]


def winding_number(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor,
                   chunk: int = 8192) -> torch.Tensor:
    """Generalised winding number of points with respect to a closed mesh (1 inside, 0 outside).

    Args:
        points: (N, 3). vertices: (V, 3). faces: (F, 3), counter-clockwise seen from outside.

    Returns:
        (N,) the sum over faces of their solid angles / 4 pi (Van Oosterom and Strackee).
    """
    total = torch.zeros(points.shape[0], dtype=points.dtype, device=points.device)
    for s in range(0, faces.shape[0], chunk):
        f = faces[s:s + chunk]
        a, b, c = (vertices[f[:, k]].unsqueeze(0) - points.unsqueeze(1) for k in range(3))
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        det = (a * torch.cross(b, c, dim=-1)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        total += (2 * torch.atan2(det, den)).sum(-1)
    return total / (4 * math.pi)


def read_truth_masks(folder: Path, cameras: Sequence[str], frames: Sequence[int]) -> np.ndarray:
    """(B, C, H, W) bool exact masks from ``truth/masks/<cam>/<frame>.png``."""
    import cv2

    out = []
    for t in frames:
        row = []
        for cam in cameras:
            p = folder / "truth" / "masks" / cam / f"{int(t):06d}.png"
            m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if m is None:
                raise FileNotFoundError(f"{p}: missing exact mask (synthesize(write_truth_masks=True))")
            row.append(m > 0)
        out.append(np.stack(row))
    return np.stack(out)


def mask_scores(cut: np.ndarray, exact: np.ndarray) -> dict[str, np.ndarray]:
    """Per frame and camera (B, C): IoU, missed and extra pixels as fractions of the true mask.

    Args:
        cut, exact: (B, C, H, W) bool (``cut`` may be padded larger; it is cropped to ``exact``).
    """
    H, W = exact.shape[-2:]
    cut = cut[..., :H, :W]
    inter = (cut & exact).sum((-1, -2)).astype(np.float64)
    union = (cut | exact).sum((-1, -2)).astype(np.float64)
    area = exact.sum((-1, -2)).astype(np.float64)
    iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
    missed = np.where(area > 0, (exact & ~cut).sum((-1, -2)) / np.maximum(area, 1), 0.0)
    extra = np.where(area > 0, (cut & ~exact).sum((-1, -2)) / np.maximum(area, 1), 0.0)
    return {"iou": iou, "missed": missed, "extra": extra}


# --------------------------------------------------------------------------- one capture
def measure(spec: Spec, folder: Path, pipe, repo) -> dict[str, Any]:
    """The silhouette and hull measurements of one capture (see the module)."""
    from torchmocap.body.model import mesh_volume
    from torchmocap.hull import hull_stats
    from torchmocap.synthetic.synth import clothed, read_ground_truth

    capture = pipe.open_capture(folder)
    indices = pipe.frame_indices(capture)
    info = json.loads((folder / "subject.json").read_text())
    subject = spec_subject(spec, repo)
    body = clothed(subject, float(info.get("clothing_m", 0.0)))
    npz = np.load(folder / "truth" / "segment_poses.npz")
    poses = torch.from_numpy(npz["poses"]).double()
    joints, _ = read_ground_truth(folder / "ground_truth.csv")
    verts = body.pose_lbs(poses[indices])  # (T, V, 3) the rendered mesh
    faces = body.faces
    labels = body.labels
    seg_centroids = torch.stack([verts[:, labels == s].mean(1) for s in range(names.NUM_SEGMENTS)], 1)
    mesh_top = verts[..., 2].amax(-1)
    posed_volume = mesh_volume(verts, faces).abs()
    root = torch.from_numpy(npz["root_translation"]).double()[indices]
    # the reference: which joints and segment centroids lie inside the posed mesh at all (a
    # subject's own chain moves a thin wrist's or ankle's centre out of the skin), which a hull
    # that contains the body must hold
    J = joints.shape[1]
    probe = torch.cat([joints[indices], seg_centroids], 1).float()
    in_mesh = torch.stack([winding_number(probe[t], verts[t].float(), faces) > 0.5
                           for t in range(len(indices))]).numpy()
    j_mesh, s_mesh = in_mesh[:, :J], in_mesh[:, J:]

    # the rendered subject is inside every image (the rig sees the whole walk)
    rig = capture.rig.to(dtype=torch.float64)
    sub = verts[:, ::7]
    uv, z = rig.project(sub)
    out_of_view = 1.0 - rig.in_view(uv, z).double().mean(-1)  # (T, C)

    ious, missed, extra, j_in, s_in, tops, vols, grid_out, cut_frames, boxes = [], [], [], [], [], [], [], [], {}, []
    j_near = []
    pos = {int(f): k for k, f in enumerate(indices)}
    for idx, masks, carved, cut in carved_batches(pipe, capture, indices):
        k = [pos[int(i)] for i in idx]
        ms = mask_scores(masks.cpu().numpy().astype(bool), read_truth_masks(folder, capture.cameras, idx))
        ious.append(ms["iou"]); missed.append(ms["missed"]); extra.append(ms["extra"])
        j_in.append(points_in_hull(joints[idx], carved).cpu())
        j_near.append(points_in_hull(joints[idx], carved, tolerance_voxels=1).cpu())
        s_in.append(points_in_hull(seg_centroids[k], carved).cpu())
        st = hull_stats(carved, dtype=torch.float64)
        tops.append(st.top.cpu()); vols.append(st.volume.cpu())
        lo = torch.tensor(carved.bounds_min, dtype=torch.float64)
        hi = torch.tensor(carved.bounds_max, dtype=torch.float64)
        v = verts[k]  # outside by more than CUT_TOLERANCE_M (a grounded sole is at z = -1e-16)
        grid_out.append(((v < lo - CUT_TOLERANCE_M) | (v > hi + CUT_TOLERANCE_M)).any(-1).double().mean(-1))
        cut_frames.update({int(f): list(faces_) for f, faces_ in cut.items()})
        boxes.append([list(map(float, carved.bounds_min)), list(map(float, carved.bounds_max))])
    iou, missed, extra = np.concatenate(ious), np.concatenate(missed), np.concatenate(extra)
    j_in, s_in = torch.cat(j_in).numpy(), torch.cat(s_in).numpy()
    j_near = torch.cat(j_near).numpy()
    top, vol, grid_out = torch.cat(tops).numpy(), torch.cat(vols).numpy(), torch.cat(grid_out).numpy()
    mesh_top, posed_volume = mesh_top.numpy(), posed_volume.numpy()
    cams = list(capture.cameras)
    b, c = np.unravel_index(int(np.argmin(iou)), iou.shape)
    jf, sf = j_in.mean(1), s_in.mean(1)
    jfm = (j_in & j_mesh).sum(1) / np.maximum(j_mesh.sum(1), 1)
    jfn = (j_near & j_mesh).sum(1) / np.maximum(j_mesh.sum(1), 1)
    sfm = (s_in & s_mesh).sum(1) / np.maximum(s_mesh.sum(1), 1)
    dtop = top - mesh_top
    dvol = (vol - posed_volume) / posed_volume
    return {
        "frames_measured": int(len(indices)),
        "walk_distance_m": float(root[-1, 0] - root[0, 0]),
        "path_extent_m": [float(x) for x in (root.amax(0) - root.amin(0))],
        "out_of_view_max": float(out_of_view.max()),
        "mask_iou_mean": float(iou.mean()),
        "mask_iou_min": float(iou.min()),
        "mask_iou_min_at": {"camera": cams[c], "frame": int(indices[b])},
        "mask_iou_per_camera": {cam: float(iou[:, i].mean()) for i, cam in enumerate(cams)},
        "mask_iou_per_frame": [float(x) for x in iou.mean(1)],
        "mask_missed_pct": float(100 * missed.mean()),
        "mask_missed_pct_max": float(100 * missed.max()),
        "mask_extra_pct": float(100 * extra.mean()),
        "mask_extra_pct_max": float(100 * extra.max()),
        "joints_inside_mean": float(jf.mean()),
        "joints_inside_min": float(jf.min()),
        "joints_inside_min_frame": int(indices[int(np.argmin(jf))]),
        "joints_inside_per_frame": [float(x) for x in jf],
        "joints_lost_frames": {j: int((~j_in[:, i]).sum()) for i, j in enumerate(names.JOINTS) if (~j_in[:, i]).any()},
        "joints_in_mesh_mean": float(j_mesh.mean()),
        "joints_outside_mesh_frames": {j: int((~j_mesh[:, i]).sum()) for i, j in enumerate(names.JOINTS)
                                       if (~j_mesh[:, i]).any()},
        "joints_within_voxel_of_in_mesh_mean": float(jfn.mean()),
        "joints_within_voxel_of_in_mesh_min": float(jfn.min()),
        "joints_inside_of_in_mesh_mean": float(jfm.mean()),
        "joints_inside_of_in_mesh_min": float(jfm.min()),
        "joints_in_mesh_lost_frames": {j: int((j_mesh[:, i] & ~j_in[:, i]).sum()) for i, j in enumerate(names.JOINTS)
                                       if (j_mesh[:, i] & ~j_in[:, i]).any()},
        "segments_inside_mean": float(sf.mean()),
        "segments_inside_min": float(sf.min()),
        "segments_inside_of_in_mesh_mean": float(sfm.mean()),
        "segments_inside_of_in_mesh_min": float(sfm.min()),
        "segments_lost_frames": {s: int((s_mesh[:, i] & ~s_in[:, i]).sum()) for i, s in enumerate(names.SEGMENTS)
                                 if (s_mesh[:, i] & ~s_in[:, i]).any()},
        "torso_lost_frames": int((~s_in[:, [names.SEGMENT_INDEX["trunk"], names.SEGMENT_INDEX["pelvis"]]]).any(1).sum()),
        "hull_stature_error_cm_mean": float(100 * dtop.mean()),
        "hull_stature_error_cm_max_abs": float(100 * np.abs(dtop).max()),
        "hull_stature_error_pct_mean": float(100 * (dtop / mesh_top).mean()),
        "mesh_top_m_mean": float(mesh_top.mean()),
        "hull_volume_error_pct_mean": float(100 * dvol.mean()),
        "hull_volume_error_pct_min": float(100 * dvol.min()),
        "hull_volume_error_pct_max": float(100 * dvol.max()),
        "hull_volume_l_mean": float(1000 * vol.mean()),
        "posed_volume_l_mean": float(1000 * posed_volume.mean()),
        "rest_volume_l": float(1000 * float(subject.volume)),
        "volume_reference": "posed mesh (mesh_volume of the skinned, rendered mesh, per frame)",
        "volume_cut_frames": int((grid_out > 0).sum()),
        "volume_cut_frame_list": [int(indices[i]) for i in np.nonzero(grid_out > 0)[0]],
        "volume_cut_vertex_frac_max": float(grid_out.max()),
        "pipeline_cut_frames": sorted(cut_frames),
        "grid_boxes": boxes,
        "empty_hull_frames": int((vol <= 0).sum()),
    }


def run_e2e(spec: Spec, folder: Path, out: Path, repo, cfg, suffix: str = "") -> dict[str, Any]:
    """``Pipeline.run`` with the truth, on the repository without the subject's model, into
    ``out/runs/<capture><suffix>``."""
    from benchmark_accuracy import repository_without

    from torchmocap.pipeline import Pipeline

    sub, kept = repository_without(repo, [spec.subject])
    t0 = time.perf_counter()
    res = Pipeline(cfg, repository=sub, progress=False).run(folder, out / "runs" / (spec.name + suffix),
                                                            overwrite=True, truth=folder / "ground_truth.csv")
    ev = res.report["evaluation"]
    flags = res.report.get("frame_flags", [])
    return {
        "e2e_status": "ok",
        "mean_joint_error_mm": ev["mean_joint_error_mm"],
        "frames_evaluated": ev["frames_evaluated"],
        "frames_tracked": int(np.asarray(res.valid).sum()),
        "selected_model": int(kept[int(res.report["model"]["selected"])]),
        "flagged_frames": len({f.get("frame") for f in flags}),
        "flag_reasons": sorted({str(f.get("reason")) for f in flags}),
        "e2e_s": time.perf_counter() - t0,
    }


def _changed(noise) -> dict[str, Any]:
    """The NoiseOptions fields that differ from their defaults."""
    default = dataclasses.asdict(type(noise)())
    return {k: v for k, v in dataclasses.asdict(noise).items() if v != default[k]}


#: The measurements kept for the exact-mask reference (``--reference``).
REFERENCE_KEYS = ("mask_iou_mean", "joints_inside_of_in_mesh_mean", "joints_inside_of_in_mesh_min",
                  "joints_inside_mean", "torso_lost_frames", "hull_stature_error_cm_mean",
                  "hull_volume_error_pct_mean", "hull_volume_error_pct_min", "hull_volume_error_pct_max",
                  "volume_cut_frames", "volume_cut_frame_list", "pipeline_cut_frames")


def run_spec(spec: Spec, out: Path, repo, config=None, overrides: Sequence[str] = (), method: str = "plate",
             run: bool = True, reuse: bool = True, reference: bool = False,
             digest: Optional[str] = None) -> dict[str, Any]:
    """Synthesise, cut, carve, measure and (optionally) track one capture; a JSON-able record.

    ``reference`` also measures (and, with ``run``, tracks) the same capture with the exact masks
    as silhouettes (``silhouettes.method=masks``), into ``rec["exact"]``: what the hull and the
    tracker give when the cut is perfect, so the difference is the cut's doing."""
    from torchmocap.config import load_config
    from torchmocap.pipeline import Pipeline

    m = repo.model(spec.subject)
    rec: dict[str, Any] = {
        "capture": spec.name, "split": spec.split, "look": spec.look, "subject": spec.subject,
        "subject_sex": m.sex, "subject_stature_m": float(m.stature), "subject_volume_m3": float(m.volume),
        "motion": spec.motion, "cameras": spec.cameras, "camera_height_m": spec.height,
        "rig": {"height": spec.height, **RIGS[spec.rig_kind]}, "frames": spec.frames, "size": list(spec.size),
        "seed": spec.seed, "appearance": spec.appearance().to_dict(),
        "noise": _changed(spec.noise()),
        "silhouette_method": method, "status": "failed",
    }
    rec["source_digest"] = digest or source_digest()
    t_all = time.perf_counter()
    try:
        folder, t_synth = make_capture(spec, out, repo, reuse=reuse, need_masks=(method == "masks" or reference))
        info = json.loads((folder / "subject.json").read_text())
        rec["fps"] = info["fps"]
        rec["appearance_resolved"] = {k: info["appearance"].get(k) for k in ("top_rgb", "bottom_rgb",
                                                                            "wall_mean_rgb", "floor_mean_rgb")}
        ov = [f"silhouettes.method={method}", *BASE_OVERRIDES, *overrides]
        cfg = load_config(config, ov)
        rec["config"] = str(config) if config else "defaults"
        rec["overrides"] = ov
        t0 = time.perf_counter()
        rec.update(measure(spec, folder, Pipeline(cfg, progress=False), repo))
        rec["runtime_s"] = {"synthesis": t_synth, "measure": time.perf_counter() - t0}
        rec["status"] = "ok"
        if run:
            try:
                rec.update(run_e2e(spec, folder, out, repo, cfg))
                rec["runtime_s"]["pipeline"] = rec.pop("e2e_s")
            except Exception as e:  # the run may refuse bad masks: that is a result too
                rec["e2e_status"] = "failed"
                rec["e2e_error"] = f"{type(e).__name__}: {e}"
        if reference:
            t0 = time.perf_counter()
            cfg_x = load_config(config, ["silhouettes.method=masks", *BASE_OVERRIDES, *overrides])
            mx = measure(spec, folder, Pipeline(cfg_x, progress=False), repo)
            rec["exact"] = {k: mx[k] for k in REFERENCE_KEYS}
            if run:
                try:
                    ex = run_e2e(spec, folder, out, repo, cfg_x, suffix="_exact")
                    rec["exact"].update({k: ex[k] for k in ("mean_joint_error_mm", "frames_tracked",
                                                            "flagged_frames")}, e2e_status="ok")
                except Exception as e:
                    rec["exact"].update(e2e_status="failed", e2e_error=f"{type(e).__name__}: {e}")
            rec["runtime_s"]["reference"] = time.perf_counter() - t0
    except Exception as e:  # one failed capture must not end the benchmark; the record says why
        rec["error"] = f"{type(e).__name__}: {e}"
        rec["traceback"] = traceback.format_exc(limit=8)
    rec.setdefault("runtime_s", {})["capture"] = time.perf_counter() - t_all
    return rec


# --------------------------------------------------------------------------- reporting
from benchmark_accuracy import _write_json  # noqa: E402  (the same atomic, NaN-free JSON writer)


def _source_state() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return f"{head}{' + uncommitted changes' if dirty else ''}" if head else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def source_digest() -> str:
    """sha1 (12 hex digits) of the package's Python sources as they are now: other people edit the
    tree while a benchmark runs, so a record names the code it measured."""
    import hashlib

    h = hashlib.sha1()
    for p in sorted((ROOT / "torchmocap").rglob("*.py")):
        h.update(str(p.relative_to(ROOT)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def _num(v, fmt="{:.1f}") -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _lost(d: dict, n: int = 3) -> str:
    if not d:
        return "–"
    items = sorted(d.items(), key=lambda kv: -kv[1])[:n]
    return ", ".join(f"{k} {v}" for k, v in items) + (" …" if len(d) > n else "")


def _frames(fr: Sequence[int], n: int = 6) -> str:
    if not fr:
        return "–"
    return ", ".join(map(str, fr[:n])) + (" …" if len(fr) > n else "")


def markdown(records: Sequence[dict]) -> str:
    """The Markdown report: a table per split, then what was lost where."""
    first = next((r for r in records if r["status"] == "ok"), records[0] if records else {})
    L = ["# Silhouette benchmark (synthetic)", "",
         "Cut masks (`silhouettes.method=" + str(first.get("silhouette_method", "plate")) + "`) and the carved "
         "visual hull against the truth of synthetic captures that stress them. See the docstring of "
         "`scripts/benchmark_silhouettes.py` for the split and the protocol.", "",
         f"- frames per capture: {first.get('frames', '–')}, image size "
         f"{'x'.join(map(str, first.get('size', []))) or '–'}; walk {WALK_DISTANCE_M} m at fps = frames / span",
         f"- config: {first.get('config', '–')} + `{' '.join(first.get('overrides', []))}`",
         f"- source: {_source_state()}; package sources sha1 "
         f"{', '.join(sorted({str(r.get('source_digest')) for r in records}))} (of the files when the run started)",
         "- IoU: cut vs exact masks, mean and minimum over cameras x frames; missed / extra: pixels as % of "
         "the true mask (mean over cameras x frames)",
         "- joints in hull: fraction of the true joint centres inside the carved hull among those inside the "
         "posed mesh (a subject's own chain moves some wrist or ankle centres out of the skin), mean and "
         "minimum over frames; (all): the fraction of all 14; torso lost: frames whose trunk or pelvis "
         "centroid is outside the hull",
         "- stature error: hull top minus posed mesh top (cm, mean and max |.|); volume error: hull vs posed "
         "mesh volume (%, mean and range over frames)",
         "- cut: frames with posed-mesh vertices outside the batch's carving volume (ours) / frames the "
         "pipeline reports cut", ""]
    for split in dict.fromkeys(r["split"] for r in records):
        rs = [r for r in records if r["split"] == split]
        L += [f"## {split}", "",
              "| capture | subject | motion | cams @ height | IoU mean / min | missed / extra % | "
              "joints in hull mean / min (all) | torso lost | stature err cm | volume err % | cut | "
              "joint error mm | tracked |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rs:
            subj = f"{r['subject']} ({r.get('subject_sex', '?')[:1]}, {_num(r.get('subject_stature_m'), '{:.2f}')} m)"
            head = f"| {r['look']} | {subj} | {r['motion']} | {r['cameras']} @ {r['camera_height_m']} m |"
            if r["status"] != "ok":
                L.append(f"{head} failed: {r.get('error', '?')[:100].replace('|', '/')} | | | | | | | | |")
                continue
            if r.get("e2e_status") == "ok":
                e2e = (_num(r["mean_joint_error_mm"]), f"{r['frames_tracked']}/{r['frames']}")
            elif r.get("e2e_status") == "failed":
                e2e = ("failed: " + r.get("e2e_error", "?")[:60].replace("|", "/"), "–")
            else:
                e2e = ("not run", "–")
            L.append(
                f"{head} {_num(r['mask_iou_mean'], '{:.3f}')} / {_num(r['mask_iou_min'], '{:.3f}')} | "
                f"{_num(r['mask_missed_pct'], '{:.2f}')} / {_num(r['mask_extra_pct'], '{:.2f}')} | "
                f"{_num(r['joints_inside_of_in_mesh_mean'], '{:.3f}')} / "
                f"{_num(r['joints_inside_of_in_mesh_min'], '{:.2f}')} ({_num(r['joints_inside_mean'], '{:.3f}')}) | "
                f"{r['torso_lost_frames']} | "
                f"{_num(r['hull_stature_error_cm_mean'])} ({_num(r['hull_stature_error_cm_max_abs'])}) | "
                f"{_num(r['hull_volume_error_pct_mean'], '{:+.0f}')} ({_num(r['hull_volume_error_pct_min'], '{:+.0f}')}"
                f"..{_num(r['hull_volume_error_pct_max'], '{:+.0f}')}) | "
                f"{r['volume_cut_frames']} / {len(r['pipeline_cut_frames'])} | {e2e[0]} | {e2e[1]} |")
        ref = [r for r in rs if r["status"] == "ok" and r.get("exact")]
        if ref:
            L += ["", f"### {split}: the same captures with the exact masks as silhouettes (reference)", "",
                  "What the hull and the tracker give when the cut is perfect (`silhouettes.method=masks` on the "
                  "exact masks): the visual hull's own excess volume, the cuts of the carving volume, and the "
                  "tracker's error at this frame rate; the columns after it are the cut masks' difference.", "",
                  "| capture | joints in hull mean / min | volume err % | cut | joint error mm | "
                  "joints in hull: cut - exact | joint error: cut - exact mm |", "|---|---|---|---|---|---|---|"]
            for r in ref:
                x = r["exact"]
                e_x = x.get("mean_joint_error_mm") if x.get("e2e_status") == "ok" else None
                e_c = r.get("mean_joint_error_mm") if r.get("e2e_status") == "ok" else None
                L.append(f"| {r['look']} ({r['cameras']} @ {r['camera_height_m']} m) | "
                         f"{_num(x['joints_inside_of_in_mesh_mean'], '{:.3f}')} / "
                         f"{_num(x['joints_inside_of_in_mesh_min'], '{:.2f}')} | "
                         f"{_num(x['hull_volume_error_pct_mean'], '{:+.0f}')} | {x['volume_cut_frames']} / "
                         f"{len(x['pipeline_cut_frames'])} | {_num(e_x)} | "
                         f"{_num(r['joints_inside_of_in_mesh_mean'] - x['joints_inside_of_in_mesh_mean'], '{:+.3f}')} | "
                         f"{_num(None if e_x is None or e_c is None else e_c - e_x, '{:+.1f}')} |")
        L += ["", f"### {split}: where", "",
              "| capture | worst mask (camera, frame) | walk m | out of view | joints lost (frames) | "
              "segments lost (frames) | joints outside the mesh (frames) | cut frames (max % of vertices) | "
              "fps | time s |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for r in rs:
            if r["status"] != "ok":
                continue
            at = r["mask_iou_min_at"]
            L.append(f"| {r['capture']} | {at['camera']}, {at['frame']} | {_num(r['walk_distance_m'], '{:.2f}')} | "
                     f"{_num(r['out_of_view_max'], '{:.3f}')} | {_lost(r['joints_in_mesh_lost_frames'])} | "
                     f"{_lost(r['segments_lost_frames'])} | {_lost(r['joints_outside_mesh_frames'])} | "
                     f"{_frames(r['volume_cut_frame_list'])} ({_num(100 * r['volume_cut_vertex_frac_max'], '{:.1f}')}) | "
                     f"{_num(r.get('fps'), '{:.1f}')} | "
                     f"{_num(r['runtime_s'].get('capture'), '{:.0f}')} |")
        L.append("")
    return "\n".join(L) + "\n"


# --------------------------------------------------------------------------- command line
def run_benchmark(specs: Sequence[Spec], out: str | Path, config=None, overrides: Sequence[str] = (),
                  method: str = "plate", run: bool = True, reuse: bool = True, repository=None,
                  reference: bool = False) -> list[dict]:
    """Run every capture; write ``out/silhouettes.json`` after each and ``out/silhouettes.md`` at the end."""
    from torchmocap.body import load_repository
    from torchmocap.utils import torch_threads

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    digest = source_digest()  # the code this process loads (its modules are imported in the first capture)
    repo = repository if repository is not None else load_repository()
    records: list[dict] = []
    with torch_threads(1):  # thread oversubscription makes rendering far slower on small hosts
        for i, spec in enumerate(specs):
            print(f"[{i + 1}/{len(specs)}] {spec.name} ...", file=sys.stderr, flush=True)
            rec = run_spec(spec, out, repo, config, overrides, method, run, reuse, reference, digest)
            records.append(rec)
            _write_json(out / "silhouettes.json", records)
            if rec["status"] == "ok":
                e2e = (f"{rec['mean_joint_error_mm']:.1f} mm" if rec.get("e2e_status") == "ok"
                       else rec.get("e2e_error", "not run"))
                print(f"    IoU {rec['mask_iou_mean']:.3f} (min {rec['mask_iou_min']:.3f}), joints in hull "
                      f"{rec['joints_inside_of_in_mesh_mean']:.3f} (min {rec['joints_inside_of_in_mesh_min']:.2f}; "
                      f"all {rec['joints_inside_mean']:.3f}), stature "
                      f"{rec['hull_stature_error_cm_mean']:+.1f} cm, volume {rec['hull_volume_error_pct_mean']:+.0f} %, "
                      f"cut {rec['volume_cut_frames']}, e2e {e2e}, {rec['runtime_s']['capture']:.0f} s",
                      file=sys.stderr, flush=True)
                if rec.get("exact"):
                    x = rec["exact"]
                    print(f"    exact masks: joints in hull {x['joints_inside_of_in_mesh_mean']:.3f}, volume "
                          f"{x['hull_volume_error_pct_mean']:+.0f} %, cut {x['volume_cut_frames']}, e2e "
                          f"{x.get('mean_joint_error_mm', float('nan')):.1f} mm", file=sys.stderr, flush=True)
            else:
                print(f"    FAILED {rec['error']}", file=sys.stderr, flush=True)
    (out / "silhouettes.md").write_text(markdown(records))
    return records


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT like 480x360, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"width and height must be positive, got {text!r}")
    return w, h


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help=f"smoke test: one tiny capture ({QUICK_FRAMES} frames, {QUICK_SIZE[0]}x{QUICK_SIZE[1]})")
    ap.add_argument("--split", default="tuning", choices=("tuning", "heldout", "all"),
                    help="part of the list (default tuning; run heldout only once nothing is tuned any more)")
    ap.add_argument("--frames", type=int, default=None, help=f"frames per capture (default {DEFAULT_FRAMES})")
    ap.add_argument("--size", type=_size, default=None,
                    help=f"image size WxH (default {DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]})")
    ap.add_argument("--out", default="runs/silhouettes", help="output folder (default runs/silhouettes)")
    ap.add_argument("--no-run", action="store_true", help="skip the end-to-end Pipeline.run")
    ap.add_argument("--method", default="plate", choices=("plate", "masks"),
                    help="silhouettes: plate = background subtraction (default); masks = the exact masks "
                         "(a check: IoU 1)")
    ap.add_argument("--reference", action="store_true",
                    help="also measure and track each capture with its exact masks as silhouettes")
    ap.add_argument("--config", default=None, help="pipeline YAML (default: the built-in defaults)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="pipeline override (repeatable)")
    ap.add_argument("--only", nargs="+", default=None, metavar="LOOK", help="only these looks of the split")
    ap.add_argument("--resynth", action="store_true", help="re-render captures even when a matching one exists")
    ap.add_argument("--dry-run", action="store_true", help="list the captures and exit")
    args = ap.parse_args(argv)
    if args.frames is not None and args.frames < 2:
        ap.error(f"--frames: expected at least 2, got {args.frames}")
    if args.quick:
        specs = [dataclasses.replace(s, frames=args.frames or s.frames, size=args.size or s.size)
                 for s in quick_specs()]
    else:
        specs = split_specs(args.split, args.frames or DEFAULT_FRAMES, args.size or DEFAULT_SIZE)
    if args.only:
        specs = [s for s in specs if s.look in args.only]
        if not specs:
            ap.error(f"--only {args.only}: no capture of the split has these looks")
    if args.dry_run:
        for s in specs:
            print(s.name)
        return 0
    print(f"silhouette benchmark: {len(specs)} captures -> {args.out}", file=sys.stderr)
    t0 = time.perf_counter()
    records = run_benchmark(specs, args.out, args.config, args.overrides, args.method, run=not args.no_run,
                            reuse=not args.resynth, reference=args.reference)
    print(f"wrote {Path(args.out) / 'silhouettes.md'} and silhouettes.json in {time.perf_counter() - t0:.0f} s")
    return 0 if all(r["status"] == "ok" for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
