"""Many captures in one command, in one process or shared over torchrun's processes.

``torchmocap run --capture A --capture B ... --out OUT`` (or ``--captures-from LIST.txt``) writes
one run folder per capture, ``OUT/<capture folder name>/``, and ``OUT/summary.csv`` with one row
per capture. Under ``torchrun`` (``WORLD_SIZE`` > 1) each process, a *rank*, takes its share of the
captures (:func:`assign_captures`: deterministic, balanced by frame count) on its own device
(``cuda:LOCAL_RANK``, or the CPU); rank 0 gathers every rank's rows and writes the summary::

    torchrun --standalone --nproc_per_node=2 -m torchmocap run --captures-from trials.txt --out OUT

What a batch user can rely on:

- the whole plan is checked before any work starts: every capture folder exists, no two captures
  share a run-folder name, and no run folder is overwritten without ``--overwrite`` or ``--resume``;
- one capture failing does not stop the others: its row says ``failed`` with the reason, and the
  command exits with :data:`BATCH_FAILED` at the end;
- ``--resume`` skips a capture whose run folder is complete (its
  :data:`~torchmocap.outputs.RUN_COMPLETE` marker, written last) and redoes every other, so a run
  killed half-way is redone, not skipped;
- a capture's results do not depend on the rank or the order it ran in (the pipeline keeps no state
  between captures but the loaded body repository).

The process group is only used to gather the summary rows at the end (gloo, also between GPU
processes: no tensor crosses it), with a long timeout (:data:`TIMEOUT_ENV`), since the first rank
to finish waits there for the last.
"""
from __future__ import annotations

import csv
import datetime
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from .errors import ConfigError, TorchmocapError

SUMMARY_FILE = "summary.csv"
SUMMARY_COLUMNS = ("capture", "status", "frames", "flagged_frames", "mean_iou", "seconds", "rank", "error")

#: Exit code of a batch in which at least one capture failed (the others were still run). A user
#: error that stops the command before any work (a missing capture folder, two captures with one
#: name) keeps the CLI's exit code 2.
BATCH_FAILED = 1

#: Environment variable: seconds the ranks wait for each other at the end (default one week).
TIMEOUT_ENV = "TORCHMOCAP_DIST_TIMEOUT"
DEFAULT_TIMEOUT_S = 7 * 24 * 3600


@dataclass(frozen=True)
class DistEnv:
    """This process's place among torchrun's processes (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @classmethod
    def from_env(cls, environ=None) -> "DistEnv":
        env = os.environ if environ is None else environ
        try:
            world = int(env.get("WORLD_SIZE", "1"))
            rank = int(env.get("RANK", "0"))
            local = int(env.get("LOCAL_RANK", str(rank)))
        except ValueError as e:
            raise ConfigError(f"RANK / WORLD_SIZE / LOCAL_RANK must be integers (torchrun sets them): {e}") from None
        if world < 1 or not 0 <= rank < world or local < 0:
            raise ConfigError(f"inconsistent torchrun environment: RANK={rank}, WORLD_SIZE={world}, "
                              f"LOCAL_RANK={local}")
        return cls(rank=rank, world_size=world, local_rank=local)

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def read_capture_list(path: str | Path) -> list[Path]:
    """The capture folders listed in ``path``: one a line; blank lines and ``#`` comments skipped.

    A relative path is taken relative to the list file's folder, so a list works from any working
    directory.

    Raises:
        TorchmocapError: the file cannot be read, lists nothing, or lists a folder that does not
            exist (named with its line number).
    """
    path = Path(path)
    if not path.is_file():
        raise TorchmocapError(f"--captures-from {path}: file not found")
    out: list[Path] = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        item = line.split("#", 1)[0].strip()
        if not item:
            continue
        p = Path(item).expanduser()
        p = p if p.is_absolute() else path.parent / p
        if not p.is_dir():
            raise TorchmocapError(f"{path}, line {n}: capture folder not found: {item}")
        out.append(p)
    if not out:
        raise TorchmocapError(f"--captures-from {path}: lists no capture folder")
    return out


def run_folder_names(captures: Sequence[str | Path]) -> list[str]:
    """``OUT/<name>`` for each capture: its folder's name.

    Raises:
        TorchmocapError: two captures share a name (both named), or one is listed twice.
    """
    seen: dict[str, Path] = {}
    names = []
    for c in captures:
        p = Path(c)
        name = p.resolve().name if p.name in ("", ".", "..") else p.name
        if name in seen:
            same = seen[name].resolve() == p.resolve()
            raise TorchmocapError(
                f"{seen[name]} is listed twice" if same else
                f"captures {seen[name]} and {p} would both write the run folder OUT/{name}: rename one of the "
                "capture folders or run them into different --out folders")
        seen[name] = p
        names.append(name)
    return names


def assign_captures(frames: Sequence[int], world_size: int) -> list[list[int]]:
    """Share captures of ``frames`` frames each among ``world_size`` ranks, balanced by frame count.

    Longest first, each to the rank with the fewest frames so far (the lowest rank on a tie): the
    greedy LPT schedule, within 4/3 of the best makespan. The result depends on the frame counts
    alone, so every rank computes the same plan without talking to the others.

    Returns:
        per rank, the capture indices it runs, in the order given.
    """
    if world_size < 1:
        raise ValueError("world_size must be >= 1")
    load = [0] * world_size
    share: list[list[int]] = [[] for _ in range(world_size)]
    for i in sorted(range(len(frames)), key=lambda i: (-int(frames[i]), i)):
        r = min(range(world_size), key=lambda r: (load[r], r))
        share[r].append(i)
        load[r] += int(frames[i])
    return [sorted(s) for s in share]


def planned_frames(pipeline, capture: str | Path) -> int:
    """Frames a run of ``capture`` will process (for balancing); 1 when the capture cannot be opened
    (its run will fail and say why)."""
    try:
        return max(1, len(pipeline.frame_indices(pipeline.open_capture(capture))))
    except Exception:  # noqa: BLE001 - reported by the capture's own run
        return 1


def write_summary(path: str | Path, rows: Sequence[dict[str, Any]]) -> None:
    """Write ``summary.csv``: :data:`SUMMARY_COLUMNS`, one row per capture."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SUMMARY_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else
                            f"{r[k]:.4f}" if k == "mean_iou" else
                            f"{r[k]:.1f}" if k == "seconds" else r[k]) for k in SUMMARY_COLUMNS})
    os.replace(tmp, path)


