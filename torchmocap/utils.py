"""Small helpers shared by several stages."""
from __future__ import annotations

import contextlib
import math
import shutil
from pathlib import Path
from typing import Iterator

import torch


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run a block with ``torch.set_num_threads(n)`` and restore the previous count.

    The rasteriser and the per-frame loops issue many small tensor operations; on a CPU whose cores
    are busy, intra-op threads then cost far more than they give (measured 5-25x slower with two
    threads on a loaded 2-core machine). ``n=None`` leaves the setting alone.
    """
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def fresh_folder(path: str | Path, overwrite: bool, option: str = "--out") -> Path:
    """Make ``path`` an empty folder to write a new output into (``synth``, ``demo``).

    An existing non-empty folder is refused unless ``overwrite``, which deletes it whole first, so
    that nothing of an earlier output (other cameras, more frames, an old evaluation) is left mixed
    with the new one.

    Raises:
        TorchmocapError: ``path`` is a file; it is a non-empty folder and ``overwrite`` is off; or
            ``overwrite`` would delete the current working directory or a folder above it.
    """
    path = check_fresh_folder(path, overwrite, option)
    if path.is_dir() and any(path.iterdir()):
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)
    return path


def check_fresh_folder(path: str | Path, overwrite: bool, option: str = "--out") -> Path:
    """The checks of :func:`fresh_folder` without touching anything (to refuse before a long job).

    Raises:
        TorchmocapError: as :func:`fresh_folder`.
    """
    from .errors import TorchmocapError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise TorchmocapError(f"{option} {path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()):
        if not overwrite:
            raise TorchmocapError(f"{option} {path} is not empty; choose another {option} or pass --overwrite "
                                  "(which deletes the folder first)")
        here, target = Path.cwd().resolve(), path.resolve()
        if here == target or target in here.parents:
            raise TorchmocapError(f"{option} {path} holds the current folder; refusing to delete it")
    return path


def smallest_rotation(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """The smallest rotations (..., 3, 3) turning directions u (..., 3) onto directions v (..., 3).

    Parallel directions give the identity; opposite ones a half turn about an axis normal to u.
    """
    import roma

    u = torch.nn.functional.normalize(u, dim=-1)
    v = torch.nn.functional.normalize(v, dim=-1)
    ax = torch.linalg.cross(u, v, dim=-1)
    s = ax.norm(dim=-1, keepdim=True)
    c = (u * v).sum(-1, keepdim=True).clamp(-1.0, 1.0)
    ex = torch.zeros_like(u)
    ex[..., 0] = 1.0
    ey = torch.zeros_like(u)
    ey[..., 1] = 1.0
    p = torch.linalg.cross(u, ex, dim=-1)
    p = torch.where(p.norm(dim=-1, keepdim=True) < 1e-6, torch.linalg.cross(u, ey, dim=-1), p)
    degenerate = s < 1e-9
    axis = torch.where(degenerate, torch.nn.functional.normalize(p, dim=-1), ax / s.clamp_min(1e-30))
    angle = torch.where(degenerate, torch.where(c > 0, torch.zeros_like(c), torch.full_like(c, math.pi)),
                        torch.atan2(s, c))
    return roma.rotvec_to_rotmat(axis * angle)
