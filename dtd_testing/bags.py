"""Reusable helper: ROS bags (ROS 2 MCAP / sqlite3, ROS 1) of a stereo rig, written with rosbags.

Used by tests/runtime/test_rosbag.py and benchmarks/bag_throughput.py::

    infos = camera_infos(rig)                       # the CameraInfo pair camera_calibration would publish
    msgs = stereo_messages(left, right, infos, rig.size, [t0, t0 + 100_000_000])
    bag = write_bag(tmp / "drive", "mcap", msgs)    # "mcap", "sqlite3" or "ros1" (-> drive.bag)
    topics = read_bag(out_bag)                      # topic -> [(msgtype, bag time, message)]

Message builders return (msgtype, builder) where builder(typestore) makes the message, so one
description serves ROS 1 and ROS 2 typestores. Needs rosbags, not pytest (the benchmark runs
without the test extra); test modules skip on a missing rosbags before importing this one.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from dtd_testing import synthetic

LEFT, RIGHT = "/stereo/left/image_raw", "/stereo/right/image_raw"
LEFT_INFO, RIGHT_INFO = "/stereo/left/camera_info", "/stereo/right/camera_info"
MS = 1_000_000
#: right messages reach the bag this much after the left ones (bag time, not header stamp)
RIGHT_DELAY = 2 * MS


def scaled_rig(width: int, height: int) -> synthetic.Rig:
    """The default synthetic rig at ``width`` x ``height`` (K scaled, distortion and pose kept)."""
    base = synthetic.default_rig()
    K1, K2 = base.K1.copy(), base.K2.copy()
    for K in (K1, K2):
        K[0] *= width / base.size[0]
        K[1] *= height / base.size[1]
    return synthetic.Rig(K1, base.D1, K2, base.D2, base.R, base.T, (width, height))


def camera_infos(rig) -> list[dict[str, np.ndarray]]:
    """k, d, r, p of the left and right camera as ROS's camera_calibration publishes them (stereoRectify, alpha 0)."""
    R1, R2, P1, P2 = cv2.stereoRectify(rig.K1, rig.D1, rig.K2, rig.D2, rig.size, rig.R, rig.T.reshape(3, 1),
                                       flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)[:4]
    return [dict(k=K.ravel(), d=D.ravel(), r=R.ravel(), p=P.ravel()) for K, D, R, P in
            ((rig.K1, rig.D1, R1, P1), (rig.K2, rig.D2, R2, P2))]
def _header(ts, stamp, frame_id):
    T = ts.types
    extra = {"seq": 0} if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__ else {}
    return T["std_msgs/msg/Header"](**extra, stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9,
                                    nanosec=stamp % 10**9), frame_id=frame_id)


def image_msg(array_, encoding, stamp, frame_id="left_optical", pad=0, bigendian=False, data=None):
    """Builder (typestore -> sensor_msgs/Image) of an (H, W[, C]) array; ``pad`` bytes after every row."""
    a = np.ascontiguousarray(array_)
    h, w = a.shape[:2]
    if a.dtype == np.uint16:
        a = a.astype(">u2" if bigendian else "<u2")
    rows = a.reshape(h, -1).view(np.uint8)  # [H, row bytes]
    rows = np.concatenate([rows, np.full((h, pad), 7, np.uint8)], axis=1)  # [H, step]

    def build(ts):
        payload = rows.reshape(-1) if data is None else data
        return ts.types["sensor_msgs/msg/Image"](header=_header(ts, stamp, frame_id), height=h, width=w,
                                                 encoding=encoding, is_bigendian=int(bigendian),
                                                 step=rows.shape[1], data=payload)
    return "sensor_msgs/msg/Image", build


def compressed_msg(array_, fmt, stamp, frame_id="left_optical"):
    ext = {"png": ".png", "jpeg": ".jpg"}[fmt.split(";")[-1].split()[0] if ";" in fmt else fmt]
    ok, buf = cv2.imencode(ext, array_, [cv2.IMWRITE_JPEG_QUALITY, 97])
    assert ok

    def build(ts):
        return ts.types["sensor_msgs/msg/CompressedImage"](header=_header(ts, stamp, frame_id), format=fmt,
                                                           data=buf.reshape(-1))
    return "sensor_msgs/msg/CompressedImage", build


def info_msg(info, stamp, size, frame_id="left_optical", fx_scale=1.0):
    def build(ts):
        ros1 = "D" in ts.types["sensor_msgs/msg/CameraInfo"].__dataclass_fields__
        fields = {k.upper() if ros1 else k: np.asarray(v, np.float64) for k, v in info.items()}
        fields["K" if ros1 else "k"] = fields["K" if ros1 else "k"] * np.array([fx_scale, 1, 1, 1, 1, 1, 1, 1, 1])
        roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                           do_rectify=False)
        return ts.types["sensor_msgs/msg/CameraInfo"](header=_header(ts, stamp, frame_id), height=size[1],
                                                      width=size[0], distortion_model="plumb_bob", binning_x=0,
                                                      binning_y=0, roi=roi, **fields)
    return "sensor_msgs/msg/CameraInfo", build


def write_bag(path: Path, kind: str, messages) -> Path:
    """messages: (topic, (msgtype, builder) or (msgtype, raw bytes), bag time ns)."""
    ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    if kind == "ros1":
        path = path.with_suffix(".bag")
        writer = Writer1(path)
        serialize = ts.serialize_ros1
    else:
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
        serialize = ts.serialize_cdr
    conns = {}
    with writer:
        for topic, (msgtype, build), t in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], t, build if isinstance(build, bytes) else serialize(build(ts), msgtype))
    return path


def stereo_messages(left, right, infos, size, stamps_left, stamps_right=None, *, encode=None, with_infos=True,
                    info_scale=None):
    """Left/right image messages (+ camera_info at the same stamps unless ``with_infos`` is False), sorted by bag time.

    ``encode(image, stamp, frame_id)`` builds one image message (default mono8); ``info_scale``:
    {left frame index: factor on the left camera_info's fx} to make a camera_info change.
    """
    encode = encode or (lambda img, stamp, frame: image_msg(img, "mono8", stamp, frame))
    stamps_right = stamps_left if stamps_right is None else stamps_right
    msgs = []
    for i, t in enumerate(stamps_left):
        msgs.append((LEFT, encode(left, t, "left_optical"), t))
        if with_infos:
            scale = (info_scale or {}).get(i, 1.0)
            msgs.append((LEFT_INFO, info_msg(infos[0], t, size, fx_scale=scale), t))
    for t in stamps_right:
        msgs.append((RIGHT, encode(right, t, "right_optical"), t + RIGHT_DELAY))
        if with_infos:
            msgs.append((RIGHT_INFO, info_msg(infos[1], t, size, "right_optical"), t + RIGHT_DELAY))
    return sorted(msgs, key=lambda m: m[2])


def read_bag(path: Path) -> dict[str, list]:
    """topic -> [(msgtype, bag time, message)] of a bag."""
    out: dict[str, list] = {}
    with AnyReader([Path(path)]) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((conn.msgtype, t, reader.deserialize(raw, conn.msgtype)))
    return out


