"""``dtd-ros-node``'s core, shared by the ROS 1 (rospy) and ROS 2 (rclpy) front ends (our addition).

The front end subscribes, synchronises the left and right images by approximate time and hands
each pair to :meth:`DepthNodeCore.on_images`; camera_info messages go to
:meth:`DepthNodeCore.on_camera_info`. The core never runs inference in those callbacks: a pair is
submitted to a :class:`~dtd_runtime.stream.StereoStream` (the newest pair wins) with the
calibration in force when it arrived, and its worker decodes, rectifies, runs StereoDepth and
publishes ``depth``, ``disparity``, ``points`` and ``mask`` (the messages ``dtd-infer --bag``
writes), stamped with the left header.

* No camera_info yet: the pair is counted as waiting and the node says so once.
* A camera_info that changes: the pairs after it use a new calibration and rectifier; a pair
  never mixes two (each carries its own).
* A bad message (data shorter than step x height, an unknown encoding, left and right of
  different sizes): that pair fails, is logged (once per kind of error and then every 100th)
  and counted; the node goes on.

:meth:`DepthNodeCore.diagnostics` gives what the front end publishes on ``/diagnostics``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, fields
from typing import Any, Callable

from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import CalibrationError, InputError, UsageError
from dtd_runtime.ros import messages as ros
from dtd_runtime.ros.process import disparity_range, pair_depth
from dtd_runtime.stream import StereoStream, StreamResult

log = logging.getLogger(__name__)

SIDES = ("left", "right")
OUTPUTS = ("depth", "disparity", "points", "mask")
#: how many recent publish ages the diagnostics' percentiles are taken over
WINDOW = 200


@dataclass(frozen=True)
class NodeParams:
    """The node's private parameters (``~name``), named like dtd-infer's options with underscores."""

    model: str = ""  # exported DTD .onnx; "" runs OpenCV SGM
    backend: str = ""  # "" (onnx for a model, sgm without), onnx, openvino, sgm
    precision: str = "fp32"
    threads: int = 2
    num_disparities: int = 128  # SGM search range, px (a multiple of 16)
    sync_tolerance_ms: float = 5.0
    providers: str = ""  # onnxruntime execution providers, comma-separated (dtd-infer --providers)
    calib: str = ""  # a calibration file that overrides camera_info
    image_transport: str = "raw"  # raw or compressed (<topic>/compressed, sensor_msgs/CompressedImage)
    policy: str = "latest"  # the stream's policy: latest or queue
    max_pending: int = 1  # pairs kept waiting with policy queue
    frame_id: str = ""  # "" keeps the left header's frame_id

    @classmethod
    def from_getter(cls, get: Callable[[str, Any], Any]) -> "NodeParams":
        """Read each field with ``get(name, default)`` (e.g. ``rospy.get_param("~" + name, default)``) and check it."""
        values = {}
        for f in fields(cls):
            default = f.default
            value = get(f.name, default)
            try:
                values[f.name] = type(default)(value) if not isinstance(value, type(default)) else value
            except (TypeError, ValueError):
                raise UsageError(f"~{f.name}={value!r}: expected a {type(default).__name__}") from None
        params = cls(**values)
        params.check()
        return params

    def check(self) -> None:
        if self.threads < 1:
            raise UsageError(f"~threads={self.threads}: expected >= 1")
        if self.num_disparities < 16 or self.num_disparities % 16:
            raise UsageError(f"~num_disparities={self.num_disparities}: expected a multiple of 16, >= 16")
        if not (0 <= self.sync_tolerance_ms < 1e6) or math.isnan(self.sync_tolerance_ms):
            raise UsageError(f"~sync_tolerance_ms={self.sync_tolerance_ms}: expected a number in [0, 1e6)")
        if self.image_transport not in ("raw", "compressed"):
            raise UsageError(f"~image_transport={self.image_transport!r}: expected raw or compressed")

    def engine(self) -> Any:
        """The StereoDepth these parameters describe (no calibration: the node rectifies per pair)."""
        from dtd_runtime.backends.providers import providers_from_cli
        from dtd_runtime.sgm import SGMParams
        from dtd_runtime.stereo import StereoDepth

        backend = self.backend or (None if self.model else "sgm")
        return StereoDepth(model=self.model or None, backend=backend, precision=self.precision, threads=self.threads,
                           sgm_params=SGMParams(num_disparities=self.num_disparities),
                           providers=providers_from_cli(self.providers or None))


@dataclass
class _Calibration:
    calibration: StereoCalibration
    rectifier: Any  # Rectifier or None


@dataclass
class _Counters:
    received: int = 0
    waiting_for_info: int = 0
    published: int = 0
    failed: int = 0
    calibrations: int = 0
    #: the node's own time on published pairs (decoding, messages, publishing) and StereoDepth's, s
    node_s: float = 0.0
    stereo_s: float = 0.0


class DepthNodeCore:
    """Everything of ``dtd-ros-node`` except the ROS client library (module docstring).

    ``types``: the ROS client's message classes (:class:`~dtd_runtime.ros.messages.MessageTypes`);
    ``publish(name, message)`` publishes on one of :data:`OUTPUTS`; ``now_ns()`` is the ROS clock
    (the age of a published result is ``now_ns() - header stamp``). ``engine``: a StereoDepth built
    without calibration (default: the one ``params`` describes).
    """

    def __init__(self, params: NodeParams, types: ros.MessageTypes, publish: Callable[[str, Any], None],
                 now_ns: Callable[[], int], *, engine: Any = None) -> None:
        self.params = params
        self.types, self.publish, self.now_ns = types, publish, now_ns
        self.engine = engine if engine is not None else params.engine()
        if getattr(self.engine, "calibration", None) is not None:
            raise UsageError("the node's StereoDepth must have no calibration: the node rectifies each pair itself")
        self.search_range, self.delta_d = disparity_range(self.engine)
        self._fixed = _Calibration(*self._from_file(params.calib)) if params.calib else None
        self._infos: dict[str, Any] = {}
        self._calibrations: dict[tuple, _Calibration] = {}
        self._lock = threading.Lock()
        self._said: dict[str, int] = {}
        self.counters = _Counters()
        self._ages: list[float] = []
        self._t0 = time.monotonic()
        self.stream = StereoStream(run=self._run, on_result=self._deliver, policy=params.policy,
                                   max_pending=params.max_pending, name="dtd-ros-node")

    @staticmethod
    def _from_file(path: str) -> tuple[StereoCalibration, Any]:
        c = StereoCalibration.from_file(path)
        return c, c.rectifier() if c.needs_rectification else None

    # ---- the front end's callbacks (cheap: no decoding, no inference)
    def on_camera_info(self, side: str, msg: Any) -> None:
        """Keep the newest camera_info of ``side`` ("left" or "right")."""
        if side not in SIDES:
            raise UsageError(f"side {side!r}, expected left or right")
        with self._lock:
            self._infos[side] = msg

    def on_images(self, left: Any, right: Any) -> int | None:
        """Submit one synchronised pair with the calibration in force now; None when none is known yet."""
        with self._lock:
            self.counters.received += 1
            calib = self._fixed or self._calibration_now()
            if calib is None:
                self.counters.waiting_for_info += 1
                missing = [s for s in SIDES if s not in self._infos]
                self._say_once("info", "waiting for camera_info on %s (or give ~calib FILE)",
                               " and ".join(f"{s}/camera_info" for s in missing))
                return None
        return self.stream.submit(left, right, stamp=ros.stamp_ns(left.header), payload=calib)

    def _calibration_now(self) -> _Calibration | None:
        if not all(s in self._infos for s in SIDES):
            return None
        left, right = self._infos["left"], self._infos["right"]
        key = (ros.camera_info_key(left), ros.camera_info_key(right))
        found = self._calibrations.get(key)
        if found is None:
            try:
                c = StereoCalibration.from_camera_info(left, right, source=("left/camera_info", "right/camera_info"))
            except CalibrationError as exc:
                self._say_once("bad-info", "camera_info unusable, pairs wait for a good one: %s", exc)
                return None
            found = _Calibration(c, c.rectifier() if c.needs_rectification else None)
            if self._calibrations:
                log.info("camera_info changed: the pairs from now on use the new calibration (%s)", c.source)
            self._calibrations = {key: found}  # the old one stays with the pairs that carry it
            self.counters.calibrations += 1
        return found

    def _say_once(self, kind: str, message: str, *args: Any) -> None:
        if kind not in self._said:
            log.warning(message, *args)
        self._said[kind] = self._said.get(kind, 0) + 1

    # ---- the stream's worker
    def _run(self, lmsg: Any, rmsg: Any, calib: _Calibration) -> tuple[Any, Any, Any, float, float]:
        """(StereoResult, depth, left header, decoding s, StereoDepth s) of one pair, on the worker."""
        t0 = time.perf_counter()
        limit = self.engine.max_pixels
        left = ros.message_to_numpy(lmsg, "left", max_pixels=limit)
        right = ros.message_to_numpy(rmsg, "right", max_pixels=limit)
        if left.shape[:2] != right.shape[:2]:
            raise InputError(f"left is {left.shape[1]}x{left.shape[0]} but right is {right.shape[1]}x{right.shape[0]}")
        c = calib.calibration
        if c.image_size is not None and c.image_size != (left.shape[1], left.shape[0]):
            raise CalibrationError(f"{c.source}: calibration is for {c.image_size[0]}x{c.image_size[1]} images but "
                                   f"the left image is {left.shape[1]}x{left.shape[0]}")
        t1 = time.perf_counter()
        result, depth = pair_depth(self.engine, c, calib.rectifier, left, right)
        return result, depth, lmsg.header, t1 - t0, time.perf_counter() - t1

    def _deliver(self, r: StreamResult) -> None:
        if not r.ok:
            with self._lock:
                self.counters.failed += 1
                kind = type(r.error).__name__
                n = self._said.get(kind, 0)
                self._said[kind] = n + 1
            if n % 100 == 0:
                log.warning("pair at %.6f s skipped (%s #%d): %s", r.stamp / 1e9, kind, n + 1, r.error)
            return
        t0 = time.perf_counter()
        result, depth, header, decode_s, predict_s = r.result
        if self.params.frame_id:
            header.frame_id = self.params.frame_id
        msgs = ros.result_messages(result.disparity, result.mask, depth, header, r.payload.calibration, self.types,
                                   colors=result.left_rgb, search_range=self.search_range, delta_d=self.delta_d)
        for name in OUTPUTS:
            self.publish(name, msgs[name])
        age = (self.now_ns() - r.stamp) / 1e9
        with self._lock:
            self.counters.published += 1
            self.counters.node_s += decode_s + time.perf_counter() - t0
            self.counters.stereo_s += predict_s
            self._ages.append(age)
            del self._ages[:-WINDOW]

    # ---- diagnostics and shutdown
    def diagnostics(self) -> tuple[int, str, list[tuple[str, str]]]:
        """(level 0 OK / 1 WARN / 2 ERROR, message, key-values) for a ``diagnostic_msgs/DiagnosticStatus``."""
        s = self.stream.stats()
        with self._lock:
            c = self.counters
            ages = sorted(self._ages)
            elapsed = max(time.monotonic() - self._t0, 1e-9)
            waiting = c.waiting_for_info
            values = [("published", c.published), ("received", c.received), ("dropped", s.dropped),
                      ("failed", c.failed), ("waiting for camera_info", waiting), ("calibrations", c.calibrations),
                      ("node time / StereoDepth time (%)",
                       f"{100 * c.node_s / c.stereo_s:.2f}" if c.stereo_s else "nan")]

        def pct(q: float) -> str:
            return f"{ages[min(len(ages) - 1, int(q * len(ages)))]:.3f}" if ages else "nan"

        kv = [("rate (Hz)", f"{s.done / elapsed:.2f}"), ("latency p50 (s)", f"{s.latency_p50:.3f}"),
              ("latency p90 (s)", f"{s.latency_p90:.3f}"), ("latency max (s)", f"{s.latency_max:.3f}"), ("age p50 (s)", pct(0.5)), ("age p90 (s)", pct(0.9)),
              *[(k, str(v)) for k, v in values]]
        if c.published == 0 and waiting:
            return 1, "waiting for camera_info", kv
        if c.failed and not c.published:
            return 2, "every pair failed", kv
        return (1, "pairs failing", kv) if c.failed else (0, "ok", kv)

    def close(self) -> None:
        self.stream.close(drop_pending=True)
