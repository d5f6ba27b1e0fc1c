"""``torchmocap demo``: the whole pipeline on a built-in synthetic example, compared with its truth.

The example needs no extra: a subject is taken from the shipped body repository and given its own
kinematic chain (joint centres displaced by 1.5 cm, so that no repository model matches it
exactly), it walks (the procedural gait) in front of a ring of cameras, and
:func:`torchmocap.synthetic.synth.synthesize` renders shaded colour frames over a textured background plus
the empty plates. The pipeline then runs from the colour frames on: background subtraction,
carving, model selection by stature and volume, soft-joint ICP, kinematics, the run folder.
The summary compares the joint centres and knee angles with the subject's known truth.
"""
from __future__ import annotations

import time
from pathlib import Path

from .config import load_config

#: The built-in example: repository subject, frames, cameras, image size, fps.
DEMO_SUBJECT = 57
DEMO_FRAMES = 24
DEMO_CAMERAS = 8
DEMO_SIZE = (480, 360)
DEMO_FPS = 30.0


def run_demo(out: str | Path = "runs/demo", overwrite: bool = False, device: str = "cpu",
             frames: int | None = None, cameras: int | None = None, subject: int = DEMO_SUBJECT,
             motion: str = "gait", seed: int = 0, overrides: tuple[str, ...] = ()) -> int:
    """Synthesise the example into ``out/capture``, track it into ``out``, print a summary.

    Raises:
        TorchmocapError: ``out`` exists and is not empty and ``overwrite`` is off (with it, ``out``
            is deleted whole first); ``frames`` < 1 or ``cameras`` < 2.
    """
    from .errors import ConfigError
    from .utils import fresh_folder

    if frames is not None and frames < 1:
        raise ConfigError(f"--frames: expected at least 1, got {frames}")
    if cameras is not None and cameras < 2:
        raise ConfigError(f"--cameras: expected at least 2 (the hull needs two views), got {cameras}")
    fresh_folder(out, overwrite)
    from .body import load_repository
    from .cameras import ring_rig
    from .synthetic.motions import get_motion
    from .outputs import print_summary
    from .pipeline import Pipeline
    from .synthetic.synth import NoiseOptions, subject_with_own_chain, synthesize

    out = Path(out)
    T = DEMO_FRAMES if frames is None else frames
    C = DEMO_CAMERAS if cameras is None else cameras
    t0 = time.perf_counter()
    repo = load_repository()
    truth_model = subject_with_own_chain(repo.model(subject).double(), 0.015, seed=seed)
    rig = ring_rig(C, radius=4.0, height=1.6, target_height=0.9, size=DEMO_SIZE)
    cap = out / "capture"
    print(f"torchmocap demo: rendering subject {truth_model.name} ({float(truth_model.stature):.2f} m) walking, "
          f"{T} frames x {C} cameras at {DEMO_SIZE[0]}x{DEMO_SIZE[1]} -> {cap}")
    from .utils import torch_threads

    with torch_threads(1):
        synthesize(cap, truth_model, get_motion(motion, T, DEMO_FPS), rig, seed=seed,
                   noise=NoiseOptions(sensor_sigma=1.0), write_masks=False, progress=True)
    t_synth = time.perf_counter() - t0
    cfg_path = Path(__file__).resolve().parent / "configs" / "demo.yaml"
    cfg = load_config(cfg_path if cfg_path.is_file() else None, [f"device={device}", *overrides])
    pipe = Pipeline(cfg, repository=repo)
    res = pipe.run(cap, out, truth=cap / "ground_truth.csv")  # out was emptied above
    res.report["timings_s"]["synthesis"] = t_synth
    print_summary(res)
    print(f"  run folder     : {out} (report.md, overlays/, joint_centers.csv, angles.csv, ...)")
    return 0