def read_summary(path: str | Path) -> list[dict[str, str]]:
    """The rows of a ``summary.csv`` (strings, as written)."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def device_for_rank(device: str, env: DistEnv) -> str:
    """``cuda`` (or ``cuda:K``) is ``cuda:LOCAL_RANK`` under torchrun; the CPU stays the CPU."""
    if not env.distributed or not device.startswith("cuda"):
        return device
    import torch

    n = torch.cuda.device_count()
    if env.local_rank >= n:
        raise ConfigError(f"rank {env.rank} has LOCAL_RANK {env.local_rank} but this node has {n} CUDA "
                          "device(s): use --nproc_per_node <= the GPU count, or device=cpu")
    return f"cuda:{env.local_rank}"


def _init_group(env: DistEnv) -> bool:
    """Join torchrun's process group (gloo) if this process is one of several; True if this call
    joined it (and so must leave it: a gloo group left alive aborts the process at exit)."""
    import torch.distributed as dist

    if not env.distributed or dist.is_initialized():
        return False
    timeout = float(os.environ.get(TIMEOUT_ENV, DEFAULT_TIMEOUT_S))
    dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=timeout))
    return True


def _gather_rows(env: DistEnv, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every rank's rows, on every rank."""
    if not env.distributed:
        return rows
    import torch.distributed as dist

    parts: list[Any] = [None] * env.world_size
    dist.all_gather_object(parts, rows)
    return [r for part in parts for r in part]


def _row(capture, status: str, rank: int, frames=None, flagged=None, iou=None, seconds=None, error=None):
    return {"capture": str(capture), "status": status, "frames": frames, "flagged_frames": flagged,
            "mean_iou": iou, "seconds": seconds, "rank": rank, "error": error}


def _error_text(e: BaseException) -> str:
    msg = " ".join(ln.strip() for ln in str(e).splitlines() if ln.strip())
    if isinstance(e, TorchmocapError):
        return msg
    if isinstance(e, OSError) and e.filename is not None:
        return f"{e.filename}: {e.strerror or e}"
    return f"{type(e).__name__}: {msg} (a bug: the traceback is on stderr)"


