"""ROS messages <-> numpy for :class:`~dtd_runtime.stereo.StereoDepth`, without ROS installed.

Every function here reads or builds messages through their fields only (``msg.height``,
``msg.encoding``, ``msg.header.stamp``, ...), so the same code serves messages deserialised by
``rosbags`` (ROS 1 and ROS 2 bags, :mod:`dtd_runtime.ros`) and live ``rclpy``/``rospy``
messages in a node.

Input (:func:`image_to_numpy`): ``sensor_msgs/Image`` in ``mono8``, ``mono16``, ``rgb8``,
``bgr8``, ``rgba8``, ``bgra8`` and the Bayer encodings ``bayer_{rggb,bggr,gbrg,grbg}{8,16}``
(demosaiced to RGB), and ``sensor_msgs/CompressedImage`` in JPEG or PNG. The result is what
:func:`dtd_runtime.io.image.read_image` returns for a file: uint8/uint16 of shape (H, W) gray,
(H, W, 3) RGB or (H, W, 4) RGBA. ``step`` row padding and ``is_bigendian`` are honoured. Any
other encoding is an :class:`UnsupportedEncodingError` naming the topic and the encoding.

Output (:func:`result_messages`), each stamped with the given (left image) header:

* ``depth``: ``sensor_msgs/Image`` ``32FC1``, metres along the rectified left optical axis,
  NaN where invalid (REP 118);
* ``disparity``: ``stereo_msgs/DisparityImage``; its image holds ROS's disparity
  ``d_ros = x_l - x_r - (cx_l - cx_r) = d + doffs`` (float32 px, positive, left-referenced;
  ``d`` the runtime's disparity), so that ``Z = f * T / d_ros``; invalid pixels hold
  ``min_disparity - 1``; ``f`` (px), ``T`` (baseline, m), the searched range and the valid window
  (bounding box of the valid pixels) are filled in;
* ``points``: ``sensor_msgs/PointCloud2``, organised (height H, width W), float32 ``x, y, z``
  (metres, left rectified optical frame: x right, y down, z forward) and ``rgb`` (packed
  ``0x00RRGGBB`` in a float32), NaN points where invalid (``is_dense`` False);
* ``mask``: ``sensor_msgs/Image`` ``mono8``, 255 where the disparity is valid, 0 elsewhere.

Messages are built with the constructors of a :class:`MessageTypes` (a rosbags typestore's
classes, or rclpy's ``sensor_msgs.msg``/``stereo_msgs.msg`` classes), always with every field
given by keyword.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import cv2
import numpy as np

from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import InputError, OutputError
from dtd_runtime.io.image import DEFAULT_MAX_PIXELS, decode_image
from dtd_runtime.limits import check_pixels


class UnsupportedEncodingError(InputError):
    """An image message in an encoding or compressed format this module does not decode."""


#: Image encoding -> (channels, numpy dtype, conversion); conversion: None (as stored), "bgr"
#: (reverse the colour channels) or an OpenCV Bayer demosaicing code giving RGB
IMAGE_ENCODINGS: dict[str, tuple[int, type, Any]] = {
    "mono8": (1, np.uint8, None),
    "mono16": (1, np.uint16, None),
    "rgb8": (3, np.uint8, None),
    "bgr8": (3, np.uint8, "bgr"),
    "rgba8": (4, np.uint8, None),
    "bgra8": (4, np.uint8, "bgr"),
    # OpenCV names a Bayer pattern by its second row's first two pixels: ROS rggb is OpenCV BG
    # (checked against a mosaiced RGB image in tests/runtime/test_rosbag.py)
    **{f"bayer_{pattern}{bits}": (1, np.uint8 if bits == 8 else np.uint16, code)
       for pattern, code in (("rggb", cv2.COLOR_BayerBG2RGB), ("bggr", cv2.COLOR_BayerRG2RGB),
                             ("gbrg", cv2.COLOR_BayerGR2RGB), ("grbg", cv2.COLOR_BayerGB2RGB))
       for bits in (8, 16)},
}
#: compressed formats decoded (``CompressedImage.format`` such as ``jpeg`` or ``bgr8; png compressed bgr8``)
COMPRESSED_FORMATS = ("jpeg", "png")
#: message types (ROS 2 names, as rosbags normalises ROS 1 ones too) holding images
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"


def stamp_ns(header: Any) -> int:
    """Nanoseconds of ``header.stamp`` (``sec``/``nanosec`` of ROS 2 and rosbags, ``secs``/``nsecs`` of rospy)."""
    stamp = header.stamp
    sec = getattr(stamp, "sec", None)
    if sec is None:
        sec = getattr(stamp, "secs")
    nsec = getattr(stamp, "nanosec", None)
    if nsec is None:
        nsec = getattr(stamp, "nsecs")
    return int(sec) * 1_000_000_000 + int(nsec)


def _field(msg: Any, *names: str) -> Any:
    """The first of ``names`` that ``msg`` has (ROS 2 ``k`` vs ROS 1 ``K``)."""
    for name in names:
        if hasattr(msg, name):
            return getattr(msg, name)
    raise AttributeError(f"message has none of the fields {', '.join(names)}")


def _bytes(data: Any, topic: str) -> np.ndarray:
    """A message's ``data`` (numpy array, bytes, array.array, list of ints) as flat uint8, not copied if possible."""
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            raise InputError(f"{topic}: image data is {data.dtype}, expected uint8 bytes")
        return data.reshape(-1)
    try:
        return np.frombuffer(data, np.uint8)
    except TypeError:
        try:
            return np.asarray(data, np.uint8).reshape(-1)
        except (TypeError, ValueError, OverflowError):
            raise InputError(f"{topic}: image data of type {type(data).__name__} is not bytes") from None


