"""ROS CameraInfo records and ROS ``camera_calibration`` YAML -> StereoCalibration fields.

* :func:`camera_info_fields`: a left/right pair of ``sensor_msgs/CameraInfo``-like records (ROS 2
  field names ``k, d, r, p``, ROS 1 ``K, D, R, P``, plus ``distortion_model``, ``width``,
  ``height``), as objects (a live ``rclpy``/``rospy`` message, a ``rosbags`` message) or dicts
  (a parsed ROS YAML file). Raw images are rectified as image_proc does:
  ``initUndistortRectifyMap(K, D, R, P)`` per camera (the fisheye variant for ``equidistant``).
* :func:`ros_yaml_fields`: two ``camera_calibration`` / ``camera_info_manager`` files.

YAML is read with ``yaml.safe_load`` only, from files of at most ``MAX_CALIB_BYTES``; every
list is checked to be short and numeric before it becomes an array. Errors name the file and key.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from dtd_runtime.calibration._checks import _distortion, _image_size, _positive, _rotation, read_calibration_text
from dtd_runtime.calibration.formats._yaml import is_number, numbers, safe_yaml
from dtd_runtime.errors import CalibrationError

#: CameraInfo field -> the names it goes by (ROS 2 message, ROS 1 message, camera_calibration YAML)
_FIELDS = {"K": ("k", "K", "camera_matrix"), "D": ("d", "D", "distortion_coefficients"),
           "R": ("r", "R", "rectification_matrix"), "P": ("p", "P", "projection_matrix"),
           "model": ("distortion_model",), "width": ("width", "image_width"), "height": ("height", "image_height")}
#: ROS distortion model -> lens model of StereoCalibration
ROS_DISTORTION_MODELS = {"plumb_bob": "pinhole", "rational_polynomial": "pinhole", "equidistant": "fisheye"}


class _Camera(NamedTuple):
    K: np.ndarray  # [3, 3] raw intrinsics
    D: np.ndarray  # [N] distortion coefficients
    R: np.ndarray  # [3, 3] rectifying rotation (rectified frame from camera frame)
    P: np.ndarray  # [3, 4] rectified projection
    lens: str  # "pinhole" or "fisheye"
    size: tuple[int, int]  # (width, height)
    p_key: str  # the name P went by, for errors


def _get(info: Any, field: str, source: str) -> tuple[str, Any]:
    """(name found, value) of a CameraInfo field in a mapping or an object with message fields."""
    for name in _FIELDS[field]:
        if isinstance(info, Mapping):
            if name in info:
                return name, info[name]
        elif hasattr(info, name):
            return name, getattr(info, name)
    raise CalibrationError(f"{source}: camera info lacks {' / '.join(_FIELDS[field])}")


def _camera(info: Any, source: str) -> _Camera:
    """One CameraInfo record, validated: positive focal lengths, a rotation R, a known distortion model."""
    kk, K = _get(info, "K", source)
    kd, D = _get(info, "D", source)
    kr, R = _get(info, "R", source)
    kp, P = _get(info, "P", source)
    km, model = _get(info, "model", source)
    K, R, P = numbers(kk, K, (3, 3), source), numbers(kr, R, (3, 3), source), numbers(kp, P, (3, 4), source)
    D = numbers(kd, D, None, source).reshape(-1)  # may be empty
    if isinstance(model, str) and model == "" and not D.any():  # rectified streams often leave the model empty
        model = "plumb_bob"
    if not isinstance(model, str) or model not in ROS_DISTORTION_MODELS:
        raise CalibrationError(f"{source}: {km}={model!r} is not supported (expected one of "
                               f"{', '.join(ROS_DISTORTION_MODELS)})")
    lens = ROS_DISTORTION_MODELS[model]
    D = _distortion(kd, D if D.any() else None, lens, source)
    (kw, w), (kh, h) = _get(info, "width", source), _get(info, "height", source)
    if not (is_number(w) and is_number(h)):
        raise CalibrationError(f"{source}: {kw}={w!r}, {kh}={h!r} are not whole numbers")
    size = _image_size((w, h), f"{source}: {kw}/{kh}")
    for key, value in ((f"{kk}[0,0] (fx)", K[0, 0]), (f"{kk}[1,1] (fy)", K[1, 1]),
                       (f"{kp}[0,0] (fx)", P[0, 0]), (f"{kp}[1,1] (fy)", P[1, 1])):
        _positive(key, value, source)
    _rotation(kr, R, source)
    if not np.allclose(P[2], [0, 0, 1, 0]):
        raise CalibrationError(f"{source}: {kp} third row is {P[2].tolist()}, expected [0, 0, 1, 0]")
    _check_binning_roi(info, size, source)
    return _Camera(K, D, R, P, lens, size, kp)


def _check_binning_roi(info: Any, size: tuple[int, int], source: str) -> None:
    """Binning and a region of interest change the image geometry: refused rather than ignored."""
    def get(obj, name, default=None):
        return obj.get(name, default) if isinstance(obj, Mapping) else getattr(obj, name, default)

    for name in ("binning_x", "binning_y"):
        b = get(info, name, 0)
        if b not in (0, 1):
            raise CalibrationError(f"{source}: {name}={b!r} is not supported (only unbinned images, 0 or 1)")
    roi = get(info, "roi")
    if roi is not None:
        x, y, w, h = (get(roi, k, 0) for k in ("x_offset", "y_offset", "width", "height"))
        if (w or h) and (x, y, w, h) != (0, 0, *size):
            raise CalibrationError(f"{source}: roi {w}x{h}+{x}+{y} is not supported (only the full image)")


def _is_rectified(c: _Camera) -> bool:
    """R identity, D zero and P[:, :3] = K: the image is already rectified (e.g. an image_rect topic)."""
    return bool(np.allclose(c.R, np.eye(3), atol=1e-6) and not c.D.any()
                and np.allclose(c.P[:, :3], c.K, rtol=1e-6, atol=1e-6))


def _pair_baseline(L: _Camera, R: _Camera, source: str, right_source: str) -> float:
    """Baseline in metres from the projections (Tx = P[0, 3] = -fx * B), rig checked to be horizontal.

    Errors about the pair name ``source``, those about the right projection ``right_source``.
    """
    P1, P2 = L.P, R.P
    if L.size != R.size:
        raise CalibrationError(f"{source}: left and right image sizes differ ({L.size[0]}x{L.size[1]} vs "
                               f"{R.size[0]}x{R.size[1]})")
    if L.lens != R.lens:
        raise CalibrationError(f"{source}: left and right distortion models differ ({L.lens} vs {R.lens})")
    with np.errstate(all="ignore"):  # huge finite entries overflow to inf/nan: refused below, no warning
        same = (np.isclose(P1[0, 0], P2[0, 0], rtol=1e-4) and np.isclose(P1[1, 1], P2[1, 1], rtol=1e-4)
                and abs(P1[1, 2] - P2[1, 2]) <= 0.01)
        vertical = not abs(P2[1, 3] - P1[1, 3]) <= 1e-6 * abs(P2[1, 1])
        baseline = float(P1[0, 3] / P1[0, 0] - P2[0, 3] / P2[0, 0])
    if not same:
        raise CalibrationError(f"{source}: left and right {R.p_key} differ in fx, fy or cy "
                               f"({P1[0, 0]:g}, {P1[1, 1]:g}, {P1[1, 2]:g} vs {P2[0, 0]:g}, {P2[1, 1]:g}, "
                               f"{P2[1, 2]:g}); not a rectified horizontal pair")
    if vertical:
        raise CalibrationError(f"{right_source}: right {R.p_key}[1,3]={P2[1, 3]:g} is not 0: vertical stereo rig; only "
                               "horizontal rigs are supported")
    if not np.isfinite(baseline):
        raise CalibrationError(f"{right_source}: baseline from {R.p_key}[0,3] (Tx = -fx * B) is not finite")
    if baseline < 0:
        raise CalibrationError(f"{right_source}: right camera is left of the left camera (right {R.p_key}[0,3]="
                               f"{P2[0, 3]:g} > 0, Tx = -fx * B); swap the images and the cameras")
    if not baseline > 0:
        raise CalibrationError(f"{right_source}: zero baseline (the right {R.p_key}[0,3] = Tx = -fx * B is "
                               f"{P2[0, 3]:g}); is it the right camera's calibration?")
    return baseline


def camera_info_fields(left: Any, right: Any, *, rectified: bool | None = None,
                       source: str | tuple[str, str] = ("left camera_info", "right camera_info")) -> dict[str, Any]:
    """StereoCalibration fields of a CameraInfo pair: see :meth:`StereoCalibration.from_camera_info`."""
    src_l, src_r = (source, source) if isinstance(source, str) else source
    L, R = _camera(left, src_l), _camera(right, src_r)
    name = src_l if src_l == src_r else f"{src_l} + {src_r}"
    baseline = _pair_baseline(L, R, name, src_r)
    common = dict(fx=float(L.P[0, 0]), baseline=baseline, doffs=float(R.P[0, 2] - L.P[0, 2]),
                  cx=float(L.P[0, 2]), cy=float(L.P[1, 2]),
                  image_size=L.size, source=name)
    if rectified if rectified is not None else (_is_rectified(L) and _is_rectified(R)):
        return common
    # rectified frames: Y_l = R_l X_l, Y_r = R_r X_r = Y_l - (B, 0, 0), so X_r = R_r^T R_l X_l - R_r^T (B, 0, 0)
    R_rel = R.R.T @ L.R  # [3, 3]
    T_rel = -R.R.T @ np.array([baseline, 0.0, 0.0])  # [3]
    return dict(**common, K1=L.K, D1=L.D, K2=R.K, D2=R.D, R=R_rel, T=T_rel, distortion_model=L.lens,
                rectification=(L.R, R.R, L.P, R.P))


def ros_yaml_camera(text: str, source: str) -> Mapping:
    """One parsed camera_calibration file (a dict :func:`camera_info_fields` takes)."""
    data = safe_yaml(text, source)
    if not isinstance(data, Mapping) or "camera_matrix" not in data:
        raise CalibrationError(f"{source}: not a ROS camera calibration YAML (lacks camera_matrix)")
    return data


def ros_yaml_fields(left: Any, right: Any) -> dict[str, Any]:
    """StereoCalibration fields of a camera_calibration YAML pair: see :meth:`StereoCalibration.from_ros_yaml`."""
    cams = []
    for path in (left, right):
        _, text = read_calibration_text(path)
        cams.append(ros_yaml_camera(text, str(path)))
    return camera_info_fields(*cams, source=(str(left), str(right)))


def ros_yaml_with_sibling(path: Path, text: str, source: str) -> dict[str, Any]:
    """``--calib left.yaml`` alone: the pair's other file is its sibling named with right/left swapped."""
    name = path.name
    if "left" not in name and "right" not in name:
        raise CalibrationError(f"{source}: a ROS camera calibration file describes one camera; give the right "
                               "camera's file too (--calib LEFT.yaml --calib-right RIGHT.yaml)")
    other = path.with_name(name.replace("left", "right") if "left" in name else name.replace("right", "left"))
    if not other.is_file():
        raise CalibrationError(f"{source}: a ROS camera calibration file describes one camera and its pair "
                               f"{str(other)!r} does not exist; give it with --calib-right")
    return ros_yaml_fields(path, other) if "left" in name else ros_yaml_fields(other, path)
