"""Error types and input checks shared by every stage.

User-facing errors derive from :class:`TorchmocapError`. Their message names the file, the
camera or the frame, what was expected and what arrived, so that the command-line interface can
print one line and exit without a traceback.
"""
from __future__ import annotations

from typing import Sequence

import torch


class TorchmocapError(Exception):
    """Base class of every error caused by user input (bad files, bad options)."""


class CalibrationError(TorchmocapError):
    """A calibration file is unreadable or holds an invalid camera."""


class CaptureError(TorchmocapError):
    """A capture folder is malformed: missing media, unreadable or truncated videos."""


class ConfigError(TorchmocapError):
    """A configuration key or value is invalid."""


class MissingExtraError(TorchmocapError, ImportError):
    """An optional dependency (a pip extra) is not installed; the message names the pip command."""


class ShapeError(ValueError):
    """A tensor has the wrong shape."""


def check_shape(x: torch.Tensor, shape: Sequence[str], name: str = "tensor") -> None:
    """Check that ``x`` has the shape described by ``shape``.

    Args:
        x: the tensor to check.
        shape: one entry per dimension; a digit string must match exactly, any other string is
            a free dimension. A leading ``"*"`` admits any number of leading dimensions.
        name: the argument's name, used in the message.

    Raises:
        ShapeError: naming the argument, the expected and the actual shape.
    """
    dims = list(shape)
    actual = tuple(x.shape)
    if dims and dims[0] == "*":
        dims = dims[1:]
        ok = x.dim() >= len(dims)
        tail = actual[len(actual) - len(dims):] if ok else actual
    else:
        ok = x.dim() == len(dims)
        tail = actual
    if ok:
        for d, a in zip(dims, tail):
            if d.isdigit() and int(d) != a:
                ok = False
                break
    if not ok:
        raise ShapeError(f"{name}: expected shape ({', '.join(shape)}), got {tuple(actual)}")