def _dimensions(msg: Any, topic: str, max_pixels: int) -> tuple[int, int, int]:
    try:
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
    except (TypeError, ValueError):
        raise InputError(f"{topic}: height/width/step are not integers") from None
    check_pixels(w, h, max_pixels, topic)
    return h, w, step


def _compressed_kinds(msg: Any, topic: str) -> list[str]:
    fmt = str(msg.format)
    words = fmt.lower().replace(";", " ").split()
    kinds = [k for k in COMPRESSED_FORMATS if k in words or (k == "jpeg" and "jpg" in words)]
    if not kinds or "compresseddepth" in words:
        raise UnsupportedEncodingError(f"{topic}: compressed image format {fmt!r} is not supported "
                                       f"(expected {' or '.join(COMPRESSED_FORMATS)})")
    return kinds


def _is_compressed(msg: Any) -> bool:
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def check_encoding(msg: Any, topic: str = "image") -> None:
    """:class:`UnsupportedEncodingError` unless the Image encoding / CompressedImage format is decoded here."""
    if _is_compressed(msg):
        _compressed_kinds(msg, topic)
    elif str(msg.encoding) not in IMAGE_ENCODINGS:
        raise UnsupportedEncodingError(f"{topic}: image encoding {str(msg.encoding)!r} is not supported (expected one "
                                       f"of {', '.join(IMAGE_ENCODINGS)} or a CompressedImage in jpeg/png)")


