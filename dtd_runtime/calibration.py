"""Stereo calibration: loading from common file formats, validation, rectification.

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
  ``camchain.yaml`` (see :mod:`dtd_runtime.calibration_yaml`);
* KITTI ``calib_cam_to_cam.txt`` (``P_rect_02``/``P_rect_03``, also ``P2``/``P3``
  as in the odometry/object ``calib.txt``);
* Middlebury / ETH3D ``calib.txt`` (``cam0``, ``cam1``, ``doffs``, ``baseline`` in mm);
* Oxford RobotCar SDK camera models (``models/stereo_wide_left.txt``: first
  line ``fx fy cx cy``, then the 4x4 ``G_camera_image`` transform). The
  baseline is the distance between the translations of the left and right
  model files; pass either file and its sibling (``*_left.txt`` <->
  ``*_right.txt``) is read from the same folder.

:meth:`StereoCalibration.from_camera_info` builds one from ROS ``CameraInfo``-like records.

Conventions: OpenCV's ``R``, ``T`` map left-camera coordinates to the right
camera (``X_r = R X_l + T``), so a right camera to the right of the left one
has ``T[0] < 0``. Rectification uses ``CALIB_ZERO_DISPARITY`` (so ``doffs`` is
0 afterwards) and keeps the input image size; fisheye rigs use ``cv2.fisheye``
(balance 0); CameraInfo pairs use their own R and P.
"""

from __future__ import annotations

import logging
import math
import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dtd_runtime.errors import CalibrationError, InputError
from dtd_runtime.io import checked_path

log = logging.getLogger(__name__)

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
        R1, R2, P1, P2 = _rectify(K1, D1, K2, D2, R, T, (w, h), source, distortion_model)[:4]
        return cls(fx=P1[0, 0], baseline=-P2[0, 3] / P2[0, 0], doffs=P2[0, 2] - P1[0, 2],
                   cx=P1[0, 2], cy=P1[1, 2], K1=K1, D1=D1, K2=K2, D2=D2, R=R, T=T,
                   image_size=(w, h), source=source, distortion_model=distortion_model,
                   rectification=(R1, R2, P1, P2))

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
        from dtd_runtime import calibration_yaml  # imports this module

        return calibration_yaml.from_camera_info(left, right, rectified=rectified, source=source)

    @classmethod
    def from_ros_yaml(cls, left: str | os.PathLike, right: str | os.PathLike) -> "StereoCalibration":
        """Load a ROS ``camera_calibration`` / ``camera_info_manager`` YAML pair (one file per camera).

        Keys: ``image_width``, ``image_height``, ``camera_matrix``, ``distortion_model``,
        ``distortion_coefficients``, ``rectification_matrix``, ``projection_matrix``
        (matrices as ``{rows, cols, data}``); see :meth:`from_camera_info`.
        """
        from dtd_runtime import calibration_yaml

        return calibration_yaml.from_ros_yaml(left, right)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "StereoCalibration":
        """Load a calibration file, detecting its format (see the module docstring)."""
        p, text = read_calibration_text(path)
        source = str(path)
        head = text.lstrip()[:200]
        plain_yaml = not head.startswith("%") and "!!opencv" not in text  # PyYAML, not OpenCV's dialect
        if plain_yaml and re.search(r"^camera_matrix\s*:", text, re.M) and re.search(
                r"^(image_width|projection_matrix|rectification_matrix|distortion_model)\s*:", text, re.M):
            from dtd_runtime import calibration_yaml

            return calibration_yaml.ros_yaml_with_sibling(p, text, source)
        if plain_yaml and re.search(r"^cam0\s*:", text, re.M) and re.search(
                r"^\s+(intrinsics|T_cn_cnm1|camera_model|distortion_coeffs)\s*:", text, re.M):
            from dtd_runtime import calibration_yaml

            return calibration_yaml.from_kalibr(text, source)
        if head.startswith("%YAML") or head.startswith("<?xml") or "opencv_storage" in head \
                or p.suffix.lower() in (".yml", ".yaml", ".xml"):
            return _from_opencv(text, source)
        if re.search(r"^\s*(P_rect_02|P2)\s*:", text, re.M):
            return _from_kitti(text, source)
        if re.search(r"^\s*cam0\s*=", text, re.M):
            return _from_middlebury(text, source)
        if _robotcar_rows(text) is not None:
            return _from_robotcar(p, text, source)
        raise CalibrationError(f"{source}: unrecognised calibration format (expected OpenCV YAML/XML, ROS or Kalibr "
                               "YAML, KITTI calib_cam_to_cam.txt, Middlebury calib.txt or a RobotCar camera model)")

    # ---- rectification ------------------------------------------------
    def rectifier(self) -> "Rectifier":
        """Return a :class:`Rectifier` (maps computed once, on first use)."""
        if not self.needs_rectification:
            raise CalibrationError(f"{self.source}: calibration describes an already rectified pair")
        return Rectifier(self)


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


