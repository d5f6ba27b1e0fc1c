"""Running the ``torchmocap`` command as a user does: through the installed console script."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path


def torchmocap() -> list[str]:
    """The installed ``torchmocap`` console script (or the module, when it is not installed)."""
    exe = shutil.which("torchmocap") or str(Path(sys.executable).parent / "torchmocap")
    return [exe] if Path(exe).is_file() else [sys.executable, "-m", "torchmocap.cli"]


def run_torchmocap(*args, cwd: str | Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """``torchmocap ARGS...`` in a subprocess, its stdout and stderr captured as text.

    One intra-op torch thread (``OMP_NUM_THREADS=1``), as the pipeline tests run: several times faster
    than two on a loaded 2-core machine (see :func:`torchmocap.utils.torch_threads`).
    """
    import os

    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.run([*torchmocap(), *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=timeout)
