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

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = [
    "__version__",
    "DTDError",
    "UsageError",
    "InputError",
    "CalibrationError",
    "ModelError",
    "OutputError",
]
