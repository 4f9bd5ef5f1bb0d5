"""Stereo calibration: :class:`StereoCalibration`, what depth needs, and its constructors.

:class:`StereoCalibration` holds what depth needs (rectified focal length in
pixels, baseline in metres, disparity offset ``doffs`` in pixels) and, for a
rig that still needs rectifying, the raw intrinsics and extrinsics. The file
formats read by :meth:`StereoCalibration.from_file`:

* OpenCV FileStorage YAML/XML as ``cv2.stereoCalibrate`` users save it:
  ``K1``/``M1``/``cameraMatrix1``, ``D1``/``distCoeffs1``, the same for camera 2,
  ``R``, ``T`` (metres unless a ``T_units`` entry says ``mm`` or ``cm``) and
  the image size (``image_size``/``imageSize`` as [width, height], or
  ``image_width`` + ``image_height``); matrices as ``!!opencv-matrix`` or, as
  cv2's writer saves 1-D arrays, ``!!opencv-nd-matrix``; other keys are ignored unread;
* ROS ``camera_calibration`` YAML, one file per camera (``from_ros_yaml(left, right)``;
  ``from_file`` of a ``*left*`` file reads its ``*right*`` sibling), and Kalibr
  ``camchain.yaml`` (see :mod:`dtd_runtime.calibration.formats`);
* KITTI ``calib_cam_to_cam.txt`` (``P_rect_02``/``P_rect_03``, also ``P2``/``P3``
  as in the odometry/object ``calib.txt``);
* Middlebury / ETH3D ``calib.txt`` (``cam0``, ``cam1``, ``doffs``, ``baseline`` in mm);
* Oxford RobotCar SDK camera models (``models/stereo_wide_left.txt``: first
  line ``fx fy cx cy``, then the 4x4 ``G_camera_image`` transform). The
  baseline is the distance between the translations of the left and right
  model files; pass either file and its sibling (``*_left.txt`` <->
  ``*_right.txt``) is read from the same folder.
* KAIST MS2 ``calib.npy`` (an ``np.save`` of a dict; ``K_rgbL``, ``T_rgbR`` in mm:
  fx = ``K_rgbL[0, 0]``, baseline = ``|T_rgbR[0]| / 1000``), read with a restricted unpickler
  that admits numpy arrays only (:func:`dtd_runtime.calibration.formats.load_calib_npy`).

:meth:`StereoCalibration.from_camera_info` builds one from ROS ``CameraInfo``-like records.

Conventions: OpenCV's ``R``, ``T`` map left-camera coordinates to the right
camera (``X_r = R X_l + T``), so a right camera to the right of the left one
has ``T[0] < 0``. Rectification uses ``CALIB_ZERO_DISPARITY`` (so ``doffs`` is
0 afterwards) and keeps the input image size; fisheye rigs use ``cv2.fisheye``
(balance 0); CameraInfo pairs use their own R and P.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from dtd_runtime.calibration._checks import _LENS_MODELS, _image_size, _positive
from dtd_runtime.calibration.formats import camera_info_fields, read_file, ros_yaml_fields
from dtd_runtime.calibration.rectify import Rectifier, rig_fields
from dtd_runtime.errors import CalibrationError


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """Calibration of a stereo pair.

    ``fx`` (pixels), ``baseline`` (metres) and ``doffs`` (pixels, the
    difference of the principal points ``cx_right - cx_left``) describe the
    rectified pair: depth = fx * baseline / (disparity + doffs). ``cx``/``cy``
    (rectified left principal point, pixels) are used for point clouds. When
    ``K1, D1, K2, D2, R, T`` and ``image_size`` (width, height) are set the
    images are raw and :meth:`rectifier` rectifies them; ``fx``, ``baseline``
    and ``doffs`` are then those of the rectified pair.
    """

    fx: float
    baseline: float
    doffs: float = 0.0
    cx: float | None = None
    cy: float | None = None
    K1: np.ndarray | None = None
    D1: np.ndarray | None = None
    K2: np.ndarray | None = None
    D2: np.ndarray | None = None
    R: np.ndarray | None = None
    T: np.ndarray | None = None
    image_size: tuple[int, int] | None = None
    source: str = "calibration"
    #: lens model of D1/D2: "pinhole" (OpenCV's radial-tangential/rational, ROS plumb_bob and
    #: rational_polynomial, Kalibr radtan) or "fisheye" (4 coefficients; ROS/Kalibr equidistant)
    distortion_model: str = "pinhole"
    #: (R1, R2, P1, P2) rectifying rotations (3x3) and rectified projections (3x4) when the file gives them
    #: (ROS CameraInfo); None: computed by cv2.stereoRectify with CALIB_ZERO_DISPARITY
    rectification: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "fx", _positive("focal length", self.fx, self.source))
        object.__setattr__(self, "baseline", _positive("baseline", self.baseline, self.source))
        try:
            doffs = float(self.doffs)
        except (TypeError, ValueError, OverflowError):
            raise CalibrationError(f"{self.source}: doffs={self.doffs!r} is not a number") from None
        if not math.isfinite(doffs):
            raise CalibrationError(f"{self.source}: doffs={doffs} must be finite")
        object.__setattr__(self, "doffs", doffs)
        raw = [self.K1, self.K2, self.R, self.T]
        if any(x is not None for x in raw) and not all(x is not None for x in raw):
            raise CalibrationError(f"{self.source}: K1, K2, R and T must be given together")
        if self.needs_rectification and self.image_size is None:
            raise CalibrationError(f"{self.source}: the image size is needed to rectify (image_size: [width, height])")
        if self.image_size is not None:
            object.__setattr__(self, "image_size", _image_size(self.image_size, self.source))
        if self.distortion_model not in _LENS_MODELS:
            raise CalibrationError(f"{self.source}: distortion_model={self.distortion_model!r}, expected one of "
                                   f"{', '.join(_LENS_MODELS)}")

    @property
    def needs_rectification(self) -> bool:
        """True when the calibration describes a raw (unrectified) rig."""
        return self.R is not None

    # ---- constructors -------------------------------------------------
    @classmethod
    def from_focal_baseline(cls, focal_px: float, baseline_m: float, doffs: float = 0.0) -> "StereoCalibration":
        """Calibration of an already rectified pair."""
        return cls(fx=focal_px, baseline=baseline_m, doffs=doffs, source="focal/baseline")

    @classmethod
    def from_rig(cls, K1, D1, K2, D2, R, T, image_size, *, source: str = "rig",
                 distortion_model: str = "pinhole") -> "StereoCalibration":
        """Raw rig (OpenCV conventions, ``T`` in metres); rectified fx/baseline are derived.

        ``distortion_model="fisheye"`` takes 4 coefficients per camera (OpenCV's fisheye model,
        ROS/Kalibr ``equidistant``) and rectifies with ``cv2.fisheye.stereoRectify``.
        """
        return cls(**rig_fields(K1, D1, K2, D2, R, T, image_size, source=source,
                                distortion_model=distortion_model))

    @classmethod
    def from_camera_info(cls, left: Any, right: Any, *, rectified: bool | None = None,
                         source: str | tuple[str, str] = ("left camera_info", "right camera_info"),
                         ) -> "StereoCalibration":
        """Calibration from a left/right pair of ROS ``sensor_msgs/CameraInfo``-like records.

        ``left``/``right``: any object with the message's fields (ROS 2 ``k, d, r, p``, ROS 1
        ``K, D, R, P``, plus ``distortion_model``, ``width``, ``height``) or the equivalent dict,
        including a parsed ``camera_calibration`` YAML (``camera_matrix: {rows, cols, data}``, ...).
        Distortion models ``plumb_bob``, ``rational_polynomial``, ``equidistant``. Depth comes from
        the projections P (3x4): fx = P[0, 0], baseline from the right camera's ``Tx = P[0, 3] =
        -fx * B``. Raw images are rectified the way image_proc does (``initUndistortRectifyMap(K,
        D, R, P)``, the fisheye variant for equidistant). ``rectified=None`` treats the pair as
        already rectified when both cameras have R = identity, D = 0 and P[:, :3] = K; ``True``
        (e.g. ``image_rect`` topics) or ``False`` force it. ``source``: one name for both or
        (left, right) names used in errors.
        """
        return cls(**camera_info_fields(left, right, rectified=rectified, source=source))

    @classmethod
    def from_ros_yaml(cls, left: str | os.PathLike, right: str | os.PathLike) -> "StereoCalibration":
        """Load a ROS ``camera_calibration`` / ``camera_info_manager`` YAML pair (one file per camera).

        Keys: ``image_width``, ``image_height``, ``camera_matrix``, ``distortion_model``,
        ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix``
        (matrices as ``{rows, cols, data}``); see :meth:`from_camera_info`.
        """
        return cls(**ros_yaml_fields(left, right))

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "StereoCalibration":
        """Load a calibration file, detecting its format (see the module docstring)."""
        return cls(**read_file(path))

    # ---- rectification ------------------------------------------------
    def rectifier(self) -> "Rectifier":
        """Return a :class:`Rectifier` (maps computed once, on first use)."""
        if not self.needs_rectification:
            raise CalibrationError(f"{self.source}: calibration describes an already rectified pair")
        return Rectifier(self)
