"""Small helpers shared by several stages."""
from __future__ import annotations

import contextlib
import math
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
