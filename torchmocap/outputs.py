"""The run folder: every file a run writes, its overlays and its Markdown report.

Layout (see ``docs/run_folder.md``)::

    joint_centers.csv   long format frame,time,joint,x,y,z,flags (metres); gaps left empty;
                        flags: the frame's quality flags (check or check:camera, ;-separated)
    joint_centers.trc   OpenSim markers (Y up, metres)
    angles.csv          frame,time,joint,flexion,adduction,rotation (degrees)
    angles.mot          OpenSim motion file of the same angles (our names: left_knee_flexion ...)
    opensim_coordinates.mot  the angles as an OpenSim model's coordinates (hip_flexion_r, knee_angle_r ...)
    segments.c3d        6-DOF segment frames as Plug-in Gait <SEG>O/A/L/P points, joint centres, angles
    body.glb            the tracked body as an animated, skinned glTF binary
    gait.csv            one row per stride (a walk only): events, stride and step length, stance %, speed
    segment_poses.npz   poses (T, 15, 4, 4), soft_poses, rest_joints (15, 3), valid (T,), times (T,), names
    report.json         per-frame residuals, joint mismatches, IoU per camera, warnings, timings
    report.md           the report with PNG plots (plots/)
    overlays/           the tracked model over camera frames
    config.yaml         the resolved configuration (reproduces the run)
    subject.npz         the tracked body: shape coefficients, scale, rest joints (``--subject``)
    calibration_refined.toml  the turned cameras, when ``calibration.refine`` is on
    run_complete.json   written last: the run is whole (``torchmocap run --resume``)
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import names
from .config import save_config
from .errors import TorchmocapError
from .report import (markdown_table, plot_gait_cycles, plot_joint_panels, plot_knee_angles, plot_lower_limb_angles,
                     plot_pelvis_trunk_angles, plot_series, write_json)

#: Written last, once every other file of the run folder is in place (:func:`write_run_complete`):
#: ``torchmocap run --resume`` skips a capture whose run folder has it and redoes one that does not.
RUN_COMPLETE = "run_complete.json"

RUN_MARKERS = ("report.json", "joint_centers.csv", "segment_poses.npz", "config.yaml", RUN_COMPLETE)

#: Overlay colours, RGB (the overlay is drawn on the RGB frame): the subject's left side red, right
#: side green, midline (pelvis, trunk, neck, head) orange; the posed model's silhouette is blended
#: towards light blue (azure) with a cyan outline.
LEFT_RGB = (230, 60, 60)
RIGHT_RGB = (60, 200, 60)
CENTRE_RGB = (255, 150, 30)
MODEL_TINT_RGB = (0, 200, 255)
MODEL_EDGE_RGB = (0, 255, 255)


def prepare_run_folder(out: str | Path, overwrite: bool) -> Path:
    """Create ``out``; refuse a folder that already holds a run unless ``overwrite``.

    ``overwrite`` empties the old run folder first, ``evaluation/`` and ``compare/`` included, so
    nothing of the old run is left beside the new one. A capture folder inside it (a sub-folder
    holding ``images/`` or ``videos/``, as the demo's ``capture/``) is kept; a run folder that is
    itself a capture folder is refused.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise TorchmocapError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any((out / m).exists() for m in RUN_MARKERS):
        if not overwrite:
            raise TorchmocapError(f"{out} already holds a run; choose another --out or pass --overwrite")
        if (out / "images").is_dir() or (out / "videos").is_dir():
            raise TorchmocapError(f"--out {out} is a capture folder too; --overwrite would delete the capture, "
                                  "choose another --out")
        for entry in out.iterdir():
            if entry.is_symlink() or not entry.is_dir():
                entry.unlink()
            elif not any(p.name in ("images", "videos") and p.is_dir() for p in entry.rglob("*")):
                shutil.rmtree(entry)
    out.mkdir(parents=True, exist_ok=True)
    return out


def run_record(result, seconds: float) -> dict[str, Any]:
    """What a finished run's :data:`RUN_COMPLETE` marker and ``summary.csv`` row say about it:
    the capture, frames processed and flagged, the mean silhouette IoU over cameras, and seconds."""
    rep = result.report
    ious = [v for v in rep["silhouette_iou_mean"].values() if v is not None and v == v]
    flagged = {int(f["frame"]) for f in rep.get("frame_flags", [])}
    return {"capture": str(rep["capture"]), "frames": int(len(result.valid)), "flagged_frames": len(flagged),
            "mean_iou": float(np.mean(ious)) if ious else None, "seconds": round(float(seconds), 3)}


def write_run_complete(out: str | Path, record: dict[str, Any]) -> None:
    """Write ``out``/:data:`RUN_COMPLETE` (atomically: a temporary file renamed into place)."""
    import datetime
    import os

    from . import __version__

    out = Path(out)
    rec = {**record, "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "torchmocap": __version__}
    tmp = out / (RUN_COMPLETE + ".tmp")
    tmp.write_text(json.dumps(rec, indent=1) + "\n")
    os.replace(tmp, out / RUN_COMPLETE)


def read_run_complete(out: str | Path) -> dict[str, Any] | None:
    """The :data:`RUN_COMPLETE` record of run folder ``out``; None when the run is not complete."""
    p = Path(out) / RUN_COMPLETE
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _side_color(name: str) -> tuple[int, int, int]:
    if name.startswith("left"):
        return LEFT_RGB
    if name.startswith("right"):
        return RIGHT_RGB
    return CENTRE_RGB


def draw_overlay(frame_rgb: np.ndarray, model_mask: np.ndarray, joints_px: np.ndarray,
                 joints_in_view: np.ndarray) -> np.ndarray:
    """Blend the model's silhouette over a frame and draw its skeleton.

    Args:
        frame_rgb: (H, W, 3) uint8.
        model_mask: (H, W) bool, the posed model's silhouette.
        joints_px: (J, 2) joint-centre pixels.
        joints_in_view: (J,) bool.

    Returns:
        (H, W, 3) uint8 RGB. The model's silhouette is tinted light blue with a cyan outline; the
        skeleton's left side is red, the right green, the midline orange (:data:`LEFT_RGB`,
        :data:`RIGHT_RGB`, :data:`CENTRE_RGB`, :data:`MODEL_TINT_RGB`, :data:`MODEL_EDGE_RGB`).
    """
    import cv2

    tint = np.array(frame_rgb, dtype=np.uint8, copy=True)  # drawn in RGB: the colours are RGB
    tint[model_mask] = (0.45 * tint[model_mask] + 0.55 * np.array(MODEL_TINT_RGB)).astype(np.uint8)
    edge = model_mask ^ cv2.erode(model_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    tint[edge] = MODEL_EDGE_RGB
    H, W = tint.shape[:2]
    th = max(2, int(round(max(H, W) / 300)))
    # bones: joint -> parent joint along the tree
    for s in range(1, names.NUM_SEGMENTS):
        j = names.SEGMENT_JOINT[s]
        p = names.SEGMENT_PARENT[s]
        pj = names.SEGMENT_JOINT[p]
        if pj < 0 or not (joints_in_view[j] and joints_in_view[pj]):
            continue
        a = tuple(int(round(v)) for v in joints_px[j])
        b = tuple(int(round(v)) for v in joints_px[pj])
        cv2.line(tint, a, b, _side_color(names.SEGMENTS[s]), th, cv2.LINE_AA)
    for j, n in enumerate(names.JOINTS):
        if joints_in_view[j]:
            cv2.circle(tint, tuple(int(round(v)) for v in joints_px[j]), th + 2, _side_color(n), -1, cv2.LINE_AA)
    return tint


def write_overlays(out: Path, result, capture, model, pipeline, frames: list[int] | None = None,
                   video: bool = False) -> list[Path]:
    """Overlay PNGs (one per overlay frame, all cameras tiled) and optionally an overlay video."""
    import cv2

    from .render import camera_silhouette

    cfg = pipeline.config.output
    valid_idx = np.nonzero(result.valid)[0]
    if not len(valid_idx):
        return []
    if frames is None:
        n = min(cfg.overlay_frames, len(valid_idx))
        frames = [int(valid_idx[i]) for i in np.linspace(0, len(valid_idx) - 1, n).round().astype(int)]
    odir = out / "overlays"
    odir.mkdir(exist_ok=True)
    rig = capture.rig.to("cpu", torch.float64)
    faces = model.faces.cpu()
    written: list[Path] = []
    cap_frames = result.report["frames"]

    def tile(f: int, max_side: int | None = None) -> np.ndarray:
        img = capture.read_frames([cap_frames[f]])[0]  # (C, 3, H, W)
        verts = pipeline.posed_mesh(model, torch.as_tensor(result.poses[f], dtype=model.vertices.dtype,
                                                           device=model.vertices.device)).cpu().double()
        r = rig
        if max_side is not None and int(rig.sizes.max()) > max_side:
            r = rig.with_sizes(torch.div(rig.sizes * max_side, rig.sizes.max(), rounding_mode="floor"))
        jpx, jz = r.project(torch.as_tensor(result.joint_centers[f]))
        inview = r.in_view(jpx, jz).numpy()
        tiles = []
        for c in range(len(r)):
            w, h = int(r.sizes[c, 0]), int(r.sizes[c, 1])
            mask = camera_silhouette(verts, faces, r.select([c])).numpy()
            W0, H0 = int(rig.sizes[c, 0]), int(rig.sizes[c, 1])
            rgb = img[c].permute(1, 2, 0).numpy()[:H0, :W0]
            if (w, h) != (W0, H0):
                rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            t = draw_overlay(np.ascontiguousarray(rgb), mask, jpx[c].numpy(), inview[c])
            cv2.putText(t, capture.cameras[c], (10, 30), cv2.FONT_HERSHEY_SIMPLEX, max(0.6, h / 800),
                        (255, 255, 255), 2, cv2.LINE_AA)
            tiles.append(t)
        th = min(t.shape[0] for t in tiles)
        tiles = [cv2.resize(t, (int(t.shape[1] * th / t.shape[0]), th)) for t in tiles]
        mosaic = np.concatenate(tiles, axis=1)
        scale = min(1.0, 2400 / mosaic.shape[1])
        if scale < 1:
            mosaic = cv2.resize(mosaic, (int(mosaic.shape[1] * scale), int(mosaic.shape[0] * scale)),
                                interpolation=cv2.INTER_AREA)
        return mosaic

    for f in frames:
        p = odir / f"overlay_{cap_frames[f]:06d}.png"
        cv2.imwrite(str(p), cv2.cvtColor(tile(f), cv2.COLOR_RGB2BGR))
        written.append(p)
    if video:
        p = odir / "overlay.mp4"
        writer = None
        for f in valid_idx:
            m = tile(int(f), max_side=cfg.overlay_video_max_side)
            if writer is None:
                writer = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"mp4v"), float(capture.fps),
                                         (m.shape[1], m.shape[0]))
            writer.write(cv2.cvtColor(m, cv2.COLOR_RGB2BGR))
        if writer is not None:
            writer.release()
            written.append(p)
    return written


def frame_flag_column(report) -> list[str]:
    """Per run frame, its ``frame_flags`` as ``check`` or ``check:camera`` (sorted, ``;``-separated;
    empty when none): the ``flags`` column of ``joint_centers.csv``."""
    pos = {int(f): t for t, f in enumerate(report.get("frames", []))}
    per: list[set] = [set() for _ in pos]
    for r in report.get("frame_flags", []):
        t = pos.get(int(r["frame"]))
        if t is not None:
            per[t].add(r["check"] + (f":{r['camera']}" if r.get("camera") else ""))
    return [";".join(sorted(x)) for x in per]


def _start_line(st) -> str:
    """One line on how the first frame was started (``report.json``'s ``start``)."""
    how = {"fit": "the fit score", "trajectory": "the trajectory (the scores were too close)",
           "start pose": "the start pose's vote (the scores were close)",
           "ambiguous": "nothing: the scores were too close, the window's frames are flagged"}.get(st["decided"], st["decided"])
    kept = " against ".join(st.get("kept", []))
    margin = "" if st.get("margin") is None else f", margin {100 * st['margin']:.0f} %"
    return (f"heading {st['heading_deg']:.0f}° from `{st['chosen']}` ({kept}; {st['window']} frame(s) followed"
            f"{margin}), decided by {how}")


def heading_line(ev) -> str | None:
    """One line from an evaluation's ``heading`` check, or None without one."""
    h = ev.get("heading")
    if not h or not h.get("heading_error_deg"):
        return None
    return (f"pelvis heading error max {h['heading_error_deg']['max']:.1f}° (mean {h['heading_error_deg']['mean']:.1f}°), "
            f"{h['flipped_frames']} frame(s) facing away, {h['swapped_frames']} with left and right swapped")


def write_segments_c3d_file(path: Path, result, model, fps: float) -> None:
    """``segments.c3d``: every segment's anatomical frame (``poses @ model.rest_frames``) as
    Plug-in Gait ``<SEG>O/A/L/P`` points, the joint centres and the lower-limb angles; untracked
    frames are gaps."""
    from .io.c3d import write_segments_c3d
    from .kinematics import segment_frames

    poses = torch.as_tensor(np.asarray(result.poses), dtype=torch.float64)
    world = segment_frames(poses, model.rest_frames.detach().cpu().double()).numpy().copy()
    world[~np.asarray(result.valid, dtype=bool)] = np.nan
    frames = {s: world[:, k] for k, s in enumerate(names.SEGMENTS)}
    jc = {j: result.joint_centers[:, k] for k, j in enumerate(names.JOINTS)}
    write_segments_c3d(path, fps, frames, joint_centers=jc, angles=result.angles)


def pelvis_trunk(result, model) -> dict[str, Any]:
    """The run's pelvis and trunk angles (:func:`~torchmocap.kinematics.pelvis_trunk_angles`):
    ``pelvis`` and ``trunk`` (T, 3) degrees as lists (None on untracked frames), ``heading_deg``
    and ``signs``."""
    import math

    from .kinematics import pelvis_trunk_angles, segment_frames

    valid = np.asarray(result.valid, dtype=bool)
    P = torch.as_tensor(np.asarray(result.poses), dtype=torch.float64).clone()
    P[torch.as_tensor(~valid)] = float("nan")
    F = segment_frames(P, model.rest_frames.detach().cpu().double())
    pel, tru = F[:, names.SEGMENT_INDEX["pelvis"]], F[:, names.SEGMENT_INDEX["trunk"]]
    x = pel[:, :2, 0]
    ok = torch.isfinite(x).all(-1)
    heading = float(torch.atan2(x[ok, 1].sum(), x[ok, 0].sum())) if bool(ok.any()) else 0.0
    a = pelvis_trunk_angles(pel, tru, heading)

    def rows(v: torch.Tensor) -> list:
        return [None if not bool(torch.isfinite(r).all()) else [float(c) for c in r] for r in v]

    return {"heading_deg": math.degrees(heading), "pelvis": rows(a["pelvis"]), "trunk": rows(a["trunk"]),
            "signs": "Pelvis: tilt + anterior, obliquity + left side up, rotation + facing left; trunk: flexion + "
                     "forwards, lateral bending + to the right, rotation + to the left (Y-X'-Z'' Cardan angles)."}


GAIT_METHOD = ("Zeni et al. 2008 (Gait & Posture 27:710-714): foot strike at the heel's (ankle joint centre's) most "
               "anterior, foot off at the toe's most posterior position relative to the pelvis (mid-hips), along the "
               "pelvis's anterior axis")


def gait_analysis(result, model) -> dict[str, Any]:
    """Gait events, strides and spatio-temporal parameters of a run (:mod:`torchmocap.kinematics`).

    Returns:
        ``method``, ``events`` (side -> ``strike`` / ``off``: capture frames), ``cycles`` (one
        record per stride, :func:`~torchmocap.kinematics.gait_cycles`, frames as capture frames),
        ``summary`` (:func:`~torchmocap.kinematics.gait_summary`) and ``normalised`` (side ->
        joint -> (cycles, 101, 3) degrees over 0-100 % of each stride; not for JSON).
    """
    from .kinematics import gait_cycles, gait_events, gait_points, gait_summary, time_normalise

    valid = np.asarray(result.valid, dtype=bool)
    poses = np.asarray(result.poses, dtype=np.float64).copy()
    poses[~valid] = np.nan
    rest = result.rest_joints if result.rest_joints is not None else model.joints.detach().cpu().numpy()
    rf = model.rest_frames.detach().cpu().double().numpy()
    verts = model.vertices.detach().cpu().double().numpy()
    labels = model.labels.detach().cpu().numpy()
    foot = {}
    for side in ("left", "right"):
        k = names.SEGMENT_INDEX[f"{side}_foot"]
        o, z = rf[k, :3, 3], rf[k, :3, 2]  # origin at the ankle, Z from the toe to the ankle
        foot[side] = float((-(verts[labels == k] - o) @ z).max())
    pts = gait_points(poses, rf, rest, foot)
    t = np.asarray(result.times, dtype=np.float64)
    events = {s: gait_events(pts[f"{s}_heel"], pts[f"{s}_toe"], pts["pelvis"], pts["forward"], t)
              for s in ("left", "right")}
    cycles = gait_cycles(events, t, {s: pts[f"{s}_heel"] for s in ("left", "right")}, pts["forward"])
    frames = np.asarray(result.report["frames"])
    norm: dict[str, dict[str, np.ndarray]] = {}
    for c in cycles:
        for j in (f"{c['side']}_{x}" for x in ("hip", "knee", "ankle")):
            if j in result.angles:
                a = time_normalise(result.angles[j], t, c["start_s"], c["end_s"])
                norm.setdefault(c["side"], {}).setdefault(j, []).append(a)
        for k in ("strike_frame", "next_strike_frame", "off_frame"):
            if c[k] is not None:
                c[k] = int(frames[c[k]])
    return {"method": GAIT_METHOD, "foot_length_m": foot,
            "events": {s: {k: [int(frames[i]) for i in v] for k, v in e.items()} for s, e in events.items()},
            "cycles": cycles, "summary": gait_summary(cycles),
            "normalised": {s: {j: np.stack(v) for j, v in d.items()} for s, d in norm.items()}}


GAIT_COLUMNS = ("side", "cycle", "strike_frame", "off_frame", "next_strike_frame", "start_s", "end_s",
                "stride_time_s", "stride_length_m", "step_length_m", "stance_percent", "speed_m_s")


def write_gait_csv(path: Path, cycles: list[dict[str, Any]]) -> None:
    """``gait.csv``: one row per stride (:data:`GAIT_COLUMNS`), empty cells where a value is missing."""
    import csv

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(GAIT_COLUMNS)
        for c in cycles:
            w.writerow(["" if c[k] is None else (f"{c[k]:.4f}" if isinstance(c[k], float) else c[k])
                        for k in GAIT_COLUMNS])


def write_body_glb(path: Path, result, model, skinning: bool = True) -> None:
    """``body.glb``: the tracked body animated by the run's poses (:func:`torchmocap.io.gltf.write_glb`),
    skinned as the tracker posed it (``track.terms.skinning``; else each vertex rigid with its segment)."""
    from .io.gltf import write_glb

    w = model.skin_weights.detach().cpu().double().numpy()
    if not skinning:
        w = np.zeros_like(w)
        w[np.arange(len(w)), model.labels.detach().cpu().numpy()] = 1.0
    write_glb(path, model.vertices.detach().cpu().numpy(), model.faces.detach().cpu().numpy(), w,
              model.rest_frames[:, :3, 3].detach().cpu().numpy(), np.asarray(result.poses), np.asarray(result.times),
              names.SEGMENTS, valid=result.valid)


def write_run_folder(out: Path, result, config, capture=None, model=None, truth=None, pipeline=None) -> None:
    """Write every file of the run folder (see the module docstring)."""
    from .io.csv import write_angles_csv, write_joint_centers_csv
    from .io.mot import write_mot, write_opensim_mot
    from .io.trc import write_trc

    rep = result.report
    times = result.times
    fps = rep.get("fps", 1.0 / max(np.diff(times).mean(), 1e-9) if len(times) > 1 else 30.0)
    write_joint_centers_csv(out / "joint_centers.csv", result.joint_centers, times, names.JOINTS,
                            flags=frame_flag_column(rep))
    write_trc(out / "joint_centers.trc", result.joint_centers, fps, names.JOINTS, times=times)
    ang_names = list(result.angles)
    if ang_names:
        A = np.stack([result.angles[j] for j in ang_names], axis=1)
        write_angles_csv(out / "angles.csv", A, times, ang_names)
        write_mot(out / "angles.mot", A, times, ang_names)
        write_opensim_mot(out / "opensim_coordinates.mot", result.angles, times)
    if model is not None:
        write_segments_c3d_file(out / "segments.c3d", result, model, fps)
        if np.asarray(result.valid, dtype=bool).any():
            write_body_glb(out / "body.glb", result, model, skinning=config.track.terms.skinning)
    extra = {} if result.soft_poses is None else {"soft_poses": result.soft_poses, "rest_joints": result.rest_joints}
    np.savez_compressed(out / "segment_poses.npz", poses=result.poses, valid=result.valid, times=times,
                        frames=np.asarray(rep["frames"]), segments=np.array(names.SEGMENTS),
                        model=np.array(result.model_name), **extra)
    save_config(config, out / "config.yaml")
    if getattr(result, "subject", None) is not None:
        from .body.subject import save_subject

        save_subject(out / "subject.npz", result.subject)
    overlays: list[Path] = []
    if config.output.overlays and capture is not None and model is not None and pipeline is not None:
        from .utils import torch_threads

        with torch_threads(1):
            overlays = write_overlays(out, result, capture, model, pipeline, video=config.output.overlay_video)
    rep["overlays"] = [str(p.relative_to(out)) for p in overlays]
    truth_angles = None
    if truth is not None:
        from .analysis.evaluate import evaluate_arrays, read_truth

        tr = read_truth(truth)
        frames = np.asarray(rep["frames"])
        rep["evaluation"] = evaluate_arrays(result.joint_centers, result.angles, tr, frames=frames,
                                            times=np.asarray(times), run=str(result.out or out))
        if "angles" in tr:  # the run's frames of the truth angles, for the knee plot
            truth_angles = {j: np.asarray(a)[frames] for j, a in tr["angles"].items()}
    pt = None
    if model is not None:
        pt = pelvis_trunk(result, model)
        rep["pelvis_trunk_angles"] = {"heading_deg": pt["heading_deg"], "signs": pt["signs"],
                                      "pelvis": pt["pelvis"], "trunk": pt["trunk"]}
    gait = None
    if model is not None and result.angles:
        gait = gait_analysis(result, model)
        rep["gait"] = {k: v for k, v in gait.items() if k != "normalised"}
        if gait["cycles"]:
            write_gait_csv(out / "gait.csv", gait["cycles"])
    write_json(out / "report.json", rep)
    if config.output.plots:
        write_report_md(out, result, truth_angles=truth_angles, gait=gait, pelvis_trunk=pt)


def body_line(m: dict) -> str:
    """The tracked body in one line (``report.json``'s ``model``): the fitted shape and what it
    started from, or the selected model, or the given subject."""
    nan = float("nan")
    fit = m.get("fit")
    if fit:
        return (f"shape fitted to the capture: stature {fit['stature']:.3f} m, volume {1000 * fit['volume']:.1f} L, "
                f"hip width {1000 * fit['hip_width']:.0f} mm ({fit['components']} coefficients, scale "
                f"{fit['scale']:.3f}; from {m.get('selected_name')}, stature {m.get('stature', nan):.3f} m)")
    text = f"{m.get('name')} (stature {m.get('stature', nan):.3f} m, volume {1000 * m.get('volume', nan):.1f} L)"
    return text + (f", from {m['subject']}" if m.get("subject") else "")


def _volume_line(g: dict) -> str:
    """One line of report.md on the carving volumes (``report.json``'s ``grid``)."""
    where = ("in the fixed volume " + f"{g['fixed_bounds'][0]} – {g['fixed_bounds'][1]} m" if g.get("fixed_bounds")
             else f"in volumes that follow the subject ({g['batches']} batches, {g['regrown']} re-carved larger)")
    box = (f"; the subject within {g['subject_bounds_min']} – {g['subject_bounds_max']} m"
           if g.get("subject_bounds_min") else "")
    return f"voxel size {g['voxel_size'] * 100:.3g} cm {where}{box}"


def write_report_md(out: Path, result, truth_angles: dict[str, np.ndarray] | None = None,
                    gait: dict[str, Any] | None = None, pelvis_trunk: dict[str, Any] | None = None) -> Path:
    """report.md with plots: residuals, IoU and joint mismatch over time, trajectories, knees
    (with ``truth_angles``, joint -> (T, 3) degrees on the run's frames, drawn dashed)."""
    rep = result.report
    t = np.asarray(result.times)
    valid = np.asarray(result.valid, dtype=bool)
    pdir = out / "plots"
    pdir.mkdir(exist_ok=True)
    plot_series(pdir / "residuals.png", t, {"rms (mm)": 1000 * np.asarray(rep["residual_rms_m"], dtype=float)},
                "mm", "ICP residual RMS", valid)
    iou = {c: np.asarray(v, dtype=float) for c, v in rep["silhouette_iou"].items()}
    plot_series(pdir / "iou.png", t, iou, "IoU", "model vs observed silhouette IoU per camera", valid)
    mm = {j: 1000 * np.asarray(v, dtype=float) for j, v in rep["joint_mismatch_m"].items()}
    plot_series(pdir / "joint_mismatch.png", t, mm, "mm", "soft-joint mismatch per joint", valid)
    ev = rep.get("evaluation")
    plot_joint_panels(pdir / "joint_trajectories.png", t, result.joint_centers, valid=valid)
    flagged = np.isin(np.asarray(rep["frames"]), [f["frame"] for f in rep.get("frame_flags") or []])
    if result.angles:
        plot_lower_limb_angles(pdir / "lower_limb_angles.png", t, result.angles, truth=truth_angles, valid=valid,
                               flagged=flagged)
        plot_knee_angles(pdir / "knee_angles.png", t, result.angles, truth=truth_angles)
    lines = ["# torchmocap run report", "", f"- capture: `{rep['capture']}`",
             f"- frames: {len(t)} ({int(valid.sum())} tracked), {rep['fps']:.3g} fps, cameras: {', '.join(rep['cameras'])}",
             f"- silhouettes: {rep['silhouette_method']}; {_volume_line(rep['grid'])}",
             f"- body: {body_line(rep['model'])}",
             f"- device: {rep['device']}"]
    st = rep.get("start")
    if st:
        lines.append(f"- start (frame {st['frame']}): {_start_line(st)}")
    lines.append("")
    flags = rep.get("frame_flags") or []
    flagged = sorted({f["frame"] for f in flags})
    lines += ["## Flagged frames", ""]
    if flagged:
        from .quality import summarize_flags

        lines += [f"{summarize_flags(flags, len(t))} frames may be wrong; their values are in every export, "
                  "judge them before use (docs/run_folder.md, `frame_flags`).", "",
                  markdown_table([{"frame": f["frame"], "camera": f["camera"] or "", "check": f["check"],
                                   "reason": f["reason"]} for f in flags[:200]]), ""]
    else:
        lines += [f"None of the {len(t)} frames is flagged (tracked, silhouettes matched in every camera, joint "
                  "angles within the range of motion, no jumps).", ""]
    rows = [{"camera": c, "mean IoU": v if v is not None else float("nan")} for c, v in rep["silhouette_iou_mean"].items()]
    lines += ["## Silhouette IoU (tracked model vs observed mask)", "", markdown_table(rows, floatfmt="{:.3f}"), ""]
    if rep.get("joint_reprojection_px"):
        rp = {c: np.asarray(v, dtype=float) for c, v in rep["joint_reprojection_px"].items()}
        plot_series(pdir / "joint_reprojection.png", t, rp, "px",
                    "tracked joint centres vs 2D landmarks (mean over joints) per camera", valid)
        rrow = [{"camera": c, "mean distance (px)": v} for c, v in rep["joint_reprojection_px_mean"].items()]
        jrow = [{"joint": j, "mean distance (px)": v} for j, v in rep["joint_reprojection_px_per_joint"].items()]
        lines += ["## Joint centres against the 2D landmarks", "",
                  "The tracked joint centres, projected, against the segmenter's 2D landmarks of the same "
                  "joints. The landmarks are not joint centres (the hips least of all), so this checks "
                  "consistency, not accuracy.", "", markdown_table(rrow, floatfmt="{:.1f}"), "",
                  markdown_table(jrow, floatfmt="{:.1f}"), "", "![joint reprojection](plots/joint_reprojection.png)", ""]
    cal = rep.get("calibration_refinement")
    if cal:
        crow = [{"camera": c, "turn (deg)": cal["rotation_deg"][c],
                 "offset before (px)": float(np.hypot(*cal["offset_px_before"][c])),
                 "offset after (px)": float(np.hypot(*cal["offset_px_after"][c])),
                 "RMS before (px)": cal["rms_px_before"][c], "RMS after (px)": cal["rms_px_after"][c]}
                for c in cal["rotation_deg"]]
        lines += ["## Calibration refinement", "",
                  f"Each camera turned about its centre so that {cal['points']} {cal['method']} points of "
                  f"{len(cal['frames'])} frames reproject consistently (calibration_refined.toml); offset = "
                  "the mean reprojection residual.", "", markdown_table(crow, floatfmt="{:.2f}"), ""]
    r = np.asarray(rep["residual_rms_m"], dtype=float)
    r = r[np.isfinite(r)]
    lines += ["## Fit", "", f"- residual RMS: mean {1000 * r.mean():.1f} mm, max {1000 * r.max():.1f} mm" if len(r) else "- no frame fitted",
              "", "![residuals](plots/residuals.png)", "", "![iou](plots/iou.png)", "",
              "![joint mismatch](plots/joint_mismatch.png)", "", "## Joint centres", "",
              "![trajectories](plots/joint_trajectories.png)", ""]
    if result.angles:
        lines += ["## Joint angles", "", "Hips, knees and ankles, left (red) against right (green), degrees; grey: "
                  "untracked frames, ticks along the bottom: flagged frames" +
                  (", dashed: the truth" if truth_angles is not None else "") + ".", "",
                  "![lower-limb angles](plots/lower_limb_angles.png)", "", "![knee angles](plots/knee_angles.png)", ""]
    if pelvis_trunk is not None:
        plot_pelvis_trunk_angles(pdir / "pelvis_trunk_angles.png", t,
                                 {k: np.array([r if r is not None else [np.nan] * 3 for r in pelvis_trunk[k]], float)
                                  for k in ("pelvis", "trunk")}, valid)
        lines += ["## Pelvis and trunk", "", f"The pelvis against the floor along the trial's mean heading "
                  f"({pelvis_trunk['heading_deg']:.0f}° from world X), the trunk against the pelvis; degrees "
                  f"(`report.json` `pelvis_trunk_angles`). {pelvis_trunk['signs']}", "",
                  "![pelvis and trunk](plots/pelvis_trunk_angles.png)", ""]
    if gait is not None and gait["cycles"]:
        plot_gait_cycles(pdir / "gait_cycles.png", gait["normalised"])
        sm = gait["summary"]
        grow = [{"side": side, "strides": sm[side]["cycles"], "stride time (s)": sm[side]["stride_time_s"],
                 "stride length (m)": sm[side]["stride_length_m"], "step length (m)": sm[side]["step_length_m"],
                 "stance (%)": sm[side]["stance_percent"], "speed (m/s)": sm[side]["speed_m_s"]}
                for side in ("left", "right") if side in sm]
        lines += ["## Gait", "", f"Events: {gait['method']}. Cadence {sm.get('cadence_steps_per_min', float('nan')):.1f} "
                  "steps/min. Every stride is in `gait.csv`.", "", markdown_table(grow, floatfmt="{:.3g}"), "",
                  "![gait cycles](plots/gait_cycles.png)", ""]
    elif gait is not None:
        lines += ["## Gait", "", "No full stride found (no foot strikes twice: not a walk, or too short).", ""]
    if ev:
        hl = heading_line(ev)
        lines += ["## Accuracy against ground truth", ""] + ([f"Heading: {hl}.", ""] if hl else []) + [
            markdown_table(ev["table"], floatfmt="{:.2f}"), ""]
    if rep.get("overlays"):
        lines += ["## Overlays", ""] + [f"![overlay]({p})" for p in rep["overlays"] if p.endswith(".png")] + [""]
    tim = rep.get("timings_s", {})
    lines += ["## Timings", "", markdown_table([{"stage": k, "seconds": v} for k, v in tim.items()], floatfmt="{:.2f}"), ""]
    if rep["warnings"]:
        lines += ["## Warnings", ""] + [f"- {w}" for w in rep["warnings"][:200]] + [""]
    p = out / "report.md"
    p.write_text("\n".join(lines))
    return p


def print_summary(result) -> None:
    """A short table on stdout at the end of a run."""
    rep = result.report
    valid = np.asarray(result.valid, dtype=bool)
    r = np.asarray(rep["residual_rms_m"], dtype=float)
    r = r[np.isfinite(r)]
    print(f"\ntorchmocap run: {rep['capture']} -> {result.out}")
    print(f"  frames tracked : {int(valid.sum())}/{len(valid)}")
    print(f"  body           : {body_line(rep['model'])}")
    if len(r):
        print(f"  residual RMS   : {1000 * r.mean():.1f} mm (mean)")
    ious = ", ".join(f"{c} {v:.3f}" for c, v in rep["silhouette_iou_mean"].items() if v is not None)
    print(f"  silhouette IoU : {ious}")
    if rep.get("joint_reprojection_px_mean"):
        rp = ", ".join(f"{c} {v:.1f}" for c, v in rep["joint_reprojection_px_mean"].items() if v == v)
        print(f"  joints vs 2D landmarks (px): {rp}")
    cal = rep.get("calibration_refinement")
    if cal:
        turns = ", ".join(f"{c} {v:.2f}" for c, v in cal["rotation_deg"].items())
        print(f"  cameras turned (deg): {turns}")
    ev = rep.get("evaluation")
    if ev:
        print(f"  joint error    : {ev['mean_joint_error_mm']:.1f} mm mean over joints and frames")
        for k in ("knee_flexion_error_deg", "knee_adduction_error_deg"):
            if k in ev:
                print(f"  {k.replace('_', ' '):15s}: {ev[k]['mean']:.2f} ± {ev[k]['sd']:.2f}")
        hl = heading_line(ev)
        if hl:
            print(f"  heading        : {hl}")
    if "frame_flags" in rep:
        from .quality import summarize_flags

        print(f"  flagged frames : {summarize_flags(rep['frame_flags'], len(valid))}")
    if rep["warnings"]:
        print(f"  warnings       : {len(rep['warnings'])} (see report.json)")
    tim = rep.get("timings_s", {})
    print("  timings (s)    : " + ", ".join(f"{k} {v:.1f}" for k, v in tim.items()))
