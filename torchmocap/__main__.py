"""``python -m torchmocap``: the ``torchmocap`` command (so that ``torchrun -m torchmocap run ...`` works)."""
import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
