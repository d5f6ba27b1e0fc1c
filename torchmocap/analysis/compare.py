"""A markerless run against a marker-based C3D (``torchmocap compare --run RUN --reference REF.c3d``).

Steps:
    1. Read the run (``angles.csv``, ``joint_centers.csv``; fps from ``report.json`` or the
       ``times`` of ``segment_poses.npz``, else from the CSV time column) and the C3D
       (:func:`torchmocap.io.c3d.read_c3d`).
    2. Map our joint names to C3D labels (a YAML map or :data:`DEFAULT_MAP`, the Plug-in Gait
       labels).
    3. Find the time offset by normalised cross-correlation of a sync signal (knee flexion by
       default, else the joint centres' vertical trajectories), both resampled onto one grid
       at the higher of the two frame rates, with a parabolic sub-sample peak.
    4. Sample the reference at each run time (linear interpolation, gaps stay gaps) and tabulate
       bias, SD, RMS, Pearson r and CMC per angle component (degrees) and per joint centre (mm),
       plus a Bland–Altman plot per joint angle.

Convention:
    Reference time is ``frame_index / rate`` from the first frame stored in the C3D (its
    ``first_frame`` number is ignored); run time is the ``time`` column of the run's CSVs.
    ``offset_s`` is the shift such that run time ``t`` matches reference time ``t + offset_s``.
    Differences are run minus reference. Angles are compared in Plug-in Gait signs as stored
    (``angles.csv`` is written in those signs); angle differences are wrapped to [-180, 180).
    Joint centres are compared in the C3D's lab frame as they are: no spatial registration is
    done unless ``align_space="rigid"`` (a least-squares rotation + translation over all mapped
    joint centres, :func:`roma.rigid_points_registration`).

Warnings (``warnings`` of the result, a section of ``compare.md``):
    The cross-correlation always returns a best lag, even between two unrelated trials, so the
    result says when the synchronisation is not to be trusted: when the trials overlap, after the
    offset, over fewer than :data:`MIN_SYNC_FRAMES` run frames or :data:`MIN_SYNC_SECONDS`
    seconds, or over less than :data:`MIN_SYNC_FRACTION` of the shorter trial; when the peak
    correlation is below :data:`MIN_SYNC_CORRELATION`; or when the sync signal's residual after
    the offset (its SD once the constant bias is removed) exceeds :data:`MAX_SYNC_RESIDUAL` of
    the reference signal's own SD.

Map file (YAML, both sections optional, a value is one label or a list tried in order)::

    joint_centers:          # our joint -> C3D point label
      left_knee: LKJC
      left_hip: [LHJC, LFEP]
    angles:                 # our joint -> C3D angle label (x flexion, y adduction, z rotation)
      left_knee: LKneeAngles
    sync: left_knee         # optional: joints whose flexion (or, for joint centres, z) sync the clocks
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import TorchmocapError
from .evaluate import ANGLE_NAMES, cmc

__all__ = [
    "DEFAULT_MAP",
    "load_joint_map",
    "read_run",
    "lag_correlation",
    "estimate_offset",
    "resample",
    "agreement",
    "sync_residual",
    "check_sync",
    "compare_run",
    "cli_compare",
]

DEFAULT_MAP: dict[str, dict[str, list[str]]] = {
    "joint_centers": {
        # Plug-in Gait segment origins (checked on the pyCGM trial): the femur origin LFEO is the
        # knee centre and its proximal point LFEP (at thigh length) the hip centre, fixed in the
        # pelvis; the tibia origin LTIO is the ankle centre; the humerus origin LHUO the elbow
        # centre (55 mm from LELB), LHUP the shoulder centre, the radius origin LRAO the wrist.
        f"{side}_{joint}": [f"{s}{jc}", f"{s}{seg}"]
        for side, s in (("left", "L"), ("right", "R"))
        for joint, jc, seg in (("hip", "HJC", "FEP"), ("knee", "KJC", "FEO"), ("ankle", "AJC", "TIO"),
                               ("shoulder", "SJC", "HUP"), ("elbow", "EJC", "HUO"), ("wrist", "WJC", "RAO"))
    },
    "angles": {
        f"{side}_{joint}": [f"{s}{name}Angles"]
        for side, s in (("left", "L"), ("right", "R"))
        for joint, name in (("hip", "Hip"), ("knee", "Knee"), ("ankle", "Ankle"))
    },
}
"""Default map for Plug-in Gait C3D files: explicit ``*JC`` labels first, then PiG segment points."""

_MAP_KEYS = ("joint_centers", "angles", "sync")

MIN_SYNC_FRAMES = 30
"""Fewest overlapping run frames a trusted sync rests on. A correlation peak over a handful of
samples of a smooth curve is found between any two trials (six frames of two unrelated motions
correlate at 0.9 by chance easily); 30 is one second at 30 fps."""
MIN_SYNC_SECONDS = 1.0
"""Shortest overlap a trusted sync rests on: about one gait cycle (a stride lasts 1.0-1.2 s). Over
less than one cycle of a quasi-periodic movement the correlation cannot tell one cycle's phase
from another's."""
MIN_SYNC_FRACTION = 0.5
"""Least share of the shorter trial's duration the overlap must cover (what
:func:`estimate_offset` requires by default; a given offset may leave less)."""
MIN_SYNC_CORRELATION = 0.8
"""Least peak correlation of a trusted sync: the same movement seen by two systems correlates at
0.95 and more (knee flexion), two unrelated trials lower."""
MAX_SYNC_RESIDUAL = 0.5
"""Largest SD of the sync signal's difference after the offset (bias removed), as a fraction of
the reference signal's SD. Equal curves give 0; two uncorrelated curves of equal spread give
sqrt(2) ≈ 1.4; a correlation of 0.88 between equal spreads gives 0.5."""


