"""Validation shared by the calibration core and its format readers (private).

Every check raises :class:`~dtd_runtime.errors.CalibrationError` naming the source and the value.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from dtd_runtime.errors import CalibrationError
from dtd_runtime.io.files import checked_path

#: calibration files larger than this are refused unread (they are all tiny text files)
MAX_CALIB_BYTES = 1_000_000
#: largest image side a calibration may declare, px
MAX_IMAGE_SIDE = 100_000
_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: lens model -> numbers of distortion coefficients OpenCV accepts for it
_LENS_MODELS = {"pinhole": (4, 5, 8, 12, 14), "fisheye": (4,)}


def _positive(name: str, value: Any, source: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise CalibrationError(f"{source}: {name}={value!r} is not a number") from None
    if not math.isfinite(v) or v <= 0:
        raise CalibrationError(f"{source}: {name}={v} must be positive and finite")
    return v


def _image_size(value: Any, source: str) -> tuple[int, int]:
    """(width, height) as positive ints from two finite whole numbers; :class:`CalibrationError` otherwise."""
    try:
        w, h = (float(v) for v in value)
    except (TypeError, ValueError, OverflowError):
        raise CalibrationError(f"{source}: image size {value!r} is not two numbers (width, height)") from None
    if not all(math.isfinite(v) and v == int(v) and 0 < v <= MAX_IMAGE_SIDE for v in (w, h)):
        raise CalibrationError(f"{source}: image size {w:g}x{h:g} must be whole numbers in [1, {MAX_IMAGE_SIDE}]")
    return int(w), int(h)


def _finite_matrix(name: str, value: Any, shape: tuple[int, ...] | None, source: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise CalibrationError(f"{source}: {name} is not numeric") from None
    if shape is not None:
        if arr.size != math.prod(shape):
            raise CalibrationError(f"{source}: {name} has {arr.size} values, expected shape {shape}")
        arr = arr.reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{source}: {name} contains non-finite values")
    return arr


def read_calibration_text(path: Any) -> tuple[Path, str]:
    """The text of a calibration file (at most MAX_CALIB_BYTES, UTF-8, not blank); CalibrationError otherwise."""
    p = checked_path(path, "calibration", CalibrationError)
    source = str(path)
    try:
        if p.stat().st_size > MAX_CALIB_BYTES:
            raise CalibrationError(f"{source}: {p.stat().st_size} bytes, larger than any calibration file "
                                   f"(limit {MAX_CALIB_BYTES})")
        data = p.read_bytes()
    except OSError as exc:
        raise CalibrationError(f"cannot read calibration {source!r}: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise CalibrationError(f"{source}: not a text calibration file") from None
    if not text.strip():
        raise CalibrationError(f"{source}: calibration file is empty")
    return p, text


def _distortion(name: str, D: Any, model: str, source: str) -> np.ndarray:
    """Distortion coefficients as a flat float64 array of a length OpenCV accepts for ``model``."""
    if model not in _LENS_MODELS:
        raise CalibrationError(f"{source}: distortion_model={model!r}, expected one of {', '.join(_LENS_MODELS)}")
    counts = _LENS_MODELS[model]
    D = _finite_matrix(name, D if D is not None else np.zeros(counts[0]), None, source).reshape(-1)
    if D.size not in counts:
        raise CalibrationError(f"{source}: {name} has {D.size} coefficients; the {model} model takes "
                               f"{' or '.join(map(str, counts))}")
    return D


def _rotation(name: str, R: np.ndarray, source: str) -> None:
    with np.errstate(all="ignore"):  # huge entries overflow to inf/nan, refused as "not a rotation"
        det = float(np.linalg.det(R))
        orthogonal = bool(np.all(np.abs(R @ R.T - np.eye(3)) <= 1e-3))  # [3, 3]
    if not (abs(det - 1.0) <= 1e-3 and orthogonal):
        raise CalibrationError(f"{source}: {name} is not a rotation (det={det:.4f})")
