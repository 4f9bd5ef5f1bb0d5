"""dtd-runtime: Dusk Till Dawn stereo depth on CPU with numpy, onnxruntime and OpenCV.

This package never imports torch.
"""

from __future__ import annotations

import logging

from dtd_runtime.errors import (
    CalibrationError,
    DTDError,
    InputError,
    ModelError,
    OutputError,
    UsageError,
)

from dtd_runtime._version import __version__

logging.getLogger(__name__).addHandler(logging.NullHandler())

_LAZY = {
    "StereoDepth": "dtd_runtime.stereo",
    "StereoResult": "dtd_runtime.stereo",
    "StereoCalibration": "dtd_runtime.calibration",
    "StereoStream": "dtd_runtime.stream",
}


def __getattr__(name: str):
    """``from dtd_runtime import StereoDepth`` without importing OpenCV at ``import dtd_runtime``."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'dtd_runtime' has no attribute {name!r}")


__all__ = [
    "__version__",
    "StereoDepth",
    "StereoResult",
    "StereoCalibration",
    "StereoStream",
    "DTDError",
    "UsageError",
    "InputError",
    "CalibrationError",
    "ModelError",
    "OutputError",
]
