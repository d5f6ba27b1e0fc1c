"""Small helpers shared by several stages."""
from __future__ import annotations

import contextlib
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
