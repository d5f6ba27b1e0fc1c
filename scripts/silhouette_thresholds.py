"""Background-subtraction thresholds against exact masks, on the accuracy benchmark's TUNING cells.

The tuning cells of ``scripts/benchmark_accuracy.py`` (its subjects, motions, camera ring, image
size and noise presets) are rendered again with the renderer's exact masks (the noisy preset
without its segmentation blobs, which only corrupt written masks), and
:func:`torchmocap.silhouettes.subtract_background` is run on the colour frames and plates with
every combination of ``--color`` and ``--intensity`` thresholds. Per setting it prints, over all
frames and cameras:

- IoU with the exact masks (mean and minimum over the images);
- missed: exact-mask pixels the silhouette lacks, as a fraction of the exact mask. A visual hull
  does not forgive these: one camera that misses a forearm carves it away;
- extra: silhouette pixels outside the exact mask, same unit (other cameras carve these);
- worst miss: the largest missed fraction of a single image.

Usage::

    python scripts/silhouette_thresholds.py --out runs/silhouette_thresholds
    python scripts/silhouette_thresholds.py --color 0.06 0.04 --intensity 0.10 --frames 8
    python scripts/silhouette_thresholds.py --cleanup pixel      # the first landings' clean-up

Held-out subjects and motions are never rendered here.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import benchmark_accuracy as B  # noqa: E402
from torchmocap.body import load_repository  # noqa: E402
from torchmocap.capture import Capture  # noqa: E402
from torchmocap.silhouettes import PIXEL_CLEANUP, SilhouetteParams, subtract_background  # noqa: E402


def tuning_cells(frames: int, cameras: int, noises: tuple[str, ...]) -> list:
    """The benchmark's tuning cells (subjects x motions x noises) at this frame and camera count."""
    return [B.Cell(split="tuning", subject=subject, motion=motion, cameras=cameras, noise=noise,
                   joints="soft", frames=frames, size=B.DEFAULT_SIZE)
            for subject, motion, noise in itertools.product(B.TUNING_SUBJECTS, B.TUNING_MOTIONS, noises)]


def render_cells(out: Path, frames: int, cameras: int, noises: tuple[str, ...]) -> list[tuple[str, Path]]:
    """Render each tuning cell with exact masks (reused when complete); (capture name, folder)."""
    from torchmocap.cameras import ring_rig
    from torchmocap.synthetic.motions import get_motion
    from torchmocap.synthetic.synth import NoiseOptions, subject_with_own_chain, synthesize

    repo = load_repository()
    done = []
    for cell in tuning_cells(frames, cameras, noises):
        subject, motion, noise = cell.subject, cell.motion, cell.noise
        folder = out / cell.capture_name
        if not (folder / "subject.json").is_file():
            opts = dataclasses.replace(NoiseOptions.parse(B.NOISE_PRESETS[noise]), seg_blobs=0)
            subj = subject_with_own_chain(repo.model(subject).double(), B.JOINT_OFFSET_STD, seed=subject)
            rig = ring_rig(cameras, size=tuple(cell.size), **B.RIG)
            synthesize(folder, subj, get_motion(motion, frames, cell.effective_fps), rig, seed=cell.seed,
                       noise=opts, write_masks=True)
        done.append((cell.capture_name, folder))
    return done


def measure(folder: Path, params: SilhouetteParams) -> np.ndarray:
    """(images, 3) IoU, missed and extra fractions of every frame x camera of a capture."""
    cap = Capture.open(folder)
    idx = list(range(cap.num_frames))
    frames = cap.read_frames(idx)
    exact = cap.read_masks(idx)
    plate = cap.background()
    sil = subtract_background(frames, plate, params)
    inter = (sil & exact).flatten(-2).sum(-1).double()
    union = (sil | exact).flatten(-2).sum(-1).double()
    area = exact.flatten(-2).sum(-1).double().clamp(min=1)
    missed = (exact & ~sil).flatten(-2).sum(-1).double() / area
    extra = (sil & ~exact).flatten(-2).sum(-1).double() / area
    return torch.stack([inter / union.clamp(min=1), missed, extra], -1).reshape(-1, 3).numpy()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/silhouette_thresholds", help="folder of the rendered captures")
    ap.add_argument("--frames", type=int, default=12, help="frames per cell (default 12)")
    ap.add_argument("--cameras", type=int, default=8)
    ap.add_argument("--color", type=float, nargs="+", default=[0.06, 0.05, 0.04, 0.03],
                    help="color_threshold values (default 0.06 0.05 0.04 0.03)")
    ap.add_argument("--intensity", type=float, nargs="+", default=[0.10, 0.07],
                    help="intensity_threshold values (default 0.10 0.07)")
    ap.add_argument("--cleanup", choices=("default", "pixel"), default="default",
                    help="clean-up: the defaults (FIDELITY) or PIXEL_CLEANUP (the first landings')")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cells = render_cells(Path(a.out), a.frames, a.cameras, tuple(B.NOISES))
    print(f"{len(cells)} tuning captures, {a.frames} frames x {a.cameras} cameras each, in {a.out}; "
          f"clean-up: {a.cleanup}\n")
    print("| noise | intensity | color | IoU mean | IoU min | missed | extra | worst miss |")
    print("|---|---|---|---|---|---|---|---|")
    for noise in B.NOISES:
        for it, ct in itertools.product(a.intensity, a.color):
            p = SilhouetteParams(intensity_threshold=it, color_threshold=ct,
                                 shadow_color_threshold=min(SilhouetteParams().shadow_color_threshold, ct),
                                 **(PIXEL_CLEANUP if a.cleanup == "pixel" else {}))
            r = np.concatenate([measure(f, p) for name, f in cells if f"_{noise}_" in name])
            print(f"| {noise} | {it:.2f} | {ct:.2f} | {r[:, 0].mean():.4f} | {r[:, 0].min():.4f} | "
                  f"{100 * r[:, 1].mean():.2f} % | {100 * r[:, 2].mean():.2f} % | {100 * r[:, 1].max():.2f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