def _rectify(K1, D1, K2, D2, R, T, size, source, model="pinhole"):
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

    def __init__(self, calibration: StereoCalibration) -> None:
        self.calibration = calibration
        self._lock = threading.Lock()
        self._maps: tuple[np.ndarray, ...] | None = None
        self.map_computations = 0

    def _get_maps(self) -> tuple[np.ndarray, ...]:
        with self._lock:
            if self._maps is None:
                c = self.calibration
                R1, R2, P1, P2 = c.rectification if c.rectification is not None else _rectify(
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


# ---- format readers -------------------------------------------------------
#: most values an OpenCV FileStorage sequence or matrix may hold here (calibration matrices are tiny)
_FS_MAX_VALUES = 64


def _fs_items(node, most: int) -> list:
    """Elements of a sequence node of at most ``most`` elements; a lone number (XML ``<sizes>2</sizes>``) is one."""
    if node.isSeq():
        return [node.at(i) for i in range(node.size())] if node.size() <= most else []
    return [node] if node.isInt() or node.isReal() else []


def _fs_shape(node, key: str, source: str) -> tuple[int, ...]:
    """Declared shape of an ``!!opencv-matrix`` (rows, cols) or ``!!opencv-nd-matrix`` (sizes).

    cv2's Python writer saves every 1-D array (``np.array([640, 480])``, a flat ``D1``) as an
    opencv-nd-matrix with ``sizes: [n]``; OpenCV reads both kinds back.
    """
    data = node.getNode("data")
    has_data = data.isSeq() or data.isInt() or data.isReal()
    if "sizes" in node.keys():
        dims = _fs_items(node.getNode("sizes"), 2)
        if not (dims and all(d.isInt() for d in dims) and has_data):
            raise CalibrationError(f"{source}: {key}: malformed opencv-nd-matrix (needs one or two integer sizes "
                                   "and a data list)")
        return tuple(int(d.real()) for d in dims)
    rows, cols = node.getNode("rows"), node.getNode("cols")
    if not (rows.isInt() and cols.isInt() and has_data):
        raise CalibrationError(f"{source}: {key}: malformed opencv-matrix (needs integer rows, cols and a data list)")
    return int(rows.real()), int(cols.real())


def _fs_matrix(node, key: str, source: str) -> np.ndarray:
    """An ``!!opencv-matrix`` / ``!!opencv-nd-matrix`` map read entry by entry.

    ``FileNode.mat()`` is not used: in OpenCV 5.1 it corrupts the heap on a
    matrix lacking ``cols`` (found by tests/runtime/test_fuzz.py), so the shape
    and data are checked here first and the array is built in numpy.
    """
    shape = _fs_shape(node, key, source)
    data = node.getNode("data")
    n, size = (data.size() if data.isSeq() else 1), math.prod(shape)
    if not (all(1 <= d <= _FS_MAX_VALUES for d in shape) and size == n <= _FS_MAX_VALUES):
        dims = "x".join(map(str, shape))
        raise CalibrationError(f"{source}: {key}: opencv-matrix of {dims} with {n} values (expected a small full "
                               "matrix)")
    items = _fs_items(data, _FS_MAX_VALUES)
    if len(items) != n or not all(item.isInt() or item.isReal() for item in items):
        raise CalibrationError(f"{source}: {key}: opencv-matrix data holds non-numeric values")
    return np.array([item.real() for item in items], np.float64).reshape(shape)


def _fs_value(node, key: str, source: str, depth: int = 0) -> Any:
    if node.empty() or node.isNone():
        return None
    if node.isMap():
        if not {"data", "rows", "sizes"} & set(node.keys()):
            raise CalibrationError(f"{source}: {key} is a map of {', '.join(node.keys()[:5])}, expected a matrix")
        return _fs_matrix(node, key, source)
    if node.isSeq():
        if depth > 2 or node.size() > _FS_MAX_VALUES:
            raise CalibrationError(f"{source}: {key}: sequence nested too deeply or too long for a calibration value")
        return [_fs_value(node.at(i), key, source, depth + 1) for i in range(node.size())]
    if node.isString():
        return node.string()
    return node.real()


#: the OpenCV FileStorage keys the reader uses, first found wins (all others are ignored, unread)
_FS_KEYS = {
    "K1": ("K1", "M1", "cameraMatrix1", "camera_matrix_left"),
    "K2": ("K2", "M2", "cameraMatrix2", "camera_matrix_right"),
    "D1": ("D1", "distCoeffs1"), "D2": ("D2", "distCoeffs2"), "R": ("R",), "T": ("T",),
    "size": ("image_size", "imageSize", "size"), "width": ("image_width", "width"),
    "height": ("image_height", "height"), "units": ("T_units", "units"),
}


def _malformed(exc: BaseException, source: str) -> CalibrationError:
    msg = str(exc.__cause__ or exc).strip().splitlines()
    return CalibrationError(f"{source}: malformed OpenCV YAML/XML ({msg[0] if msg else 'parse error'})")


def _from_opencv(text: str, source: str) -> StereoCalibration:
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        keys = set(fs.root().keys()) if fs.isOpened() else set()
    except (cv2.error, SystemError) as exc:
        raise _malformed(exc, source) from None
    if not keys:
        raise CalibrationError(f"{source}: OpenCV YAML/XML file holds no entries")

    def pick(*names: str) -> Any:
        """The first of ``names`` present and not null; only keys picked are ever read."""
        for n in names:
            if n in keys:
                try:
                    value = _fs_value(fs.getNode(n), n, source)
                except (cv2.error, SystemError) as exc:
                    raise _malformed(exc, source) from None
                if value is not None:
                    return value
        return None

    K1, K2, R, T = pick(*_FS_KEYS["K1"]), pick(*_FS_KEYS["K2"]), pick("R"), pick("T")
    missing = [n for n, v in (("K1", K1), ("K2", K2), ("R", R), ("T", T)) if v is None]
    if missing:
        raise CalibrationError(f"{source}: OpenCV calibration lacks {', '.join(missing)}")
    size = pick(*_FS_KEYS["size"])
    if size is None and pick(*_FS_KEYS["width"]) is not None and pick(*_FS_KEYS["height"]) is not None:
        size = [pick(*_FS_KEYS["width"]), pick(*_FS_KEYS["height"])]
    if size is None:
        raise CalibrationError(f"{source}: OpenCV calibration lacks image_size ([width, height])")
    size_arr = _finite_matrix("image_size", size, (2,), source)
    units = str(pick(*_FS_KEYS["units"]) or "m").strip().lower()
    if units not in _UNITS:
        raise CalibrationError(f"{source}: T_units={units!r}, expected one of {', '.join(_UNITS)}")
    T = _finite_matrix("T", T, (3,), source) * _UNITS[units]
    return StereoCalibration.from_rig(K1, pick(*_FS_KEYS["D1"]), K2, pick(*_FS_KEYS["D2"]), R, T,
                                      _image_size(size_arr, source), source=source)


def _numbers(text: str, source: str, key: str) -> list[float]:
    try:
        return [float(x) for x in text.replace(";", " ").replace("[", " ").replace("]", " ").split()]
    except ValueError:
        raise CalibrationError(f"{source}: {key} holds non-numeric values") from None


def _one_number(text: str, source: str, key: str) -> float:
    values = _numbers(text, source, key)
    if len(values) != 1:
        raise CalibrationError(f"{source}: {key} holds {len(values)} values, expected one number")
    return values[0]


def _key_values(text: str, sep: str) -> dict[str, str]:
    out = {}
    for line in text.splitlines():
        if sep in line:
            k, v = line.split(sep, 1)
            out[k.strip()] = v.strip()
    return out


def _from_kitti(text: str, source: str) -> StereoCalibration:
    kv = _key_values(text, ":")
    name_l, name_r = ("P_rect_02", "P_rect_03") if "P_rect_02" in kv else ("P2", "P3")
    if name_l not in kv:
        raise CalibrationError(f"{source}: KITTI calibration lacks P_rect_02 (or P2)")
    if name_r not in kv:
        raise CalibrationError(f"{source}: KITTI calibration has {name_l} but no {name_r}")
    P2 = _finite_matrix(name_l, _numbers(kv[name_l], source, name_l), (3, 4), source)
    P3 = _finite_matrix(name_r, _numbers(kv[name_r], source, name_r), (3, 4), source)
    fx = _positive(f"{name_l} focal length", P2[0, 0], source)
    _positive(f"{name_r} focal length", P3[0, 0], source)
    # P[0, 3] = -fx * (camera x position relative to the reference camera)
    baseline = P2[0, 3] / P2[0, 0] - P3[0, 3] / P3[0, 0]
    size = None
    if "S_rect_02" in kv:
        s = _numbers(kv["S_rect_02"], source, "S_rect_02")
        if len(s) == 2:
            size = _image_size(s, source)
    return StereoCalibration(fx=fx, baseline=baseline, doffs=P3[0, 2] - P2[0, 2], cx=P2[0, 2], cy=P2[1, 2],
                             image_size=size, source=source)


def _from_middlebury(text: str, source: str) -> StereoCalibration:
    kv = _key_values(text, "=")
    for key in ("cam0", "cam1", "baseline"):
        if key not in kv:
            raise CalibrationError(f"{source}: Middlebury calib.txt lacks {key}")
    cam0 = _finite_matrix("cam0", _numbers(kv["cam0"], source, "cam0"), (3, 3), source)
    cam1 = _finite_matrix("cam1", _numbers(kv["cam1"], source, "cam1"), (3, 3), source)
    baseline_mm = _positive("baseline", _one_number(kv["baseline"], source, "baseline"), source)
    doffs = _one_number(kv["doffs"], source, "doffs") if kv.get("doffs") else cam1[0, 2] - cam0[0, 2]
    size = None
    if kv.get("width") and kv.get("height"):
        size = _image_size((_one_number(kv["width"], source, "width"), _one_number(kv["height"], source, "height")),
                           source)
    return StereoCalibration(fx=_positive("cam0 focal length", cam0[0, 0], source), baseline=baseline_mm / 1000.0,
                             doffs=doffs, cx=cam0[0, 2], cy=cam0[1, 2], image_size=size, source=source)


def _robotcar_rows(text: str) -> list[list[float]] | None:
    try:
        rows = [[float(x) for x in line.split()] for line in text.splitlines() if line.strip()]
    except ValueError:
        return None
    if len(rows) == 5 and all(len(r) == 4 for r in rows):
        return rows
    return None


def _from_robotcar(path: Path, text: str, source: str) -> StereoCalibration:
    name = path.name
    if "left" in name:
        other = path.with_name(name.replace("left", "right"))
    elif "right" in name:
        other = path.with_name(name.replace("right", "left"))
    else:
        raise CalibrationError(f"{source}: RobotCar camera model name must contain 'left' or 'right' "
                               "(e.g. stereo_wide_left.txt) to find its pair")
    try:
        other_text = other.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{source}: the RobotCar stereo pair model {str(other)!r} cannot be read "
                               f"({getattr(exc, 'strerror', None) or exc})") from None
    other_rows = _robotcar_rows(other_text)
    if other_rows is None:
        raise CalibrationError(f"{other}: not a RobotCar camera model (expected 'fx fy cx cy' and a 4x4 matrix)")
    left, right = (_robotcar_rows(text), other_rows) if "left" in name else (other_rows, _robotcar_rows(text))
    fx, fy, cx, cy = left[0]
    G_left = _finite_matrix("G_camera_image", left[1:], (4, 4), source)
    G_right = _finite_matrix("G_camera_image", right[1:], (4, 4), str(other))
    if abs(right[0][0] - fx) > 1e-3 * abs(fx):
        raise CalibrationError(f"{source}: left and right focal lengths differ ({fx} vs {right[0][0]}); "
                               "RobotCar stereo images are expected rectified")
    with np.errstate(over="ignore", invalid="ignore"):  # an overflowing baseline is inf, refused below
        baseline = float(np.linalg.norm(G_right[:3, 3] - G_left[:3, 3]))
    return StereoCalibration(fx=fx, baseline=baseline, doffs=right[0][2] - cx, cx=cx, cy=cy, source=source)
