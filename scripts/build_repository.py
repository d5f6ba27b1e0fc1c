"""Rebuild ``torchmocap/data/repository.npz`` from anny (needs ``pip install anny``).

Usage:
    python scripts/build_repository.py [--out torchmocap/data/repository.npz] [--cache DIR]
        [--batch 16] [--upper-arm-ratio 0.186]
    python scripts/build_repository.py --figure [--ansur ../shared/data/anthropometry]
        [--figure-out PNG]  (Figure 2 only, from the existing artefact; no anny needed)
    python scripts/build_repository.py --shape-space [--samples 600] [--components 60]
        (the shape space torchmocap/data/shape_space.npz, over the existing repository's topology)

``--upper-arm-ratio R`` calibrates every model's upper arm with anny's ``measure-upperarm-length``
local change so that shoulder->elbow = R x stature (0.186: Drillis & Contini / Winter); the
value is stored per model as the phenotype column ``upperarm_length``. Default: off (anny's
own arms, today's artefact).

The first run builds anny's cache (~75 s, ~0.8 GB; ``--cache`` or ``ANNY_CACHE_DIR`` moves it).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchmocap.body.ansur import plot_figure2  # noqa: E402
from torchmocap.body.build import build_repository  # noqa: E402
from torchmocap.body.repository import load_repository  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "torchmocap" / "data" / "repository.npz")
    parser.add_argument("--cache", type=Path, default=None, help="anny cache directory")
    parser.add_argument("--batch", type=int, default=16, help="phenotypes per anny call")
    parser.add_argument("--figure", action="store_true",
                        help="only draw Figure 2 (--figure-out) from the artefact")
    parser.add_argument("--figure-out", type=Path,
                        default=ROOT / "docs" / "figures" / "fig2_upper_arm.png",
                        help="where --figure writes the PNG")
    parser.add_argument("--upper-arm-ratio", type=float, default=None,
                        help="calibrate shoulder->elbow to this fraction of stature "
                             "(e.g. 0.186, Drillis & Contini / Winter); default: off")
    parser.add_argument("--ansur", type=Path,
                        default=ROOT.parent / "shared" / "data" / "anthropometry")
    parser.add_argument("--shape-space", action="store_true",
                        help="write torchmocap/data/shape_space.npz (a PCA over random anny bodies and the "
                             "repository's) instead of the repository")
    parser.add_argument("--samples", type=int, default=600, help="random bodies of the shape space")
    parser.add_argument("--components", type=int, default=60, help="components the shape space keeps")
    args = parser.parse_args(argv)
    if args.shape_space:
        from torchmocap.body.build import build_shape_space

        out = ROOT / "torchmocap" / "data" / "shape_space.npz"
        info = build_shape_space(out, samples=args.samples, components=args.components,
                                 repository=load_repository(args.out), cache_dir=args.cache, batch_size=args.batch)
        print(f"wrote {out}: {info['models']} bodies, {info['components']} components "
              f"({100 * info['explained']:.4f} % of the variance), vertex RMS {info['rms_mm']:.2f} mm, "
              f"{info['bytes'] / 1e6:.2f} MB, {info['build_s']:.0f} s")
        return 0
    if args.figure:
        out = args.figure_out
        res = plot_figure2(load_repository(args.out), args.ansur, out)
        for sex, r in res.items():
            for kind, t in r.items():
                print(f"{sex:6s} {kind:13s}: repo slope {t['repo_slope']:.3f}, ANSUR slope "
                      f"{t['pop_slope']:.3f}, trend - regression {t['z'].min():+.2f}..."
                      f"{t['z'].max():+.2f} residual SD (SD {t['resid_sd_mm']:.1f} mm), "
                      f"{t['repo_mm'][0] - t['pop_mm'][0]:+.0f}..."
                      f"{t['repo_mm'][-1] - t['pop_mm'][-1]:+.0f} mm")
        print(f"wrote {out}")
        return 0
    info = build_repository(args.out, cache_dir=args.cache, batch_size=args.batch,
                            upper_arm_ratio=args.upper_arm_ratio)
    print(f"wrote {args.out}: {info['models']} models, {info['bytes'] / 1e6:.2f} MB, "
          f"anny load {info['load_s']:.1f} s, build {info['build_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
