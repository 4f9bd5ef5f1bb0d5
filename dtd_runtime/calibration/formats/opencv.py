"""OpenCV FileStorage YAML/XML as ``cv2.stereoCalibrate`` users save it.

``K1``/``M1``/``cameraMatrix1``, ``D1``/``distCoeffs1``, the same for camera 2, ``R``, ``T``
(metres unless a ``T_units`` entry says ``mm`` or ``cm``) and the image size (``image_size``/
``imageSize`` as [width, height], or ``image_width`` + ``image_height``); matrices as
``!!opencv-matrix`` or, as cv2's writer saves 1-D arrays, ``!!opencv-nd-matrix``; other keys are
ignored unread.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from dtd_runtime.calibration._checks import _UNITS, _finite_matrix, _image_size
from dtd_runtime.calibration.rectify import rig_fields
from dtd_runtime.errors import CalibrationError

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


def read_opencv(text: str, source: str) -> dict[str, Any]:
    """StereoCalibration fields of an OpenCV FileStorage YAML/XML as ``cv2.stereoCalibrate`` users save it."""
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
    return rig_fields(K1, pick(*_FS_KEYS["D1"]), K2, pick(*_FS_KEYS["D2"]), R, T,
                      _image_size(size_arr, source), source=source)
