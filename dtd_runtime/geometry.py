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


def _check_rig(focal_px: float, baseline_m: float, doffs: float) -> tuple[float, float, float]:
    values = []
    for name, v in (("focal length", focal_px), ("baseline", baseline_m)):
        v = float(v)
        if not math.isfinite(v) or v <= 0:
            raise CalibrationError(f"{name}={v} must be positive and finite")
        values.append(v)
    doffs = float(doffs)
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
    d = np.asarray(disp, dtype=np.float64)
    valid = np.isfinite(d) & (d > eps) & (d + doffs > eps)
    depth = np.zeros(d.shape, np.float32)
    depth[valid] = (f * b / (d[valid] + doffs)).astype(np.float32)
    return depth


def depth_to_disparity(depth: np.ndarray, focal_px: float, baseline_m: float, doffs: float = 0.0,
                       eps: float = 1e-6) -> np.ndarray:
    """Disparity in pixels (float32) from depth in metres; 0 where depth is invalid (<= eps, non-finite)."""
    f, b, doffs = _check_rig(focal_px, baseline_m, doffs)
    z = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(z) & (z > eps)
    disp = np.zeros(z.shape, np.float32)
    disp[valid] = np.maximum(f * b / z[valid] - doffs, 0.0).astype(np.float32)
    return disp


def disparity_scale(from_width: int, to_width: int) -> float:
    """Factor turning a disparity measured on an image of ``from_width`` into one on ``to_width``.

    A disparity computed on an image resized from width W0 to W1 is
    multiplied by W0 / W1 (``disparity_scale(W1, W0)``) to refer to the original.
    """
    if from_width <= 0 or to_width <= 0:
        raise InputError(f"image widths must be positive, got {from_width} and {to_width}")
    return float(to_width) / float(from_width)


def resize_disparity(disp: np.ndarray, valid: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Resize a disparity map of shape (h, w) to ``size`` = (W, H), rescaling its values by W / w.

    Interpolation is normalised over valid pixels (bilinear of d*valid divided
    by bilinear of valid), so invalid pixels never leak into valid ones; a
    pixel is valid where more than half of its interpolation weight is.
    Returns (float32 disparity with 0 where invalid, bool mask).
    """
    d = np.asarray(disp, np.float32)
    m = np.asarray(valid, bool) & np.isfinite(d)
    w, h = size
    if (d.shape[1], d.shape[0]) == (w, h):
        return np.where(m, d, 0).astype(np.float32), m
    interp = cv2.INTER_LINEAR
    num = cv2.resize(np.where(m, d, 0).astype(np.float32), (w, h), interpolation=interp)  # [H, W]
    den = cv2.resize(m.astype(np.float32), (w, h), interpolation=interp)  # [H, W]
    out_valid = den > 0.5
    out = np.zeros((h, w), np.float32)
    out[out_valid] = num[out_valid] / den[out_valid] * disparity_scale(d.shape[1], w)
    return out, out_valid
