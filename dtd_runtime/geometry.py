"""Disparity <-> depth, and disparity under image resizing.

Disparity everywhere in the runtime is float32 pixels, positive,
left-referenced (a left pixel at x matches the right pixel at x - d).
Depth is float32 metres along the rectified left optical axis, 0 where invalid:

    Z = fx * B / (d + doffs)            d = fx * B / Z - doffs

with ``doffs`` the difference of the principal points (``cx_right - cx_left``,
0 for rectification with zero disparity at infinity, non-zero for Middlebury).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from dtd_runtime.errors import CalibrationError, InputError


def _number(name: str, value: object) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise CalibrationError(f"{name}={value!r} is not a number") from None


def _array(name: str, value: object) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a numeric array, got {type(value).__name__}") from None


def _check_rig(focal_px: float, baseline_m: float, doffs: float) -> tuple[float, float, float]:
    values = []
    for name, v in (("focal length", focal_px), ("baseline", baseline_m)):
        v = _number(name, v)
        if not math.isfinite(v) or v <= 0:
            raise CalibrationError(f"{name}={v} must be positive and finite")
        values.append(v)
    doffs = _number("doffs", doffs)
    if not math.isfinite(doffs):
        raise CalibrationError(f"doffs={doffs} must be finite")
    return values[0], values[1], doffs


def disparity_to_depth(disp: np.ndarray, focal_px: float, baseline_m: float, doffs: float = 0.0,
                       eps: float = 1e-6) -> np.ndarray:
    """Depth in metres (float32, same shape) from disparity in pixels.

    0 where ``disp <= eps``, where ``disp`` is not finite, or where
    ``disp + doffs <= eps``; never divides by zero.
    """
    f, b, doffs = _check_rig(focal_px, baseline_m, doffs)
    d = _array("disparity", disp)
    valid = np.isfinite(d) & (d > eps) & (d + doffs > eps)
    depth = np.zeros(d.shape, np.float32)
    depth[valid] = (f * b / (d[valid] + doffs)).astype(np.float32)
    return depth


def depth_to_disparity(depth: np.ndarray, focal_px: float, baseline_m: float, doffs: float = 0.0,
                       eps: float = 1e-6) -> np.ndarray:
    """Disparity in pixels (float32) from depth in metres; 0 where depth is invalid (<= eps, non-finite)."""
    f, b, doffs = _check_rig(focal_px, baseline_m, doffs)
    z = _array("depth", depth)
    valid = np.isfinite(z) & (z > eps)
    disp = np.zeros(z.shape, np.float32)
    disp[valid] = np.maximum(f * b / z[valid] - doffs, 0.0).astype(np.float32)
    return disp


def disparity_scale(from_width: int, to_width: int) -> float:
    """Factor turning a disparity measured on an image of ``from_width`` into one on ``to_width``.

    A disparity computed on an image resized from width W0 to W1 is
    multiplied by W0 / W1 (``disparity_scale(W1, W0)``) to refer to the original.
    """
    if not all(isinstance(v, (int, float, np.integer, np.floating)) for v in (from_width, to_width)) \
            or not from_width > 0 or not to_width > 0:
        raise InputError(f"image widths must be positive, got {from_width} and {to_width}")
    return float(to_width) / float(from_width)


def resize_disparity(disp: np.ndarray, valid: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Resize a disparity map of shape (h, w) to ``size`` = (W, H), rescaling its values by W / w.

    Interpolation is normalised over valid pixels (bilinear of d*valid divided
    by bilinear of valid), so invalid pixels never leak into valid ones; a
    pixel is valid where more than half of its interpolation weight is.
    Returns (float32 disparity with 0 where invalid, bool mask).
    """
    d = _array("disparity", disp).astype(np.float32)
    if d.ndim != 2 or np.shape(valid) != d.shape:
        raise InputError(f"disparity {d.shape} and mask {np.shape(valid)} must be (H, W) arrays of the same shape")
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InputError(f"size={size!r}, expected (width, height)") from None
    if w <= 0 or h <= 0 or d.size == 0:
        raise InputError(f"cannot resize a {d.shape[1]}x{d.shape[0]} disparity to {w}x{h}")
    m = np.asarray(valid, bool) & np.isfinite(d)
    if (d.shape[1], d.shape[0]) == (w, h):
        return np.where(m, d, 0).astype(np.float32), m
    interp = cv2.INTER_LINEAR
    num = cv2.resize(np.where(m, d, 0).astype(np.float32), (w, h), interpolation=interp)  # [H, W]
    den = cv2.resize(m.astype(np.float32), (w, h), interpolation=interp)  # [H, W]
    out_valid = den > 0.5
    out = np.zeros((h, w), np.float32)
    out[out_valid] = num[out_valid] / den[out_valid] * disparity_scale(d.shape[1], w)
    return out, out_valid
