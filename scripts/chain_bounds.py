"""What a benchmark subject's own kinematic chain leaves to any tracker, from its truth alone.

A benchmark subject (``scripts/benchmark_accuracy.py``) is a repository body whose 14 joints were
displaced (``torchmocap.synthetic.synth.subject_with_own_chain``); its mesh and skin weights are the
source body's. Nothing on the surface marks the displaced joints: only the motion does. For each
capture this script uses the truth alone (``truth/segment_poses.npz``, ``subject.json``), no
tracking:

1. ``offset``: the mean displacement of the 14 joints (mm);
2. ``SCoRE on the true poses``: the functional joint centres
   (:func:`torchmocap.track.chain.functional_joints`, the refinement the tracker runs) estimated from the
   subject's *true* segment poses, starting from the source body's joints, for several prior
   weights: the mean error left (mm) is what the cell's motion cannot reveal (a hinge's axis
   direction, a joint that hardly moves) even with perfect tracking;
3. ``knee ab/adduction tilt``: the knees' ab/adduction computed from the true poses with the
   source body's anatomical frames instead of the subject's (whose thigh and shank axes run
   through the displaced hip, knee and ankle): mean ± SD over frames per knee (degrees). A
   tracker that does not know the joints reads its knee ab/adduction with such an offset.

Usage::

    python scripts/chain_bounds.py CAPTURE [CAPTURE ...]

``CAPTURE``: benchmark capture folders (``OUT/captures/<cell>``).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

PRIORS = (0.3, 0.1, 0.03, 0.01, 0.001)


def bounds(capture: Path, repository=None) -> dict:
    """The three measurements above for one capture (a dict, see the module docstring)."""
    import numpy as np
    import torch

    from torchmocap import names
    from torchmocap.body import load_repository
    from torchmocap.errors import TorchmocapError
    from torchmocap.track import functional_joints
    from torchmocap.kinematics import angles_from_poses

    for f in ("truth/segment_poses.npz", "subject.json"):
        if not (capture / f).is_file():
            raise TorchmocapError(f"{capture}: no {f}; expected a capture written by torchmocap synth")
    subject = json.loads((capture / "subject.json").read_text())
    m = re.match(r"anny_(\d+)", subject.get("model", ""))
    if not m:
        raise TorchmocapError(f"{capture / 'subject.json'}: model {subject.get('model')!r} is not a repository body")
    src = int(m.group(1))
    with np.load(capture / "truth" / "segment_poses.npz") as z:
        poses = torch.from_numpy(z["poses"]).double()
        joints = torch.from_numpy(z["joints"]).double()
        frames = torch.from_numpy(z["rest_frames"]).double()
    offsets = torch.tensor([subject["joint_offsets_m"][j] for j in names.JOINTS], dtype=torch.float64)
    q = joints - offsets
    out = {"capture": capture.name, "source": src, "offset_mm": float(offsets.norm(dim=-1).mean() * 1000)}
    out["score_true_poses_mm"] = {
        str(w): float((functional_joints(poses, q, prior_weight=w) - joints).norm(dim=-1).mean() * 1000)
        for w in PRIORS}
    repo = repository if repository is not None else load_repository()
    knees = ("left_knee", "right_knee")
    a_sub = angles_from_poses(poses, frames, knees)
    a_src = angles_from_poses(poses, repo.model(src).rest_frames.double(), knees)
    tilt = (a_src[..., 1] - a_sub[..., 1]).numpy()  # (T, 2) ab/adduction
    out["knee_adduction_tilt_deg"] = {k: {"mean": float(tilt[:, i].mean()), "sd": float(tilt[:, i].std())}
                                      for i, k in enumerate(knees)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("captures", nargs="+", type=Path, help="benchmark capture folders")
    ap.add_argument("--json", type=Path, default=None, help="also write the records here")
    args = ap.parse_args(argv)
    from torchmocap.body import load_repository

    repo = load_repository()
    recs = []
    print(f"{'capture':34s} {'offset':>7s}  SCoRE on the true poses, prior " + " / ".join(map(str, PRIORS))
          + "   knee ab/ad tilt L / R (deg)")
    for cap in args.captures:
        r = bounds(cap, repo)
        recs.append(r)
        t = r["knee_adduction_tilt_deg"]
        print(f"{r['capture'][:34]:34s} {r['offset_mm']:7.1f}  "
              + " / ".join(f"{v:.1f}" for v in r["score_true_poses_mm"].values())
              + f"   {t['left_knee']['mean']:+.1f} ± {t['left_knee']['sd']:.1f} / "
                f"{t['right_knee']['mean']:+.1f} ± {t['right_knee']['sd']:.1f}")
    if args.json:
        args.json.write_text(json.dumps(recs, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
