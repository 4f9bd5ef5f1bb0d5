"""Rectification of a raw stereo rig: ``cv2.stereoRectify`` with CALIB_ZERO_DISPARITY and a map cache.

Conventions: OpenCV's ``R``, ``T`` map left-camera coordinates to the right camera (``X_r = R X_l
+ T``), so a right camera to the right of the left one has ``T[0] < 0``. Rectification keeps the
input image size; fisheye rigs use ``cv2.fisheye`` (balance 0); CameraInfo pairs use their own R and P.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import cv2
import numpy as np

from dtd_runtime.calibration._checks import _distortion, _finite_matrix, _image_size, _positive, _rotation
from dtd_runtime.errors import CalibrationError, InputError

log = logging.getLogger(__name__)


def rig_fields(K1, D1, K2, D2, R, T, image_size, *, source: str = "rig",
               distortion_model: str = "pinhole") -> dict[str, Any]:
    """The :class:`~dtd_runtime.calibration.core.StereoCalibration` fields of a raw rig (OpenCV conventions,
    ``T`` in metres): inputs validated, the rectified fx/baseline/doffs derived by :func:`stereo_rectify`.
    ``R`` is a 3x3 rotation or a Rodrigues vector."""
    K1 = _finite_matrix("K1", K1, (3, 3), source)
    K2 = _finite_matrix("K2", K2, (3, 3), source)
    D1 = _distortion("D1", D1, distortion_model, source)
    D2 = _distortion("D2", D2, distortion_model, source)
    R = _finite_matrix("R", R, None, source)
    if R.size == 3:
        R = cv2.Rodrigues(R.reshape(3, 1))[0]
    R = R.reshape(3, 3) if R.size == 9 else _finite_matrix("R", R, (3, 3), source)
    _rotation("R", R, source)
    T = _finite_matrix("T", T, (3,), source)
    for name, K in (("K1", K1), ("K2", K2)):
        _positive(f"{name} focal length", K[0, 0], source)
        _positive(f"{name} focal length fy", K[1, 1], source)
    with np.errstate(over="ignore"):  # an overflowing |T| is inf, refused by _positive
        baseline = float(np.linalg.norm(T))
    _positive("baseline |T|", baseline, source)
    if baseline > 5.0:
        log.warning("%s: baseline |T|=%.3f m is large; is T in millimetres? (set T_units: mm)", source, baseline)
    w, h = _image_size(image_size, source)
    R1, R2, P1, P2 = stereo_rectify(K1, D1, K2, D2, R, T, (w, h), source, distortion_model)[:4]
    return dict(fx=P1[0, 0], baseline=-P2[0, 3] / P2[0, 0], doffs=P2[0, 2] - P1[0, 2],
               cx=P1[0, 2], cy=P1[1, 2], K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T,
               image_size=(w, h), source=source, distortion_model=distortion_model,
               rectification=(R1, R2, P1, P2))


def stereo_rectify(K1, D1, K2, D2, R, T, size, source, model="pinhole"):
    """(R1, R2, P1, P2, Q) of ``cv2.stereoRectify`` (``cv2.fisheye`` for fisheye) with CALIB_ZERO_DISPARITY,
    a horizontal rig with the right camera on the right checked."""
    try:
        if model == "fisheye":
            R1, R2, P1, P2, Q = cv2.fisheye.stereoRectify(K1, D1, K2, D2, size, R, T.reshape(3, 1),
                                                          flags=cv2.CALIB_ZERO_DISPARITY, newImageSize=size,
                                                          balance=0.0, fov_scale=1.0)
        else:
            R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, D1, K2, D2, size, R, T.reshape(3, 1),
                                                        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    except cv2.error as exc:
        raise CalibrationError(f"{source}: cv2.stereoRectify failed ({str(exc).strip().splitlines()[-1]})") from None
    if not (np.all(np.isfinite(P1)) and np.all(np.isfinite(P2))):
        raise CalibrationError(f"{source}: rectification produced non-finite projections")
    if abs(P2[1, 3]) > abs(P2[0, 3]):
        raise CalibrationError(f"{source}: vertical stereo rig (T={T.tolist()}); only horizontal rigs are supported")
    if P2[0, 3] >= 0:
        raise CalibrationError(f"{source}: right camera is left of the left camera (T[0]={T[0]:.4f} >= 0); "
                               "swap the images and the cameras")
    return R1, R2, P1, P2, Q


class Rectifier:
    """Undistorts and rectifies frames of a raw rig with maps computed once.

    Thread-safe: the maps are built under a lock on first use and only read
    afterwards. ``map_computations`` counts how often they were built (1).
    """

    def __init__(self, calibration: Any) -> None:
        self.calibration = calibration
        self._lock = threading.Lock()
        self._maps: tuple[np.ndarray, ...] | None = None
        self.map_computations = 0

    def _get_maps(self) -> tuple[np.ndarray, ...]:
        with self._lock:
            if self._maps is None:
                c = self.calibration
                R1, R2, P1, P2 = c.rectification if c.rectification is not None else stereo_rectify(
                    c.K1, c.D1, c.K2, c.D2, c.R, c.T, c.image_size, c.source, c.distortion_model)[:4]
                maps = cv2.fisheye.initUndistortRectifyMap if c.distortion_model == "fisheye" \
                    else cv2.initUndistortRectifyMap
                try:
                    m1 = maps(c.K1, c.D1, R1, P1, c.image_size, cv2.CV_16SC2)
                    m2 = maps(c.K2, c.D2, R2, P2, c.image_size, cv2.CV_16SC2)
                except cv2.error as exc:
                    raise CalibrationError(f"{c.source}: cannot build the rectification maps "
                                           f"({str(exc).strip().splitlines()[-1]})") from None
                self._maps = (*m1, *m2)
                self.map_computations += 1
            return self._maps

    def __call__(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectify a raw pair of shape (H, W[, C]); returns arrays of the same shape and dtype."""
        w, h = self.calibration.image_size
        if left.shape[:2] != (h, w):
            raise InputError(f"image size {left.shape[1]}x{left.shape[0]} does not match the calibration's "
                             f"{w}x{h} ({self.calibration.source})")
        l1, l2, r1, r2 = self._get_maps()
        # remap drops a trailing channel axis of size 1: reshape back to the input's shape
        return (cv2.remap(left, l1, l2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT).reshape(left.shape),
                cv2.remap(right, r1, r2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT).reshape(right.shape))
