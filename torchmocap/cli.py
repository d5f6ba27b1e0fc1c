"""The ``torchmocap`` command line.

Every sub-command reports a user error the same way: exit code 2 and one line
``torchmocap <sub-command>: error: <message>`` on stderr, without a traceback (as argparse does for
a bad option). User errors are a :class:`~torchmocap.errors.TorchmocapError` (bad input, a missing
file the code checked for) and an ``OSError`` about a named file (an output folder that does not
exist, a file that cannot be read or written). Anything else is a bug and keeps its traceback.

``run`` over a batch of captures (several ``--capture``, ``--captures-from``, or under torchrun) is
the one exception: a capture that fails is a row of ``OUT/summary.csv`` and the other captures go
on; the command then exits with 1 (:data:`torchmocap.batch.BATCH_FAILED`) and names each failure on
stderr. A user error that stops the batch before any work still exits with 2.
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

from .errors import TorchmocapError


def _cmd_demo(a: argparse.Namespace) -> int:
    from .demo import run_demo

    return run_demo(out=a.out, overwrite=a.overwrite, device=a.device, frames=a.frames, cameras=a.cameras)


def split_run_arguments(items: Sequence[str]) -> tuple[str | None, list[str]]:
    """Split ``run``'s free arguments into the config file (no ``=``) and ``key=value`` overrides.

    Raises:
        ConfigError: more than one argument without ``=``.
    """
    from .errors import ConfigError

    paths = [s for s in items if "=" not in s]
    if len(paths) > 1:
        raise ConfigError(f"expected at most one config file and key=value overrides, got {paths} "
                          "(an override needs '=', e.g. track.terms.w_joint=5)")
    return (paths[0] if paths else None), [s for s in items if "=" in s]


def _cmd_run(a: argparse.Namespace) -> int:
    from .pipeline import cli_run

    config, overrides = split_run_arguments(a.args)
    if a.subject is not None:
        overrides = [*overrides, f"body.subject={a.subject}"]
    return cli_run(config=config, captures=a.capture or [], out=a.out, overrides=overrides,
                   overwrite=a.overwrite, device=a.device, captures_from=a.captures_from, resume=a.resume)


def _cmd_subject(a: argparse.Namespace) -> int:
    from .pipeline import cli_subject

    config, overrides = split_run_arguments(a.args)
    return cli_subject(config=config, capture=a.capture, out=a.out, run_out=a.run_out, overrides=overrides,
                       overwrite=a.overwrite, device=a.device)


def _cmd_synth(a: argparse.Namespace) -> int:
    from .synthetic.synth import cli_synth

    cli_synth(a)
    return 0


def _cmd_evaluate(a: argparse.Namespace) -> int:
    from .analysis.evaluate import cli_evaluate

    return cli_evaluate(run=a.run, truth=a.truth, out=a.out)


def _cmd_calib_convert(a: argparse.Namespace) -> int:
    from .calibration import cli_calib_convert

    return cli_calib_convert(a.input, a.output)


def _cmd_calib_show(a: argparse.Namespace) -> int:
    from .calibration import cli_calib_show

    return cli_calib_show(a.input)


def _cmd_compare(a: argparse.Namespace) -> int:
    from .analysis.compare import cli_compare

    return cli_compare(a.run, a.reference, a.map, a.out, offset_s=a.offset, max_offset_s=a.max_offset,
                       align_space=a.align)


def _cmd_angles(a: argparse.Namespace) -> int:
    from .io.c3d import cli_angles

    return cli_angles(a.c3d, a.out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="torchmocap",
        description="Markerless motion capture: visual hulls and soft-joint articulated ICP.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the whole pipeline on a built-in synthetic example")
    d.add_argument("--out", default="runs/demo", help="run folder to write (default: runs/demo)")
    d.add_argument("--device", default="cpu", help="cpu or cuda")
    d.add_argument("--frames", type=int, default=None, help="number of frames (default: built-in)")
    d.add_argument("--cameras", type=int, default=None, help="number of cameras (default: built-in)")
    d.add_argument("--overwrite", action="store_true",
                   help="replace an existing, non-empty --out folder (deleted first, whole)")
    d.set_defaults(func=_cmd_demo)

    r = sub.add_parser("run", help="track a capture folder and write a run folder")
    r.add_argument("args", nargs="*", default=[], metavar="[CONFIG.yaml] [key=value ...]",
                   help="an optional config YAML (default: built-in defaults) and dotted config "
                        "overrides key=value, before or after the options")
    r.add_argument("--capture", action="append",
                   help="capture folder; repeat to process several captures with one loaded model")
    r.add_argument("--captures-from", default=None, metavar="LIST.txt",
                   help="a file listing capture folders, one a line (# comments; relative to the file)")
    r.add_argument("--out", required=True,
                   help="run folder; with several captures (or under torchrun) the folder of OUT/<capture name>/ "
                        "run folders and OUT/summary.csv")
    r.add_argument("--resume", action="store_true",
                   help="skip captures whose run folder is complete, redo the others (a run killed half-way)")
    r.add_argument("--device", default=None, help="cpu or cuda (overrides the config's device)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace an existing run folder (its old contents, evaluation/ and compare/ "
                        "included, are deleted first)")
    r.add_argument("--subject", default=None,
                   help="a subject.npz (torchmocap subject, or a run folder's): track with that body and its "
                        "joints, as they are (config key body.subject)")
    r.set_defaults(func=_cmd_run)

    sj = sub.add_parser("subject", help="fit a subject's body and joints on a calibration trial -> subject.npz")
    sj.add_argument("args", nargs="*", default=[], metavar="[CONFIG.yaml] [key=value ...]",
                    help="an optional config YAML and dotted overrides, as for run (e.g. body.stature=1.78)")
    sj.add_argument("--capture", required=True, help="the calibration trial's capture folder (a range of motion)")
    sj.add_argument("--out", required=True, help="the subject file to write (.npz)")
    sj.add_argument("--run-out", default=None,
                    help="run folder of the calibration trial (default: next to --out, <name>_run)")
    sj.add_argument("--device", default=None, help="cpu or cuda (overrides the config's device)")
    sj.add_argument("--overwrite", action="store_true", help="replace an existing --out and run folder")
    sj.set_defaults(func=_cmd_subject)

    s = sub.add_parser("synth", help="write a synthetic capture folder with ground truth")
    from .synthetic.synth import add_synth_arguments

    add_synth_arguments(s)
    s.set_defaults(func=_cmd_synth)

    e = sub.add_parser("evaluate", help="compare a run with a ground-truth joint-centre CSV")
    e.add_argument("--run", required=True)
    e.add_argument("--truth", required=True)
    e.add_argument("--out", default=None, help="folder for the evaluation report (default: RUN/evaluation)")
    e.set_defaults(func=_cmd_evaluate)

    c = sub.add_parser("calib", help="calibration tools")
    csub = c.add_subparsers(dest="calib_command", required=True)
    cc = csub.add_parser("convert", help="convert a calibration between formats (by file extension)")
    cc.add_argument("input")
    cc.add_argument("output")
    cc.set_defaults(func=_cmd_calib_convert)
    cs = csub.add_parser("show", help="print one row per camera with validity warnings")
    cs.add_argument("input")
    cs.set_defaults(func=_cmd_calib_show)

    cp = sub.add_parser("compare", help="line a run up with a marker-based C3D: sync, error table, Bland-Altman")
    cp.add_argument("--run", required=True, help="run folder")
    cp.add_argument("--reference", required=True, help="marker-based C3D (Plug-in Gait labels by default)")
    cp.add_argument("--map", default=None, help="YAML joint map (joint_centers:, angles:, sync:)")
    cp.add_argument("--out", default=None, help="output folder (default RUN/compare)")
    cp.add_argument("--offset", type=float, default=None, help="known time offset in s (skips the sync)")
    cp.add_argument("--max-offset", type=float, default=None, help="largest offset searched, s")
    cp.add_argument("--align", choices=["none", "rigid"], default="none",
                    help="rigidly register the run's joint centres onto the reference first")
    cp.set_defaults(func=_cmd_compare)

    an = sub.add_parser("angles", help="joint angles from a C3D holding Plug-in Gait segment frames")
    an.add_argument("c3d")
    an.add_argument("--out", required=True, help="angles CSV to write")
    an.set_defaults(func=_cmd_angles)
    return p


#: The exit code of a user error (argparse's own for a bad option).
USER_ERROR = 2


def user_error(args: argparse.Namespace, message: str) -> int:
    """Print ``torchmocap <sub-command>: error: <message>`` (one line) and return :data:`USER_ERROR`."""
    command = " ".join(c for c in (args.command, getattr(args, "calib_command", None)) if c)
    line = " ".join(ln.strip() for ln in message.splitlines() if ln.strip())
    print(f"torchmocap {command}: error: {line}", file=sys.stderr)
    return USER_ERROR


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    # argparse gives a sub-command's positionals only one stretch of the command line, so the
    # config and overrides of ``run`` placed after its options come back as extras: take them.
    args, extra = parser.parse_known_args(argv)
    if extra:
        if args.command not in ("run", "subject") or any(x.startswith("-") for x in extra):
            parser.error("unrecognized arguments: " + " ".join(extra))
        args.args = list(args.args) + extra
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return int(func(args) or 0)
    except TorchmocapError as e:
        return user_error(args, str(e))
    except OSError as e:
        if e.filename is None:  # not about a file the user named: keep the traceback
            raise
        return user_error(args, f"{e.filename}: {e.strerror or e}")
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