# ----------------------------------------------------------------------------------------------
# inputs


def _as_candidates(v: Any, where: str) -> list[str]:
    if isinstance(v, str):
        return [v]
    if isinstance(v, (list, tuple)) and v and all(isinstance(s, str) for s in v):
        return list(v)
    raise TorchmocapError(f"{where}: expected a C3D label or a list of labels, got {v!r}")


def load_joint_map(joint_map: str | Path | Mapping[str, Any] | None) -> dict[str, Any]:
    """Validate a joint map (a dict, a YAML file, or None for :data:`DEFAULT_MAP`).

    Returns:
        ``{"joint_centers": {joint: [labels]}, "angles": {joint: [labels]}, "sync": [joints] | None,
        "default": bool}``.

    Raises:
        TorchmocapError: unreadable file, unknown section, unknown joint name or a bad value.
    """
    from .. import names

    if joint_map is None:
        m: Mapping[str, Any] = DEFAULT_MAP
        src = "default map"
    elif isinstance(joint_map, Mapping):
        m, src = joint_map, "joint map"
    else:
        p = Path(joint_map)
        if not p.is_file():
            raise TorchmocapError(f"{p}: joint map file not found")
        import yaml

        try:
            m = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as err:
            raise TorchmocapError(f"{p}: not valid YAML ({err})") from err
        if not isinstance(m, Mapping):
            raise TorchmocapError(f"{p}: expected a mapping with {list(_MAP_KEYS)}, got {type(m).__name__}")
        src = str(p)
    unknown = sorted(set(m) - set(_MAP_KEYS))
    if unknown:
        raise TorchmocapError(f"{src}: unknown section(s) {unknown}; expected some of {list(_MAP_KEYS)}")
    out: dict[str, Any] = {"default": joint_map is None}
    for sec in ("joint_centers", "angles"):
        d = m.get(sec) or {}
        if not isinstance(d, Mapping):
            raise TorchmocapError(f"{src}: {sec}: expected a mapping joint -> label, got {d!r}")
        for j in d:
            if j not in names.JOINTS:
                raise TorchmocapError(f"{src}: {sec}: unknown joint {j!r}; expected one of {list(names.JOINTS)}")
        out[sec] = {str(j): _as_candidates(v, f"{src}: {sec}: {j}") for j, v in d.items()}
    sync = m.get("sync")
    out["sync"] = None if sync is None else _as_candidates(sync, f"{src}: sync")
    if not out["joint_centers"] and not out["angles"]:
        raise TorchmocapError(f"{src}: maps no joint centres and no angles")
    return out


