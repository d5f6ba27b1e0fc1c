"""How steadily a run's tracked segments follow the true ones of a synthetic capture.

A tracked segment is the selected model's, not the subject's, so it sits on the subject's segment
with some constant misregistration: a different body fitted to the same surface. What matters
for the joint centres that SCoRE (:func:`torchmocap.track.chain.functional_joints`) reads from the
segments' relative motion is how much that misregistration *changes* from frame to frame. For
each segment s this script forms

    M_s(t) = T_true,s(t)^-1 T_tracked,s(t)

(the tracked model's rest coordinates -> the subject's rest coordinates), which is constant for
a tracker that follows the segment rigidly, and reports over the frames tracked:

1. ``rotation``: the angle of M_s(t) from the chordal mean of its rotations, rms and max
   (degrees);
2. ``translation``: how far M_s(t) moves the segment's proximal joint (the pelvis: the hip
   midpoint), taken in the subject's rest coordinates, from its mean position, rms and max (mm).

Usage::

    python scripts/pose_drift.py CAPTURE RUN [CAPTURE RUN ...] [--json OUT]

``CAPTURE``: a capture written by ``torchmocap synth`` (``truth/segment_poses.npz``); ``RUN``:
a run folder of that capture (``segment_poses.npz``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))


def _reference_points(joints):
    """(S, 3) a point of each segment in the subject's rest coordinates: its proximal joint."""
    import numpy as np

    from torchmocap import names

    ref = np.zeros((names.NUM_SEGMENTS, 3))
    ji = names.JOINT_INDEX
    ref[names.SEGMENT_INDEX["pelvis"]] = 0.5 * (joints[ji["left_hip"]] + joints[ji["right_hip"]])
    for j, (_, distal) in names.JOINT_SEGMENTS.items():
        ref[names.SEGMENT_INDEX[distal]] = joints[ji[j]]
    return ref


def drift(capture: Path, run: Path) -> dict:
    """The two measurements above for one run of one capture (a dict, see the module docstring)."""
    import numpy as np

    from torchmocap import names
    from torchmocap.errors import TorchmocapError

    tp, rp = capture / "truth" / "segment_poses.npz", run / "segment_poses.npz"
    for p, what in ((tp, "a capture written by torchmocap synth"), (rp, "a run folder")):
        if not p.is_file():
            raise TorchmocapError(f"{p.parent}: no {p.name}; expected {what}")
    with np.load(tp) as z:
        true, joints = z["poses"].astype(np.float64), z["joints"].astype(np.float64)
    with np.load(rp) as z:
        tracked, valid, frames = z["poses"].astype(np.float64), z["valid"].astype(bool), z["frames"]
    if frames.max(initial=0) >= len(true):
        raise TorchmocapError(f"{rp}: frame {int(frames.max())} is not in {tp} ({len(true)} frames)")
    true = true[frames]
    keep = valid & np.isfinite(tracked).all((1, 2, 3))
    if keep.sum() < 2:
        raise TorchmocapError(f"{rp}: fewer than two tracked frames")
    M = np.linalg.inv(true[keep]) @ tracked[keep]  # (T, S, 4, 4)
    ref = _reference_points(joints)
    out: dict = {"capture": str(capture), "run": str(run), "frames": int(keep.sum()), "segments": {}}
    for s, seg in enumerate(names.SEGMENTS):
        R = M[:, s, :3, :3]
        U, _, Vt = np.linalg.svd(R.mean(0))
        mean = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        cos = (np.einsum("tij,ij->t", R, mean) - 1) / 2  # trace(R^T mean)
        ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        x = (M[:, s, :3, :3] @ ref[s] + M[:, s, :3, 3])  # (T, 3)
        d = np.linalg.norm(x - x.mean(0), axis=1) * 1000
        out["segments"][seg] = {
            "rotation_rms_deg": float(np.sqrt((ang ** 2).mean())), "rotation_max_deg": float(ang.max()),
            "translation_rms_mm": float(np.sqrt((d ** 2).mean())), "translation_max_mm": float(d.max()),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("pairs", nargs="+", type=Path, help="CAPTURE RUN pairs")
    ap.add_argument("--json", type=Path, default=None, help="also write the records here")
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        ap.error("expected CAPTURE RUN pairs")
    from torchmocap.errors import TorchmocapError

    records = []
    try:
        for cap, run in zip(args.pairs[::2], args.pairs[1::2]):
            r = drift(cap, run)
            records.append(r)
            print(f"{run.name} ({r['frames']} frames)")
            print(f"  {'segment':16s} rotation rms / max (deg)   translation rms / max (mm)")
            for seg, v in r["segments"].items():
                print(f"  {seg:16s} {v['rotation_rms_deg']:8.1f} / {v['rotation_max_deg']:5.1f}"
                      f"          {v['translation_rms_mm']:8.1f} / {v['translation_max_mm']:5.1f}")
    except TorchmocapError as e:
        print(f"pose_drift: {e}", file=sys.stderr)
        return 2
    if args.json is not None:
        args.json.write_text(json.dumps(records, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