def image_to_numpy(msg: Any, topic: str = "image", *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """A ``sensor_msgs/Image`` as uint8/uint16 (H, W) gray, (H, W, 3) RGB or (H, W, 4) RGBA.

    Raises :class:`UnsupportedEncodingError` for an encoding outside :data:`IMAGE_ENCODINGS`
    and :class:`InputError` for inconsistent sizes or too little data.
    """
    check_encoding(msg, topic)
    encoding = str(msg.encoding)
    channels, dtype, conversion = IMAGE_ENCODINGS[encoding]
    h, w, step = _dimensions(msg, topic, max_pixels)
    itemsize = np.dtype(dtype).itemsize
    row = w * channels * itemsize
    if step < row:
        raise InputError(f"{topic}: step {step} is less than width {w} x {channels * itemsize} bytes = {row}")
    data = _bytes(msg.data, topic)
    if data.size < step * (h - 1) + row:
        raise InputError(f"{topic}: image data holds {data.size} bytes, expected {step * h} "
                         f"({h} rows of {step} bytes) for {w}x{h} {encoding}")
    if data.size < step * h:  # the last row's padding may be missing: pad to whole rows
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[:step * h].reshape(h, step)[:, :row]  # [H, row bytes]
    order = ">" if int(msg.is_bigendian) and itemsize > 1 else "<"
    pixels = rows.view(np.dtype(dtype).newbyteorder(order)).reshape(h, w, channels)  # [H, W, C]
    image = np.ascontiguousarray(pixels, dtype=dtype)  # native byte order, owns its memory
    if conversion == "bgr":
        image = np.ascontiguousarray(image[:, :, [2, 1, 0, 3][:channels]])
    elif conversion is not None:
        image = cv2.cvtColor(image[:, :, 0], conversion)  # [H, W, 3] RGB
    return image[:, :, 0] if image.shape[2] == 1 else image


def compressed_image_to_numpy(msg: Any, topic: str = "image", *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """A ``sensor_msgs/CompressedImage`` (JPEG or PNG) decoded like an image file (gray, RGB or RGBA)."""
    kinds = _compressed_kinds(msg, topic)
    data = _bytes(msg.data, topic)
    image = decode_image(data.tobytes(), max_pixels=max_pixels, source=topic)
    magic = "png" if data[:4].tobytes() == b"\x89PNG" else "jpeg" if data[:2].tobytes() == b"\xff\xd8" else "other"
    if magic not in kinds:
        raise InputError(f"{topic}: CompressedImage says {str(msg.format)!r} but holds {magic} data")
    return image


def message_to_numpy(msg: Any, topic: str = "image", *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """:func:`compressed_image_to_numpy` for a message with ``format`` and no ``encoding``, else
    :func:`image_to_numpy`."""
    if _is_compressed(msg):
        return compressed_image_to_numpy(msg, topic, max_pixels=max_pixels)
    return image_to_numpy(msg, topic, max_pixels=max_pixels)


def camera_info_key(msg: Any) -> tuple:
    """What of a ``CameraInfo`` the calibration depends on (size, model, D, K, R, P), to tell a changed one."""
    return (int(msg.width), int(msg.height), str(msg.distortion_model),
            *(tuple(float(v) for v in np.asarray(_field(msg, lo, lo.upper()), np.float64).reshape(-1))
              for lo in ("d", "k", "r", "p")))


# ---- output messages --------------------------------------------------------
def _identity(array: np.ndarray) -> Any:
    return array


@dataclass(frozen=True)
class MessageTypes:
    """Constructors of the output messages, all called with every field by keyword.

    ``data`` turns a flat uint8 numpy array into the value of a ``uint8[] data`` field (rosbags
    takes the array itself; for rclpy pass ``lambda a: array.array("B", a.tobytes())``).
    ``disparity_t_field``: the baseline field of DisparityImage, ``t`` in ROS 2, ``T`` in ROS 1.
    """

    Image: Callable[..., Any]
    DisparityImage: Callable[..., Any]
    PointCloud2: Callable[..., Any]
    PointField: Callable[..., Any]
    RegionOfInterest: Callable[..., Any]
    disparity_t_field: str = "t"
    data: Callable[[np.ndarray], Any] = _identity

    @classmethod
    def from_typestore(cls, typestore: Any) -> "MessageTypes":
        """The classes of a rosbags typestore (``get_typestore(Stores.ROS2_HUMBLE)`` or ``ROS1_NOETIC``)."""
        t = typestore.types
        disparity = t["stereo_msgs/msg/DisparityImage"]
        return cls(Image=t["sensor_msgs/msg/Image"], DisparityImage=disparity,
                   PointCloud2=t["sensor_msgs/msg/PointCloud2"],
                   PointField=t["sensor_msgs/msg/PointField"], RegionOfInterest=t["sensor_msgs/msg/RegionOfInterest"],
                   disparity_t_field="T" if "T" in getattr(disparity, "__dataclass_fields__", {}) else "t")


def _image_msg(array: np.ndarray, encoding: str, header: Any, types: MessageTypes) -> Any:
    """An Image of a little-endian (H, W) array (float32 for 32FC1, uint8 for mono8)."""
    h, w = array.shape
    flat = np.ascontiguousarray(array).view(np.uint8).reshape(-1)  # [H * W * itemsize]
    return types.Image(header=header, height=h, width=w, encoding=encoding, is_bigendian=0,
                       step=w * array.dtype.itemsize, data=types.data(flat))


def _check_map(array: Any, what: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.asarray(array)
    if a.ndim != 2 or (shape is not None and a.shape != shape):
        raise OutputError(f"{what}: expected an (H, W) array{f' of shape {shape}' if shape else ''}, got {a.shape}")
    return a


def _buffer(buffers: dict | None, name: str, shape: tuple[int, ...], dtype: str) -> np.ndarray:
    """``buffers[name]`` when it has this shape and dtype (reused), else a new array (kept there when given)."""
    if buffers is None:
        return np.empty(shape, dtype)
    buf = buffers.get(name)
    if buf is None or buf.shape != shape or buf.dtype != np.dtype(dtype):
        buf = buffers[name] = np.empty(shape, dtype)
    return buf


def _depth_nan(depth: np.ndarray, buffers: dict | None = None) -> np.ndarray:
    """Little-endian float32 copy of a depth map with 0, negative and non-finite depths NaN, [H, W]."""
    d = _check_map(depth, "depth")
    z = _buffer(buffers, "depth", d.shape, "<f4")
    np.copyto(z, d, casting="unsafe")  # as d.astype("<f4")
    invalid = _buffer(buffers, "invalid", d.shape, "?")
    np.isfinite(z, out=invalid)
    np.logical_and(invalid, z > 0, out=invalid)
    np.logical_not(invalid, out=invalid)
    z[invalid] = np.nan
    return z


def depth_image(depth: np.ndarray, header: Any, types: MessageTypes, *, buffers: dict | None = None) -> Any:
    """Image 32FC1 of a depth map in metres; 0, negative and non-finite depths become NaN (REP 118).

    ``buffers``: a dict the arrays are kept in and reused from on the next call (the message's data
    is then a view of them, valid until that call; see :class:`ResultMessageBuilder`).
    """
    return _image_msg(_depth_nan(depth, buffers), "32FC1", header, types)


def mask_image(mask: np.ndarray, header: Any, types: MessageTypes, *, buffers: dict | None = None) -> Any:
    """Image mono8: 255 where ``mask`` is True, 0 elsewhere (``buffers`` as in :func:`depth_image`)."""
    m = _check_map(mask, "mask")
    out = _buffer(buffers, "mask", m.shape, "u1")
    np.multiply(m.astype(bool, copy=False), np.uint8(255), out=out)
    return _image_msg(out, "mono8", header, types)


def _roi(mask: np.ndarray, types: MessageTypes) -> Any:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return types.RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return types.RegionOfInterest(x_offset=int(cols[0]), y_offset=int(rows[0]), height=int(rows[-1] - rows[0] + 1),
                                  width=int(cols[-1] - cols[0] + 1), do_rectify=False)


def disparity_image(disparity: np.ndarray, mask: np.ndarray, header: Any, calibration: StereoCalibration,
                    types: MessageTypes, *, search_range: tuple[float, float] | None = None,
                    delta_d: float = 0.0, buffers: dict | None = None) -> Any:
    """DisparityImage of a runtime disparity (float32 px, positive, left-referenced, valid where ``mask``).

    ``search_range``: (min, max) disparity searched, runtime px (default 0 to the image width);
    stored, like the image, shifted by ``doffs`` to ROS's convention (module docstring).
    ``delta_d``: disparity resolution, px (1/16 for SGM; 0 for the network's continuous output).
    ``buffers`` as in :func:`depth_image`.
    """
    d = _check_map(disparity, "disparity")
    m = _check_map(mask, "mask", d.shape).astype(bool, copy=False)
    lo, hi = search_range if search_range is not None else (0.0, float(d.shape[1]))
    doffs = calibration.doffs
    image = _buffer(buffers, "disparity", d.shape, "<f4")  # [H, W]: d + doffs, min_disparity - 1 where invalid
    np.add(d.astype(np.float32, copy=False), np.float32(doffs), out=image)
    image[~m] = np.float32(lo + doffs - 1.0)
    fields = dict(header=header, image=_image_msg(image, "32FC1", header, types), f=float(calibration.fx),
                  valid_window=_roi(m, types), min_disparity=float(lo + doffs), max_disparity=float(hi + doffs),
                  delta_d=float(delta_d))
    fields[types.disparity_t_field] = float(calibration.baseline)
    return types.DisparityImage(**fields)


#: PointCloud2 point: float32 x, y, z and the colour packed as 0x00RRGGBB in the 4th float32, 16 bytes
_POINT_STEP = 16


def point_cloud2(depth: np.ndarray, header: Any, calibration: StereoCalibration, types: MessageTypes,
                 colors: np.ndarray | None = None, *, buffers: dict | None = None) -> Any:
    """Organised PointCloud2 (H x W points) of a depth map (metres, 0/NaN invalid); see the module docstring.

    Pixel (u, v) with depth z maps to ((u - cx) z / fx, (v - cy) z / fx, z) (square rectified
    pixels); cx, cy are the calibration's, else the image centre. ``colors``: float RGB [0, 1]
    of shape (H, W, 3) (the rectified left image), else white. ``buffers`` as in :func:`depth_image`.
    """
    return _point_cloud2(_depth_nan(depth, buffers), header, calibration, types, colors, buffers)


def _point_cloud2(z: np.ndarray, header: Any, calibration: StereoCalibration, types: MessageTypes,
                  colors: np.ndarray | None, buffers: dict | None) -> Any:
    """:func:`point_cloud2` of a depth map already through :func:`_depth_nan` (float32, NaN invalid)."""
    h, w = z.shape
    cx = calibration.cx if calibration.cx is not None else (w - 1) / 2
    cy = calibration.cy if calibration.cy is not None else (h - 1) / 2
    x = _buffer(buffers, "x", (h, w), "<f4")
    y = _buffer(buffers, "y", (h, w), "<f4")
    np.multiply(z, ((np.arange(w) - cx) / calibration.fx).astype(np.float32)[None, :], out=x)  # [H, W]
    np.multiply(z, ((np.arange(h) - cy) / calibration.fx).astype(np.float32)[:, None], out=y)  # [H, W]
    rgb = _buffer(buffers, "rgb", (h, w), "<u4")  # 0x00RRGGBB: little-endian bytes B, G, R, 0
    if colors is None:
        rgb.fill(0x00FFFFFF)
    else:
        c = np.asarray(colors)
        if c.shape != (h, w, 3):
            raise OutputError(f"point colours: expected shape {(h, w, 3)}, got {c.shape}")
        rgb8 = _buffer(buffers, "rgb8", (h, w, 3), "u1")  # round(clip(c, 0, 1) * 255), as uint8
        if c.dtype == np.float32:  # in place: the same values as the expression below
            scaled = _buffer(buffers, "colors", c.shape, "f4")
            np.clip(c, np.float32(0.0), np.float32(1.0), out=scaled)
            np.multiply(scaled, np.float32(255), out=scaled)
            np.add(scaled, np.float32(0.5), out=scaled)
            np.copyto(rgb8, scaled, casting="unsafe")  # truncation, as astype(np.uint8)
        else:
            rgb8[...] = (np.clip(c, 0.0, 1.0) * np.float32(255) + np.float32(0.5)).astype(np.uint8)
        bgra = cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGRA, dst=_buffer(buffers, "bgra", (h, w, 4), "u1"))  # [H, W, 4]
        np.bitwise_and(bgra.view("<u4")[..., 0], np.uint32(0x00FFFFFF), out=rgb)  # alpha byte -> 0
    pts = _buffer(buffers, "points", (h, w, 4), "<f4")  # [H, W, (x, y, z, rgb)]
    # interleave the four 4-byte fields; copied as int32 so every bit (NaN, packed colour) is kept
    pts = cv2.merge([a.view(np.int32) for a in (x, y, z, rgb)], pts.view(np.int32)).view("<f4")
    f32 = getattr(types.PointField, "FLOAT32", 7)
    fields = [types.PointField(name=n, offset=4 * i, datatype=f32, count=1)
              for i, n in enumerate(("x", "y", "z", "rgb"))]
    return types.PointCloud2(header=header, height=h, width=w, fields=fields, is_bigendian=False,
                             point_step=_POINT_STEP, row_step=_POINT_STEP * w,
                             data=types.data(pts.reshape(-1).view(np.uint8)), is_dense=False)


def result_messages(disparity: np.ndarray, mask: np.ndarray, depth: np.ndarray, header: Any,
                    calibration: StereoCalibration, types: MessageTypes, *, colors: np.ndarray | None = None,
                    search_range: tuple[float, float] | None = None, delta_d: float = 0.0,
                    buffers: dict | None = None) -> dict[str, Any]:
    """``{"depth", "disparity", "points", "mask"}`` messages of one result (arrays of shape (H, W)).

    ``disparity``: float32 px, positive, left-referenced (``StereoResult.disparity``); ``depth``:
    metres, 0 where invalid (``StereoResult.depth``); the other arguments as in
    :func:`disparity_image` and :func:`point_cloud2`. With ``buffers`` (see
    :class:`ResultMessageBuilder`) the messages' data are views of reused arrays.
    """
    z = _depth_nan(depth, buffers)  # [H, W], shared by the depth image and the points' z
    return {
        "depth": _image_msg(z, "32FC1", header, types),
        "disparity": disparity_image(disparity, mask, header, calibration, types, search_range=search_range,
                                     delta_d=delta_d, buffers=buffers),
        "points": _point_cloud2(z, header, calibration, types, colors, buffers),
        "mask": mask_image(mask, header, types, buffers=buffers),
    }


class ResultMessageBuilder:
    """:func:`result_messages` without a new array per call: the arrays are reused from call to call.

    The same messages as :func:`result_messages` (same fields, same bytes), but their ``data`` are
    views of this builder's arrays, overwritten by the next call: serialise (or copy) the messages
    of one call before the next, and use one builder per thread. For a stream of equal-sized
    results this saves allocating (and, on many machines, page-faulting) the 7.6 MB of output
    arrays of a 640x480 pair every time.
    """

    def __init__(self) -> None:
        self.buffers: dict[str, np.ndarray] = {}

    def __call__(self, disparity: np.ndarray, mask: np.ndarray, depth: np.ndarray, header: Any,
                 calibration: StereoCalibration, types: MessageTypes, **options: Any) -> dict[str, Any]:
        """:func:`result_messages` (same arguments) into the reused arrays."""
        return result_messages(disparity, mask, depth, header, calibration, types, buffers=self.buffers, **options)