def read_run(run: str | Path) -> dict[str, Any]:
    """Read a run folder's joint centres, angles, times and frame rate.

    Returns:
        ``times`` (T,) s, ``fps``, ``joint_centers`` joint -> (T, 3) metres (may be empty),
        ``angles`` joint -> (T, 3) degrees (may be empty).

    Raises:
        TorchmocapError: missing folder, or neither ``angles.csv`` nor ``joint_centers.csv``.
    """
    from ..io.csv import read_angles_csv, read_joint_centers_csv

    run = Path(run)
    if not run.is_dir():
        raise TorchmocapError(f"{run}: run folder not found")
    jcp, ap = run / "joint_centers.csv", run / "angles.csv"
    if not jcp.is_file() and not ap.is_file():
        raise TorchmocapError(f"{run}: not a run folder (neither joint_centers.csv nor angles.csv)")
    times = None
    jc: dict[str, np.ndarray] = {}
    ang: dict[str, np.ndarray] = {}
    if jcp.is_file():
        v, times, jn = read_joint_centers_csv(jcp)
        jc = {n: v[:, k] for k, n in enumerate(jn)}
    if ap.is_file():
        v, ta, an = read_angles_csv(ap)
        if times is not None and (len(ta) != len(times) or not np.allclose(ta, times, equal_nan=True)):
            raise TorchmocapError(f"{ap}: times differ from joint_centers.csv ({len(ta)} vs {len(times)} frames)")
        times = ta
        ang = {n: v[:, k] for k, n in enumerate(an)}
    fps = None
    rp = run / "report.json"
    if rp.is_file():
        try:
            fps = json.loads(rp.read_text()).get("fps")
        except (json.JSONDecodeError, AttributeError) as err:
            raise TorchmocapError(f"{rp}: not a JSON object ({err})") from err
    npz = run / "segment_poses.npz"
    if fps is None and npz.is_file():
        with np.load(npz) as z:
            if "times" in z and len(z["times"]) > 1:
                fps = 1.0 / float(np.median(np.diff(z["times"])))
    if not np.isfinite(times).all():
        if fps is None:
            raise TorchmocapError(f"{run}: CSV times have gaps and no fps in report.json")
        times = np.arange(len(times)) / float(fps)
    if fps is None:
        if len(times) < 2:
            raise TorchmocapError(f"{run}: cannot tell the frame rate from {len(times)} frame(s)")
        fps = 1.0 / float(np.median(np.diff(times)))
    try:
        fps = float(fps)
    except (TypeError, ValueError) as err:
        raise TorchmocapError(f"{run}: report.json fps must be a number, got {fps!r}") from err
    if not np.isfinite(fps) or fps <= 0:
        raise TorchmocapError(f"{run}: frame rate must be positive, got {fps}")
    return {"times": np.asarray(times, dtype=np.float64), "fps": fps, "joint_centers": jc, "angles": ang}


def _resolve(sec: str, mapping: Mapping[str, list[str]], available: Mapping[str, np.ndarray],
             run_has: Mapping[str, np.ndarray], ref: str, run: str, strict: bool) -> dict[str, str]:
    """joint -> the first candidate label present in the C3D (only joints the run has)."""
    out = {}
    for j, cands in mapping.items():
        if j not in run_has:
            if strict:
                raise TorchmocapError(f"{run}: the run has no {sec} for joint {j!r} (mapped to {cands[0]!r})")
            continue
        lab = next((c for c in cands if c in available), None)
        if lab is None:
            if strict:
                kind = "angle" if sec == "angles" else "point"
                raise TorchmocapError(f"{ref}: no {kind} label {' or '.join(repr(c) for c in cands)} "
                                      f"(mapped from {sec}: {j}); the file has {sorted(available)[:40]}")
            continue
        out[j] = lab
    return out


# ----------------------------------------------------------------------------------------------
# signals


