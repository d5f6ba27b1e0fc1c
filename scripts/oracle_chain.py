"""How much of a benchmark cell's joint error is the subject's own kinematic chain?

A benchmark subject (``scripts/benchmark_accuracy.py``) is a repository body whose 14 joints were
displaced (``torchmocap.synthetic.synth.subject_with_own_chain``); the pipeline tracks a different body of
the repository, with that body's joints. This script tracks one synthetic capture twice with the
pipeline's own stages (silhouettes, hull, tracker; the same config) but with the subject's
*source* body instead of the selected one:

1. the source body with its repository joints: the right shape, the wrong chain;
2. the source body with the subject's true joints (from ``subject.json``) and the anatomical
   frames rebuilt from them by the body module's rule: the right shape and the right chain, an
   oracle no real capture has.

The gap between the two rows is the part of the error that the chain accounts for; what is left
in row 2 is the tracking itself.

Usage::

    python scripts/oracle_chain.py CAPTURE --source 57 [--config CONFIG] [KEY=VALUE ...]

``CAPTURE`` is a benchmark capture folder (``OUT/captures/<cell>``, with ``ground_truth.csv`` and
``subject.json``); ``--source`` is the repository index of the subject's body (the ``subject``
column of ``docs/accuracy.md``). Prints the mean joint-centre error and the per-joint means (mm).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    import torch

    from torchmocap import names
    from torchmocap.body.build import anatomical_frames
    from torchmocap.config import load_config
    from torchmocap.errors import TorchmocapError
    from torchmocap.io.csv import read_joint_centers_csv
    from torchmocap.pipeline import Pipeline
    from torchmocap.synthetic.synth import copy_model, pseudo_landmarks
    from torchmocap.utils import torch_threads

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("capture", help="a benchmark capture folder (ground_truth.csv, subject.json)")
    ap.add_argument("--source", type=int, required=True, help="repository index of the subject's body")
    ap.add_argument("--config", default=str(ROOT / "torchmocap" / "configs" / "demo.yaml"),
                    help="pipeline YAML (default: the benchmark's, the package's demo.yaml)")
    ap.add_argument("overrides", nargs="*", help="KEY=VALUE config overrides")
    args = ap.parse_args(argv)
    cap = Path(args.capture)
    for f in ("ground_truth.csv", "subject.json"):
        if not (cap / f).is_file():
            raise TorchmocapError(f"{cap}: no {f}; expected a capture written by torchmocap synth")
    cfg = load_config(args.config, ["silhouettes.method=plate", "output.overlays=false", "output.plots=false"]
                      + list(args.overrides))
    with torch_threads(1):
        p = Pipeline(cfg, progress=False)
        capture = p.open_capture(cap)
        hulls = p.hulls(capture, p.frame_indices(capture))
        truth, _, jn = read_joint_centers_csv(cap / "ground_truth.csv")
        truth = torch.as_tensor(truth[:, [jn.index(j) for j in names.JOINTS]], dtype=torch.float64)
        subject = json.loads((cap / "subject.json").read_text())
        src = p.repository.model(args.source)
        true_joints = torch.tensor([subject["rest_joints"][j] for j in names.JOINTS], dtype=torch.float64)
        true_joints = true_joints.to(src.joints)
        lm = {k: v[None] for k, v in pseudo_landmarks(src).items()}
        frames = anatomical_frames(true_joints[None], lm)[0].to(src.rest_frames)
        oracle = copy_model(src, joints=true_joints, rest_frames=frames, name=f"{src.name}+true_chain")
        off = (src.joints.double() - true_joints.double()).norm(dim=-1) * 1000
        print(f"{cap.name}: subject joints vs source joints: mean {off.mean():.1f} mm")
        print("row".ljust(34) + "mean  " + " ".join(f"{j[:1]}{j.split('_')[-1][:4]:>4}" for j in names.JOINTS))
        for label, model in (("source body, repository joints", src), ("source body, subject's joints", oracle)):
            res = p.track(model, hulls, capture.rig)
            err = (res.joint_centers.double() - truth[: res.joint_centers.shape[0]]).norm(dim=-1) * 1000
            per = err.mean(0)
            print(f"{label:<34}{err.mean():5.1f} " + " ".join(f"{x:5.0f}" for x in per))
    return 0


if __name__ == "__main__":
    sys.exit(main())
