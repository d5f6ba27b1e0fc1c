"""torchmocap: markerless human motion capture with visual hulls and soft-joint articulated ICP.

The stages (one module each) are: :mod:`~torchmocap.cameras` and :mod:`~torchmocap.calibration`,
:mod:`~torchmocap.capture`, :mod:`~torchmocap.silhouettes`, :mod:`~torchmocap.hull`,
:mod:`~torchmocap.body`, :mod:`~torchmocap.track`, :mod:`~torchmocap.kinematics` and
:mod:`~torchmocap.io`; :class:`~torchmocap.pipeline.Pipeline` chains them.
"""
from .cameras import CameraRig, ring_rig
from .errors import CalibrationError, CaptureError, ConfigError, TorchmocapError
from .names import JOINTS, SEGMENTS

__version__ = "0.1.0"

__all__ = [
    "CameraRig",
    "ring_rig",
    "TorchmocapError",
    "CalibrationError",
    "CaptureError",
    "ConfigError",
    "JOINTS",
    "SEGMENTS",
    "__version__",
]


def __getattr__(name: str):  # lazy: keep `import torchmocap` light
    if name == "Pipeline":
        from .pipeline import Pipeline

        return Pipeline
    raise AttributeError(name)