def resample(t_src: np.ndarray, y_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Linear interpolation of (T, ...) samples at (Q,) times; NaN outside or next to a gap.

    Args:
        t_src: (T,) increasing times.
        y_src: (T, ...) values, NaN in gaps.
        t_query: (Q,) times.

    Returns:
        (Q, ...) float64.
    """
    t_src = np.asarray(t_src, dtype=np.float64)
    y = np.asarray(y_src, dtype=np.float64)
    q = np.asarray(t_query, dtype=np.float64)
    i = np.clip(np.searchsorted(t_src, q, side="right") - 1, 0, max(len(t_src) - 2, 0))
    if len(t_src) < 2:
        return np.full((len(q),) + y.shape[1:], np.nan)
    w = (q - t_src[i]) / (t_src[i + 1] - t_src[i])
    w = w.reshape((-1,) + (1,) * (y.ndim - 1))
    out = (1 - w) * y[i] + w * y[i + 1]
    # an exact hit on a sample keeps that sample even if its neighbour is a gap
    out = np.where(w == 0, y[i], np.where(w == 1, y[i + 1], out))
    eps = 1e-9 * max(1.0, abs(t_src[-1]))
    out[(q < t_src[0] - eps) | (q > t_src[-1] + eps)] = np.nan
    return out


def _fill(y: np.ndarray) -> np.ndarray:
    """(N,) with interior NaN filled linearly (edges stay NaN)."""
    y = y.copy()
    ok = np.isfinite(y)
    if ok.sum() >= 2:
        idx = np.arange(len(y))
        lo, hi = idx[ok][0], idx[ok][-1]
        inner = (~ok) & (idx > lo) & (idx < hi)
        y[inner] = np.interp(idx[inner], idx[ok], y[ok])
    return y


def lag_correlation(a: np.ndarray, b: np.ndarray, need: int) -> tuple[np.ndarray, np.ndarray]:
    """Pearson correlation of ``a`` against ``b`` at every lag, over finite overlapping samples.

    All the sums over the overlap (count, sums, squares, products) are masked cross-correlations
    computed by FFT (:func:`scipy.signal.correlate`), so the cost is O(N log N) per channel.

    Args:
        a: (K, Na) channels, NaN in gaps (the run).
        b: (K, Nb) channels, NaN in gaps (the reference).
        need: least number of finite sample pairs for a channel to count at a lag.

    Returns:
        lags (L,) integers, ``b[:, i + lag]`` meeting ``a[:, i]``, and scores (L,): the mean over
        the channels that count of their r, ``-inf`` where none counts.
    """
    from scipy.signal import correlate, correlation_lags

    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    b = np.atleast_2d(np.asarray(b, dtype=np.float64))
    lags = correlation_lags(b.shape[1], a.shape[1], mode="full")
    total = np.zeros(len(lags))
    count = np.zeros(len(lags))
    for x, y in zip(a, b):
        mx, my = np.isfinite(x), np.isfinite(y)
        if mx.sum() < need or my.sum() < need:
            continue
        x0 = np.where(mx, x - x[mx].mean(), 0.0)
        y0 = np.where(my, y - y[my].mean(), 0.0)
        mxf, myf = mx.astype(np.float64), my.astype(np.float64)

        def xc(u, v):
            return correlate(u, v, mode="full", method="fft")

        n = np.rint(xc(myf, mxf))
        sx, sy = xc(myf, x0), xc(y0, mxf)
        sxx, syy, sxy = xc(myf, x0 * x0), xc(y0 * y0, mxf), xc(y0, x0)
        with np.errstate(divide="ignore", invalid="ignore"):
            nn = np.maximum(n, 1.0)
            cov = sxy - sx * sy / nn
            vx, vy = sxx - sx * sx / nn, syy - sy * sy / nn
            floor = 1e-9 * nn * max(x0[mx].var(), y0[my].var(), 1e-300)
            ok = (n >= need) & (vx > floor) & (vy > floor)
            r = np.clip(cov / np.sqrt(np.where(ok, vx * vy, 1.0)), -1.0, 1.0)
        total += np.where(ok, r, 0.0)
        count += ok
    with np.errstate(divide="ignore", invalid="ignore"):
        scores = np.where(count > 0, total / np.maximum(count, 1), -np.inf)
    return lags, scores


def estimate_offset(t_run: np.ndarray, run: np.ndarray, t_ref: np.ndarray, ref: np.ndarray,
                    max_offset_s: float | None = None, min_overlap: float = 0.5) -> dict[str, float]:
    """Time offset between two multichannel signals by normalised cross-correlation.

    Both are resampled onto one grid with the finer of the two sample spacings (interior gaps
    filled linearly). For each lag the Pearson correlation of every channel is taken over the
    overlapping, finite samples (so a constant bias or scale between the systems does not
    matter) and averaged over the channels (:func:`lag_correlation`); the best lag is refined
    with a parabola through its neighbours.

    Args:
        t_run: (T,) run times in seconds.
        run: (T, K) run channels (e.g. knee flexion), NaN in gaps.
        t_ref: (F,) reference times.
        ref: (F, K) the same channels in the reference.
        max_offset_s: search |offset| up to this (default: any lag leaving the overlap).
        min_overlap: the overlap must cover at least this fraction of the shorter signal.

    Returns:
        ``offset_s`` (run time t matches reference time t + offset_s), ``correlation`` (peak
        mean r), ``overlap_s`` and ``grid_dt_s``.

    Raises:
        TorchmocapError: when no lag leaves enough overlap or the signals are flat.
    """
    run = np.asarray(run, dtype=np.float64).reshape(len(t_run), -1)
    ref = np.asarray(ref, dtype=np.float64).reshape(len(t_ref), -1)
    if run.shape[1] != ref.shape[1]:
        raise TorchmocapError(f"sync: run has {run.shape[1]} channels, reference {ref.shape[1]}")
    dt = min(float(np.median(np.diff(t_run))), float(np.median(np.diff(t_ref))))
    ga = np.arange(t_run[0], t_run[-1] + dt / 2, dt)
    gb = np.arange(t_ref[0], t_ref[-1] + dt / 2, dt)
    A = np.stack([_fill(c) for c in resample(t_run, run, ga).T])  # (K, Na)
    Bm = np.stack([_fill(c) for c in resample(t_ref, ref, gb).T])  # (K, Nb)
    Na, Nb = A.shape[1], Bm.shape[1]
    need = max(3, int(np.ceil(min_overlap * min(Na, Nb))))
    base = t_ref[0] - t_run[0]  # offset at lag 0 (grid starts aligned)
    lags, scores = lag_correlation(A, Bm, need)
    if max_offset_s is not None:
        scores = np.where(np.abs(base + lags * dt) <= max_offset_s + 1e-12, scores, -np.inf)
    if not np.isfinite(scores).any():
        raise TorchmocapError("sync: no time lag leaves enough overlapping, non-flat samples "
                              f"(run {t_run[-1] - t_run[0]:.2f} s, reference {t_ref[-1] - t_ref[0]:.2f} s)")
    n = int(np.argmax(scores))
    frac = 0.0
    if 0 < n < len(lags) - 1 and np.isfinite(scores[n - 1]) and np.isfinite(scores[n + 1]):
        s0, s1, s2 = scores[n - 1], scores[n], scores[n + 1]
        den = s0 - 2 * s1 + s2
        if den < 0:
            frac = float(np.clip(0.5 * (s0 - s2) / den, -0.5, 0.5))
    k = lags[n]
    overlap = (min(Na, Nb - k) - max(0, -k)) * dt
    # sample i of the run grid is at t_run[0] + i dt; it meets reference time t_ref[0] + (i + k) dt
    offset = base + (k + frac) * dt
    return {"offset_s": float(offset), "correlation": float(scores[n]), "overlap_s": float(overlap),
            "grid_dt_s": dt}


def agreement(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Bias, SD, RMS, limits of agreement, Pearson r and CMC of (T,) ``a`` against ``b`` (a - b)."""
    d = a - b
    ok = np.isfinite(d)
    n = int(ok.sum())
    if n == 0:
        return {"n": 0}
    dd = d[ok]
    bias, sd = float(dd.mean()), float(dd.std(ddof=1)) if n > 1 else 0.0
    x, y = a[ok] - a[ok].mean(), b[ok] - b[ok].mean()
    den = np.sqrt((x * x).sum() * (y * y).sum())
    return {"n": n, "bias": bias, "sd": sd, "rms": float(np.sqrt((dd ** 2).mean())),
            "loa_low": bias - 1.96 * sd, "loa_high": bias + 1.96 * sd,
            "r": float((x * y).sum() / den) if den > 0 else float("nan"), "cmc": cmc(a, b)}


def _wrap(d: np.ndarray) -> np.ndarray:
    return (d + 180.0) % 360.0 - 180.0


# ----------------------------------------------------------------------------------------------
# comparison


def _sync_channels(sync: Sequence[str] | None, run: dict, ref_ang: dict, ref_jc: dict,
                   amap: dict, jmap: dict):
    """Pick the sync signal: joints' flexion (angles) or vertical joint-centre trajectories."""
    if sync is None:
        knees = [j for j in amap if j.endswith("knee")] or list(amap)
        if knees:
            a = np.stack([run["angles"][j][:, 0] for j in knees], 1)
            b = np.stack([ref_ang[amap[j]][:, 0] for j in knees], 1)
            return "flexion of " + ", ".join(knees), a, b
        js = list(jmap)
        a = np.stack([run["joint_centers"][j][:, 2] for j in js], 1)
        b = np.stack([ref_jc[jmap[j]][:, 2] for j in js], 1)
        return "vertical (z) trajectory of " + ", ".join(js), a, b
    ra, rb, used = [], [], []
    for j in sync:
        if j in amap:
            ra.append(run["angles"][j][:, 0]), rb.append(ref_ang[amap[j]][:, 0]), used.append(f"{j} flexion")
        elif j in jmap:
            ra.append(run["joint_centers"][j][:, 2]), rb.append(ref_jc[jmap[j]][:, 2]), used.append(f"{j} z")
        else:
            raise TorchmocapError(f"sync joint {j!r} is not among the compared angles {list(amap)} "
                                  f"or joint centres {list(jmap)}")
    return ", ".join(used), np.stack(ra, 1), np.stack(rb, 1)


def compare_run(run: str | Path, reference: str | Path, joint_map: str | Path | Mapping | None = None,
                out: str | Path | None = None, offset_s: float | None = None,
                max_offset_s: float | None = None, align_space: str = "none") -> dict[str, Any]:
    """Compare a run folder with a marker-based C3D and write ``compare.json``/``compare.md``/plots.

    Args:
        run: the run folder (``angles.csv`` and/or ``joint_centers.csv``).
        reference: the C3D file.
        joint_map: YAML path or dict (see the module docstring); None for :data:`DEFAULT_MAP`
            (labels missing from the file are skipped; with a given map they are errors).
        out: output folder, default ``RUN/compare``.
        offset_s: skip the cross-correlation and use this offset (run t = reference t + offset_s).
        max_offset_s: bound of the offset search.
        align_space: ``"none"`` (compare in the lab frame as is) or ``"rigid"`` (register the run's
            joint centres onto the reference's first, rotation + translation).

    Returns:
        The JSON-able result: ``sync`` (with ``residual_sd`` and ``residual_ratio``, see
        :func:`sync_residual`), ``warnings`` (:func:`check_sync`: a sync resting on few frames or
        on curves that do not line up), ``angles`` (joint -> component -> agreement, degrees),
        ``joint_centers`` (joint -> errors, mm), ``table`` rows, ``files``.

    Raises:
        TorchmocapError: bad run folder, unreadable C3D, mapped labels missing, nothing to compare.
    """
    from ..io.c3d import read_c3d
    from ..report import write_json

    if align_space not in ("none", "rigid"):
        raise TorchmocapError(f"align_space: expected 'none' or 'rigid', got {align_space!r}")
    r = read_run(run)
    jm = load_joint_map(joint_map)
    c3d = read_c3d(reference)
    ref = str(reference)
    strict = not jm["default"]
    amap = _resolve("angles", jm["angles"], c3d["angles"], r["angles"], ref, str(run), strict)
    jmap = _resolve("joint_centers", jm["joint_centers"], c3d["points"], r["joint_centers"], ref, str(run), strict)
    if not amap and not jmap:
        raise TorchmocapError(
            f"{ref}: nothing to compare: none of the mapped angle labels "
            f"{sorted({c for v in jm['angles'].values() for c in v})} or point labels "
            f"{sorted({c for v in jm['joint_centers'].values() for c in v})} is in the file for a joint the run has")
    rate = float(c3d["rate"])
    t_ref = np.arange(c3d["frames"]) / rate
    t_run = r["times"]
    sig, a_sync, b_sync = _sync_channels(jm["sync"], r, c3d["angles"], c3d["points"], amap, jmap)
    if offset_s is None:
        sync = estimate_offset(t_run, a_sync, t_ref, b_sync, max_offset_s=max_offset_s)
        sync["signal"] = sig
    else:
        sync = {"offset_s": float(offset_s), "signal": "given"}
    sync["offset_run_frames"] = sync["offset_s"] * r["fps"]
    tq = t_run + sync["offset_s"]
    matched = np.isfinite(resample(t_ref, np.zeros(len(t_ref)), tq))
    sync.update(sync_residual(a_sync, resample(t_ref, b_sync, tq)))
    sync_warnings = check_sync(sync, int(matched.sum()), r["fps"], len(t_run), float(t_run[-1] - t_run[0]),
                               float(t_ref[-1] - t_ref[0]) if len(t_ref) > 1 else 0.0, sig)

    result: dict[str, Any] = {"run": str(run), "reference": ref, "run_fps": r["fps"], "reference_rate": rate,
                              "run_frames": len(t_run), "reference_frames": int(c3d["frames"]),
                              "frames_matched": int(matched.sum()), "sync": sync, "warnings": sync_warnings,
                              "align_space": align_space,
                              "map": {"angles": amap, "joint_centers": jmap},
                              # default-map joints the run has but the C3D lacks a label for
                              "unmatched": {"angles": sorted(set(r["angles"]) & set(jm["angles"]) - set(amap)),
                                            "joint_centers": sorted(set(r["joint_centers"]) & set(jm["joint_centers"])
                                                                    - set(jmap))}}
    table: list[dict[str, Any]] = []
    # joint centres (mm)
    jres: dict[str, Any] = {}
    if jmap:
        A = np.stack([r["joint_centers"][j] for j in jmap], 1)  # (T, J, 3) m
        B = np.stack([resample(t_ref, c3d["points"][jmap[j]], tq) for j in jmap], 1)
        if align_space == "rigid":
            A = _rigid_align(A, B)
        D = (A - B) * 1000.0
        for k, j in enumerate(jmap):
            e = np.linalg.norm(D[:, k], axis=-1)
            ok = np.isfinite(e)
            if not ok.any():
                jres[j] = {"label": jmap[j], "n": 0}
                continue
            rs = [agreement(A[:, k, c], B[:, k, c]).get("r", float("nan")) for c in range(3)]
            bias = D[ok, k].mean(0)
            jres[j] = {"label": jmap[j], "n": int(ok.sum()), "bias_mm": bias.tolist(),
                       "bias_norm_mm": float(np.linalg.norm(bias)), "mean_mm": float(e[ok].mean()),
                       "rms_mm": float(np.sqrt((e[ok] ** 2).mean())), "max_mm": float(e[ok].max()),
                       "r_xyz": rs}
            table.append({"quantity": f"{j} centre", "reference": jmap[j], "unit": "mm", "n": jres[j]["n"],
                          "bias": jres[j]["bias_norm_mm"], "SD": float("nan"), "RMS": jres[j]["rms_mm"],
                          "r": float(np.nanmean(rs)) if np.isfinite(rs).any() else float("nan"),
                          "CMC": float("nan")})
    result["joint_centers"] = jres
    # angles (deg)
    ares: dict[str, Any] = {}
    pairs: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for j, lab in amap.items():
        a = r["angles"][j]
        b = resample(t_ref, c3d["angles"][lab], tq)
        b = a - _wrap(a - b)  # the reference's nearest turn to the run (same wrapped difference)
        pairs[j] = (a, b)
        ares[j] = {"label": lab}
        for k, comp in enumerate(ANGLE_NAMES):
            ag = agreement(a[:, k], b[:, k])
            ares[j][comp] = ag
            if ag["n"]:
                table.append({"quantity": f"{j} {comp}", "reference": f"{lab}[{'xyz'[k]}]", "unit": "deg",
                              "n": ag["n"], "bias": ag["bias"], "SD": ag["sd"], "RMS": ag["rms"], "r": ag["r"],
                              "CMC": ag["cmc"]})
    result["angles"] = ares
    result["table"] = table

    od = Path(out) if out is not None else Path(run) / "compare"
    od.mkdir(parents=True, exist_ok=True)
    files = [str(plot_bland_altman(od / f"bland_altman_{j}.png", j, a, b)) for j, (a, b) in pairs.items()]
    result["files"] = {"json": str(od / "compare.json"), "markdown": str(od / "compare.md"), "plots": files}
    write_json(od / "compare.json", result)
    (od / "compare.md").write_text(_markdown(result, od))
    return result


def sync_residual(run: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """How well the sync signal agrees once the clocks are lined up.

    Args:
        run: (T, K) the run's sync channels.
        ref: (T, K) the reference's, sampled at the run's times plus the offset (NaN outside).

    Returns:
        ``residual_sd``: mean over the channels of the SD of ``run - ref`` (the constant bias
        removed; the signal's unit: degrees or metres), and ``residual_ratio``: the mean over the
        channels of that SD divided by the reference channel's SD (NaN where no channel has two
        finite pairs or the reference is flat).
    """
    run = np.asarray(run, dtype=np.float64).reshape(len(run), -1)
    ref = np.asarray(ref, dtype=np.float64).reshape(len(ref), -1)
    sds, ratios = [], []
    for a, b in zip(run.T, ref.T):
        ok = np.isfinite(a) & np.isfinite(b)
        if ok.sum() < 2:
            continue
        sd = float(np.std(a[ok] - b[ok]))
        sds.append(sd)
        spread = float(np.std(b[ok]))
        if spread > 0:
            ratios.append(sd / spread)
    return {"residual_sd": float(np.mean(sds)) if sds else float("nan"),
            "residual_ratio": float(np.mean(ratios)) if ratios else float("nan")}


def check_sync(sync: Mapping[str, Any], frames_matched: int, run_fps: float, run_frames: int,
               run_duration_s: float, ref_duration_s: float, signal: str) -> list[str]:
    """The warnings a synchronisation deserves (see the module docstring); [] when it is sound.

    Args:
        sync: :func:`estimate_offset`'s result (or ``{"offset_s": ...}`` for a given offset) with
            :func:`sync_residual`'s keys.
        frames_matched: run frames that have a reference sample after the offset.
        run_fps: the run's frame rate.
        run_frames: the run's frame count.
        run_duration_s: the run's duration (first to last frame).
        ref_duration_s: the reference's duration.
        signal: what the sync signal is, for the messages.

    Returns:
        One sentence per problem, saying what was found and what to do.
    """
    out: list[str] = []
    overlap_s = frames_matched / run_fps if run_fps > 0 else 0.0
    shorter = min(run_duration_s, ref_duration_s)
    est = "correlation" in sync
    what = "the time offset" if est else "the given offset"
    if frames_matched < MIN_SYNC_FRAMES or overlap_s < MIN_SYNC_SECONDS:
        out.append(f"{what} ({sync['offset_s']:.3f} s) leaves only {frames_matched} of {run_frames} run frames "
                   f"({overlap_s:.2f} s) overlapping the reference; a sync needs at least {MIN_SYNC_FRAMES} frames "
                   f"and {MIN_SYNC_SECONDS:g} s to be trusted: check that the reference is the same trial, "
                   "or give the offset (--offset)")
    elif shorter > 0 and overlap_s < MIN_SYNC_FRACTION * shorter - 1e-9:
        out.append(f"{what} ({sync['offset_s']:.3f} s) leaves {overlap_s:.2f} s overlapping, less than "
                   f"{MIN_SYNC_FRACTION:.0%} of the shorter trial ({shorter:.2f} s): check the offset")
    if est and np.isfinite(sync["correlation"]) and sync["correlation"] < MIN_SYNC_CORRELATION:
        out.append(f"the sync signal ({signal}) correlates at only {sync['correlation']:.2f} at its best lag "
                   f"(below {MIN_SYNC_CORRELATION:g}): the offset is doubtful; is the reference the same trial?")
    ratio = sync.get("residual_ratio", float("nan"))
    if np.isfinite(ratio) and ratio > MAX_SYNC_RESIDUAL:
        out.append(f"after the offset, the sync signal ({signal}) differs from the reference by an SD of "
                   f"{100 * ratio:.0f}% of the reference's own SD (more than {100 * MAX_SYNC_RESIDUAL:.0f}%): "
                   "the two curves do not line up; is the reference the same trial?")
    return out


def _rigid_align(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Rotate + translate the run's (T, J, 3) points onto the reference's over all finite pairs."""
    import roma
    import torch

    ok = np.isfinite(A).all(-1) & np.isfinite(B).all(-1)
    if ok.sum() < 3:
        raise TorchmocapError(f"align_space='rigid': needs 3 matched joint-centre samples, got {int(ok.sum())}")
    x, y = torch.as_tensor(A[ok]), torch.as_tensor(B[ok])
    R, t = roma.rigid_points_registration(x, y)
    return (A.reshape(-1, 3) @ R.numpy().T + t.numpy()).reshape(A.shape)


def plot_bland_altman(path: Path, joint: str, a: np.ndarray, b: np.ndarray) -> Path:
    """Bland–Altman plot of one joint's (T, 3) angles: mean vs difference, bias and ±1.96 SD."""
    from ..report import _plt

    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.3), dpi=110)
    for k, comp in enumerate(ANGLE_NAMES):
        ax = axes[k]
        m, d = (a[:, k] + b[:, k]) / 2, a[:, k] - b[:, k]
        ok = np.isfinite(d)
        ax.scatter(m[ok], d[ok], s=6, alpha=0.6, color="tab:blue")
        if ok.sum() > 1:
            bias, sd = d[ok].mean(), d[ok].std(ddof=1)
            ax.axhline(bias, color="k", lw=1.2, label=f"bias {bias:.2f}°")
            for s in (-1.96, 1.96):
                ax.axhline(bias + s * sd, color="tab:red", ls="--", lw=1.0,
                           label=f"±1.96 SD ({bias - 1.96 * sd:.2f}, {bias + 1.96 * sd:.2f})°" if s > 0 else None)
            ax.legend(fontsize=6)
        ax.set_title(f"{joint} {comp}", fontsize=9)
        ax.set_xlabel("mean of run and reference (deg)")
        ax.set_ylabel("run − reference (deg)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _markdown(res: Mapping[str, Any], od: Path) -> str:
    from ..report import markdown_table

    s = res["sync"]
    md = ["# Comparison with a marker-based reference", "",
          f"run: `{res['run']}` ({res['run_frames']} frames at {res['run_fps']:.4g} fps), "
          f"reference: `{res['reference']}` ({res['reference_frames']} frames at {res['reference_rate']:.4g} Hz)", "",
          f"- time offset: **{s['offset_s']:.4f} s** ({s['offset_run_frames']:.2f} run frames; run time t "
          f"matches reference time t + offset), from {s['signal']}"
          + (f", peak correlation {s['correlation']:.3f}" if "correlation" in s else ""),
          f"- frames matched: {res['frames_matched']} of {res['run_frames']}",
          f"- spatial alignment: {res['align_space']}"]
    um = [f"{j} ({sec.replace('_', ' ')})" for sec, js in res["unmatched"].items() for j in js]
    if um:
        md.append(f"- not in the reference: {', '.join(um)}")
    if res.get("warnings"):
        md += ["", "## Warnings", ""] + [f"- **warning**: {w}" for w in res["warnings"]]
    md += ["", "Differences are run − reference; joint centres in mm (bias = length of the mean difference "
           "vector, r = mean Pearson r over x, y, z), angles in degrees.", ""]
    cols = ["quantity", "reference", "unit", "n", "bias", "SD", "RMS", "r", "CMC"]
    md += [markdown_table(res["table"], cols, floatfmt="{:.2f}"), ""]
    for p in res["files"]["plots"]:
        md.append(f"![{Path(p).stem}]({Path(p).name})")
    return "\n".join(md) + "\n"


def cli_compare(run: str, reference: str, map_path: str | None, out: str | None, *,
                offset_s: float | None = None, max_offset_s: float | None = None, align_space: str = "none") -> int:
    """``torchmocap compare --run RUN --reference REF.c3d [--map joints.yaml] [--out DIR]``.

    The keyword-only options are those of :func:`compare_run` (for ``--offset``, ``--max-offset``
    and ``--align rigid`` flags).

    Returns:
        0 on success.

    Raises:
        TorchmocapError: bad input; :func:`torchmocap.cli.main` prints it as one line and exits 2.
    """
    from ..report import markdown_table

    res = compare_run(run, reference, joint_map=map_path, out=out, offset_s=offset_s,
                      max_offset_s=max_offset_s, align_space=align_space)
    s = res["sync"]
    print(f"time offset {s['offset_s']:.4f} s ({s['signal']}); {res['frames_matched']} frames matched")
    for w in res["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    print(markdown_table(res["table"], ["quantity", "unit", "bias", "SD", "RMS", "r"], floatfmt="{:.2f}"))
    print(f"wrote {res['files']['json']} and {res['files']['markdown']}")
    return 0