def run_many(pipeline, captures: Sequence[str | Path], out: str | Path, overwrite: bool = False,
             resume: bool = False, env: DistEnv | None = None, print_summaries: bool = True) -> list[dict[str, Any]]:
    """Run ``captures`` into ``out/<name>/``, this rank's share of them, and write ``out/summary.csv``
    (rank 0). See the module docstring for what it guarantees.

    Args:
        pipeline: the :class:`~torchmocap.pipeline.Pipeline` (on this rank's device).
        captures: capture folders (checked to exist).
        out: the batch's output folder.
        overwrite: replace run folders that exist.
        resume: skip captures whose run folder is complete; redo the others.
        env: this process's rank (default: from the environment).
        print_summaries: print each finished capture's summary.

    Returns:
        every capture's summary row (:data:`SUMMARY_COLUMNS`), in the order given, on every rank.

    Raises:
        TorchmocapError: the plan is wrong (names, existing runs); raised before any work.
    """
    from .outputs import RUN_MARKERS

    env = env or DistEnv.from_env()
    if overwrite and resume:
        raise ConfigError("--overwrite and --resume exclude each other: --resume keeps complete run folders")
    out = Path(out)
    names = run_folder_names(captures)
    folders = [out / n for n in names]
    if not overwrite and not resume:
        held = [str(f) for f in folders if f.is_dir() and any((f / m).exists() for m in RUN_MARKERS)]
        if held:
            raise TorchmocapError(f"{len(held)} run folder(s) exist: {', '.join(held[:3])}"
                                  f"{' ...' if len(held) > 3 else ''}; pass --resume to keep the complete ones "
                                  "and redo the rest, or --overwrite to redo all")
    frames = [planned_frames(pipeline, c) for c in captures]
    mine = assign_captures(frames, env.world_size)[env.rank]
    out.mkdir(parents=True, exist_ok=True)  # every rank: a failed capture removes only its own folder
    joined = _init_group(env)
    try:
        rows = _run_share(pipeline, captures, folders, names, frames, mine, overwrite, resume, env, print_summaries)
        rows = _gather_rows(env, rows)
        order = {str(c): k for k, c in enumerate(captures)}
        rows.sort(key=lambda r: order[r["capture"]])
        if env.rank == 0:
            write_summary(out / SUMMARY_FILE, rows)
        if joined:
            import torch.distributed as dist

            dist.barrier()  # no rank exits (and has torchrun stop the others) before the summary is written
    finally:
        if joined:
            import torch.distributed as dist

            dist.destroy_process_group()
    return rows


def _run_share(pipeline, captures, folders, names, frames, mine, overwrite, resume, env, print_summaries):
    """This rank's captures, one after another: its summary rows."""
    from tqdm.auto import tqdm

    from .outputs import print_summary, read_run_complete, run_record

    desc = f"rank {env.rank}/{env.world_size}" if env.distributed else "captures"
    bar = tqdm(total=sum(frames[i] for i in mine), desc=desc, unit="frame", position=env.rank,
               file=sys.stderr, dynamic_ncols=True, disable=len(captures) < 2 and not env.distributed)
    rows: list[dict[str, Any]] = []
    for i in mine:
        cap, folder = captures[i], folders[i]
        bar.set_postfix_str(names[i])
        done = read_run_complete(folder) if resume else None
        if done is not None:
            rows.append(_row(cap, "skipped", env.rank, done.get("frames"), done.get("flagged_frames"),
                             done.get("mean_iou"), done.get("seconds")))
            bar.update(frames[i])
            continue
        t0 = time.perf_counter()
        try:
            res = pipeline.run(cap, folder, overwrite=overwrite or resume)
        except KeyboardInterrupt:
            raise
        except Exception as e:  # noqa: BLE001 - one capture's failure is its row, not the batch's end
            if not isinstance(e, (TorchmocapError, OSError)):
                traceback.print_exc(file=sys.stderr)
            msg = _error_text(e)
            print(f"torchmocap run: {cap}: failed: {msg}", file=sys.stderr, flush=True)
            rows.append(_row(cap, "failed", env.rank, frames=None, seconds=round(time.perf_counter() - t0, 3),
                             error=msg))
        else:
            rec = run_record(res, time.perf_counter() - t0)
            rows.append(_row(cap, "ok", env.rank, rec["frames"], rec["flagged_frames"], rec["mean_iou"],
                             rec["seconds"]))
            if print_summaries:
                import contextlib
                import io

                buf = io.StringIO()
                with contextlib.redirect_stdout(buf):
                    print_summary(res)
                sys.stdout.write(buf.getvalue() + "\n")  # one write: ranks do not interleave lines
                sys.stdout.flush()
        bar.update(frames[i])
    bar.close()
    return rows


def summary_line(rows: Sequence[dict[str, Any]], out: str | Path) -> str:
    """One line for the end of a batch: how many captures were ok, skipped and failed."""
    n = {s: sum(r["status"] == s for r in rows) for s in ("ok", "skipped", "failed")}
    ranks = len({r["rank"] for r in rows})
    return (f"torchmocap run: {len(rows)} captures on {ranks} rank(s): {n['ok']} ok, {n['skipped']} skipped, "
            f"{n['failed']} failed -> {Path(out) / SUMMARY_FILE}")
