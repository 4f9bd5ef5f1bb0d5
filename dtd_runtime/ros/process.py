"""Stereo depth over a ROS bag, written to a new bag: :func:`process_bag` (``dtd-infer --bag``).

Needs the optional extra ``[ros]`` (the pure-Python ``rosbags`` package; ROS itself is not
needed). Input: a ROS 2 bag folder (``metadata.yaml``, storage ``mcap`` or ``sqlite3``; a bare
``.mcap``/``.db3`` file too) or a ROS 1 ``.bag`` file, told apart by the path. Left and right
image topics hold ``sensor_msgs/Image`` or ``CompressedImage`` (:mod:`dtd_runtime.ros.messages`).

1. Scan: every left/right/camera_info message is read once for its header stamp, encoding and
   size. A left and a right frame pair up when they are each other's nearest stamp and differ by
   at most ``sync_tolerance_ms``; other frames are counted as unmatched, never paired with a
   far-off frame. An unsupported encoding, left/right of different sizes, a missing topic (the
   topics that exist are listed), a non-image topic or an unreadable bag stop here, before any
   output exists.
2. Calibration: ``calibration`` (``--calib FILE``), else the StereoDepth's, else the first
   ``CameraInfo`` of each side (:meth:`StereoCalibration.from_camera_info`; without info topics
   named, the ``camera_info`` next to each image topic). A frame seen while a camera_info
   differing from that first one is in force is skipped with that reason, never mixed.
3. Run: pairs are processed as the bag is read again; each gives ``<ns>/depth``,
   ``<ns>/disparity``, ``<ns>/points`` and ``<ns>/mask`` at the left image's bag time, stamped
   with its header. A message that cannot be decoded skips its pair with the reason. The output
   bag (the input's kind and storage) is written under a temporary name in the target folder and
   renamed when complete; on any failure nothing appears under ``out_path``.
"""

from __future__ import annotations

import contextlib
import functools
import os
import queue
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from dtd_runtime.backends import backend_label
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import CalibrationError, DTDError, InputError, OutputError, UsageError, first_line
from dtd_runtime.geometry import disparity_to_depth
from dtd_runtime.ros import bag
from dtd_runtime.ros import messages as ros
from dtd_runtime.ros.bag import (OUTPUT_TYPES, SIDES, BagKind, OutBag, bag_kind, check_output, open_reader,
                                 read_messages, require_rosbags, temporary_bag, typestore, write_errors)
from dtd_runtime.ros.sync import Plan, Scan, SkippedPair, Topics, find_topics, plan_pairs, scan_bag
from dtd_runtime.io.progress import progress_bar
from dtd_runtime.stereo import DISPARITY_EPS, StereoDepth


def choose_calibration(calibration: StereoCalibration | str | os.PathLike | None, engine: StereoDepth | None,
                        scan: Scan | None, topics: Topics, path: str) -> StereoCalibration:
    if isinstance(calibration, (str, os.PathLike)):
        calibration = StereoCalibration.from_file(calibration)
    if calibration is not None:
        if not isinstance(calibration, StereoCalibration):
            raise UsageError(f"calibration must be a StereoCalibration or a file path, "
                             f"got {type(calibration).__name__}")
        return calibration
    if engine is not None and engine.calibration is not None:
        return engine.calibration
    assert scan is not None  # camera_info topics were read
    for side in SIDES:
        if side not in scan.first_info:
            raise CalibrationError(f"{path}: no decodable message on {topics.names[side + '_info']}; "
                                   "give --calib FILE")
    return StereoCalibration.from_camera_info(scan.first_info["left"], scan.first_info["right"],
                                              source=(topics.names["left_info"], topics.names["right_info"]))


# ---- running ----------------------------------------------------------------------
class FatalPair(Exception):
    """Raised by a pair whose problem applies to the whole bag (sizes): carries the error to raise."""

    def __init__(self, error: DTDError) -> None:
        super().__init__(str(error))
        self.error = error


@dataclass(frozen=True)
class _Job:
    """What every pair needs (read-only)."""

    engine: StereoDepth
    calibration: StereoCalibration
    rectifier: Any  # Rectifier or None; used when the engine itself has no calibration
    topics: Topics
    types: ros.MessageTypes
    search_range: tuple[float, float] | None
    delta_d: float


def disparity_range(engine: StereoDepth) -> tuple[tuple[float, float] | None, float]:
    """(search range px or None, disparity step px) of what ``engine`` computes, for DisparityImage:
    SGM searches ``[min, min + num_disparities)`` in 1/16 px steps; the network any disparity, continuous."""
    if engine.backend == "sgm":
        lo = float(engine.sgm_params.min_disparity)
        return (lo, lo + engine.sgm_params.num_disparities), 1.0 / 16
    return None, 0.0


def pair_depth(engine: StereoDepth, calibration: StereoCalibration, rectifier: Any, left: np.ndarray,
               right: np.ndarray) -> tuple[Any, np.ndarray]:
    """(StereoResult, depth m with 0 invalid) of one decoded pair: an engine built with a calibration rectifies
    and converts itself; otherwise ``rectifier`` (or None for a rectified pair) and ``calibration`` do."""
    if engine.calibration is not None:
        result = engine.predict(left, right)
        return result, result.depth
    if rectifier is not None:
        left, right = rectifier(left, right)
    result = engine.predict(left, right)
    c = calibration
    return result, disparity_to_depth(result.disparity, c.fx, c.baseline, c.doffs, eps=DISPARITY_EPS)


def make_job(engine: StereoDepth, calibration: StereoCalibration, topics: Topics, types: ros.MessageTypes) -> _Job:
    own = engine.calibration is None and calibration.needs_rectification
    search, delta = disparity_range(engine)
    return _Job(engine, calibration, calibration.rectifier() if own else None, topics, types, search, delta)


def _run_pair(job: _Job, lmsg: Any, rmsg: Any) -> tuple[Any, np.ndarray, float]:
    """StereoResult, depth (m, 0 invalid) and the StereoDepth latency (rectification to depth, s) of one pair."""
    names, engine, c = job.topics.names, job.engine, job.calibration
    left = ros.message_to_numpy(lmsg, names["left"], max_pixels=engine.max_pixels)
    right = ros.message_to_numpy(rmsg, names["right"], max_pixels=engine.max_pixels)
    (lh, lw), (rh, rw) = left.shape[:2], right.shape[:2]
    if (lh, lw) != (rh, rw):
        raise FatalPair(InputError(f"left {names['left']} is {lw}x{lh} but right {names['right']} is {rw}x{rh}; "
                                    "they must match"))
    if c.image_size is not None and c.image_size != (lw, lh):
        raise FatalPair(CalibrationError(f"{c.source}: calibration is for {c.image_size[0]}x{c.image_size[1]} images "
                                          f"but {names['left']} is {lw}x{lh}"))
    t0 = time.perf_counter()
    result, depth = pair_depth(engine, c, job.rectifier, left, right)
    return result, depth, time.perf_counter() - t0


class _Sink:
    """The output bag, owned by one worker thread (sqlite3 objects must stay on the thread that made
    them): it opens the writer, then runs the queued output work (build, serialise, write) in order,
    overlapping the next pair's decoding and inference, and closes or aborts the writer at
    :meth:`finish`. The first error of the worker is raised in the caller's thread."""

    def __init__(self, kind: BagKind, path: Path, output_ns: str, copy_from: Sequence[Any], depth: int = 2) -> None:
        self.out: OutBag | None = None
        #: the output arrays, reused from pair to pair (this thread serialises a pair's messages before the next)
        self.build = ros.ResultMessageBuilder() if bag.FAST_OUTPUT else ros.result_messages
        self.conns: dict[str, Any] = {}
        self.copies: dict[int, Any] = {}
        self.queue: queue.Queue = queue.Queue(maxsize=depth)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._work, name="dtd-bag-writer", daemon=True)
        self.thread.start()
        self.put(functools.partial(self._open, kind, path, output_ns, copy_from))

    def _open(self, kind: BagKind, path: Path, output_ns: str, copy_from: Sequence[Any]) -> None:
        self.out = OutBag(kind, path, fast=bag.FAST_OUTPUT)
        self.out.open()
        self.conns = {name: self.out.add(f"{output_ns}/{name}", msgtype) for name, msgtype in OUTPUT_TYPES.items()}
        self.copies = {c.id: self.out.copy(c) for c in copy_from}

    def _work(self) -> None:
        while not isinstance(task := self.queue.get(), bool):
            if self.error is None:
                try:
                    task()
                except BaseException as exc:  # handed to the caller's thread and raised there
                    self.error = exc
        if self.out is not None:  # task is the ok flag of finish()
            try:
                self.out.writer.close() if task and self.error is None else self.out.writer.abort()
            except BaseException as exc:
                self.error = self.error or exc
                with contextlib.suppress(Exception):
                    self.out.writer.abort()

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def put(self, task: Callable[[], None]) -> None:
        self._raise()
        self.queue.put(task)

    def copy(self, conn_id: int, t: int, raw: Any) -> None:
        self.put(lambda: self.out.writer.write(self.copies[conn_id], t, raw))

    def finish(self, ok: bool) -> None:
        """Close (``ok``) or abort the bag after the queued work; with ``ok``, raise the worker's first error."""
        self.queue.put(ok)
        self.thread.join()
        if ok:
            self._raise()


def _publish(job: _Job, sink: _Sink, t_left: int, header: Any, result: Any, depth: np.ndarray) -> None:
    """The four output messages of a pair, written at the left image's bag time (on the sink's thread)."""
    msgs = sink.build(result.disparity, result.mask, depth, header, job.calibration, job.types,
                      colors=result.left_rgb, search_range=job.search_range, delta_d=job.delta_d)
    for name, msg in msgs.items():
        sink.out.write(sink.conns[name], t_left, msg, OUTPUT_TYPES[name])


@dataclass
class PairStats:
    done: int = 0
    skipped: list[SkippedPair] = field(default_factory=list)
    latency: float = 0.0
    wall: float = 0.0
    written: int = 0
    #: backend_label of what ran each pair (``onnx (cpu)``, ``sgm``), in order of first use
    backends: dict[str, None] = field(default_factory=dict)


def emit_pair(job: _Job, reader: Any, plan: Plan, stats: PairStats, sink: _Sink, left: tuple[int, int, Any, str],
               right: tuple[int, int, Any, str]) -> None:
    """Decode and run one pair ((index, bag time, raw, msgtype) per side), queue its output; a bad message skips it."""
    from rosbags.highlevel import AnyReaderError

    li, t_left, raw_l, type_l = left
    if li in plan.skip:
        stats.skipped.append(plan.skip[li])
        return
    try:
        try:
            lmsg, rmsg = reader.deserialize(raw_l, type_l), reader.deserialize(right[2], right[3])
        except AnyReaderError as exc:
            raise InputError(f"cannot deserialise ({first_line(exc)})") from None
        result, depth, latency = _run_pair(job, lmsg, rmsg)
    except DTDError as exc:
        stats.skipped.append(SkippedPair(t_left, f"pair at bag time {t_left / 1e9:.6f} s: {exc}", exc.exit_code))
        return
    sink.put(functools.partial(_publish, job, sink, t_left, lmsg.header, result, depth))
    stats.done += 1
    stats.written += len(OUTPUT_TYPES)
    stats.latency += latency
    stats.backends.setdefault(backend_label(result.backend, result.provider))


def walk_pairs(reader: Any, plan: Plan, topics: Topics, connections: Sequence[Any], path: str, *,
               on_pair: Callable[[tuple[int, int, Any, str], tuple[int, int, Any, str]], None],
               on_message: Callable[[Any, int, Any], None] | None = None, window: tuple[int, int, dict] | None = None,
               progress: bool | None = False, label: str = "dtd-infer --bag") -> None:
    """Pass 2's reading order: every message of ``connections`` in bag order goes to ``on_message``, and each
    planned pair to ``on_pair(left, right)`` ((frame index, bag time, raw, msgtype) per side) as soon as both
    of its frames have been read. ``window`` ``(start, stop, offsets)``: read bag times ``[start, stop)`` only,
    ``offsets`` being each side's frames before ``start`` (a part of :mod:`dtd_runtime.ros.parts`)."""
    start, stop, offsets = window if window is not None else (None, None, {s: 0 for s in SIDES})
    pending: dict[tuple[str, int], tuple[int, int, Any, str]] = {}
    seen = {s: offsets[s] for s in SIDES}
    total = sum(max(c.msgcount, 0) for c in connections) if window is None else 0
    with progress_bar(total, label, enabled=progress) as bar:
        for conn, t, raw in read_messages(reader, connections, path, start=start, stop=stop):
            bar.update()
            if on_message is not None:
                on_message(conn, t, raw)
            side = topics.role(conn.topic)
            partner = plan.partner[side].get(seen[side]) if side in SIDES else None
            if side in SIDES:
                seen[side] += 1
            if partner is None:
                continue
            other = "right" if side == "left" else "left"
            mine = (seen[side] - 1, t, raw, conn.msgtype)  # raw stays valid: rosbags hands out immutable buffers
            if (other, partner) not in pending:
                pending[(side, mine[0])] = mine
                continue
            theirs = pending.pop((other, partner))
            on_pair(*((mine, theirs) if side == "left" else (theirs, mine)))


def _write(reader: Any, job: _Job, plan: Plan, connections: Sequence[Any], sink: _Sink, copy_input: bool,
           progress: bool | None, path: str) -> PairStats:
    """Pass 2 (module docstring): pairs are run as soon as both frames have been read."""
    stats = PairStats()
    t0 = time.perf_counter()

    def copy(conn: Any, t: int, raw: Any) -> None:
        sink.copy(conn.id, t, raw)
        stats.written += 1

    try:
        walk_pairs(reader, plan, job.topics, connections, path, progress=progress,
                   on_message=copy if copy_input else None,
                   on_pair=lambda left, right: emit_pair(job, reader, plan, stats, sink, left, right))
    except BaseException:
        sink.finish(ok=False)
        raise
    sink.finish(ok=True)
    stats.wall = time.perf_counter() - t0
    return stats


# ---- the library call ---------------------------------------------------------------
@dataclass(frozen=True)
class BagSummary:
    """What :func:`process_bag` did. Latencies in seconds (``nan`` when no pair ran)."""

    input: str
    output: str
    kind: BagKind
    pairs_done: int
    skipped: tuple[SkippedPair, ...]
    unmatched_left: int
    unmatched_right: int
    #: mean StereoDepth time per pair (rectification, network or SGM, depth)
    mean_latency_s: float
    #: wall time of the run (second pass: reading, decoding, StereoDepth, writing) per pair done; the
    #: messages are built and written on a worker thread, overlapping the next pair's inference
    mean_pair_s: float
    messages_written: int
    calibration: str
    #: what ran the pairs, as the image-file summary names it (:func:`dtd_runtime.backends.backend_label`):
    #: ``onnx (cpu)``, ``onnx (cuda)``, ``openvino``, ``sgm`` (comma-separated if it changed)
    backend: str = ""

    def lines(self) -> list[str]:
        """The summary as printed by ``dtd-infer --bag``: one line, then one per skipped pair."""
        head = (f"{self.input} -> {self.output} ({self.kind}): {self.pairs_done} pairs done, {len(self.skipped)} "
                f"skipped, unmatched frames: {self.unmatched_left} left, {self.unmatched_right} right; "
                f"{self.backend}: mean latency {self.mean_latency_s * 1000:.1f} ms (StereoDepth), "
                f"{self.mean_pair_s * 1000:.1f} ms per pair; calibration: {self.calibration}")
        return [head, *(f"  skipped: {s.reason}" for s in self.skipped)]


def read_plan(reader: Any, src: str, names: tuple[str, str, str | None, str | None], need_info: bool,
              copy_input: bool, sync_tolerance_ms: float, progress: bool | None) -> tuple[Topics, list, Scan, Plan]:
    """Pass 1 (module docstring): the topics (left, right, left info, right info ``names``), their connections,
    the scan and the pair plan; InputError when no left and right frame pair up."""
    topics = find_topics(reader, src, *names, need_info, copy_input)
    connections = [c for c in reader.connections if c.topic in topics.names.values()]
    scan = scan_bag(reader, connections, topics, src, progress)
    plan = plan_pairs(scan, topics, src, int(round(float(sync_tolerance_ms) * 1e6)), need_info)
    if not plan.partner["left"]:
        raise InputError(f"{src}: no left/right frames within {sync_tolerance_ms} ms of each other "
                         f"({len(scan.frames['left'])} left, {len(scan.frames['right'])} right frames)")
    return topics, connections, scan, plan


def check_some_done(src: str, done: int, skipped: Sequence[SkippedPair]) -> None:
    """The error of a bag of which no pair ran (its first skip's kind), before anything is written."""
    if done == 0:
        first = skipped[0] if skipped else SkippedPair(0, "no pair ran")
        err = {c.exit_code: c for c in (InputError, CalibrationError)}.get(first.exit_code, InputError)
        raise err(f"{src}: no pair could be processed, nothing written; first: {first.reason}")


def check_args(engine: Any, output_ns: str, sync_tolerance_ms: float, *, need_engine: bool = True) -> str:
    """The output namespace checked; ``need_engine=False`` (planning the parts of a bag): no engine yet."""
    if need_engine or engine is not None:
        if not isinstance(engine, StereoDepth):
            raise UsageError(f"engine must be a StereoDepth, got {type(engine).__name__}")
        if engine.color_order != "rgb":
            raise UsageError("process_bag decodes messages to RGB: build the StereoDepth with color_order='rgb'")
    try:
        tol = float(sync_tolerance_ms)
    except (TypeError, ValueError):
        raise UsageError(f"sync tolerance {sync_tolerance_ms!r} is not a number") from None
    if not 0 <= tol < 1e6:
        raise UsageError(f"sync tolerance {sync_tolerance_ms!r} ms must be in [0, 1e6)")
    ns = "/" + str(output_ns).strip("/")
    if not re.fullmatch(r"/[A-Za-z_][\w/]*", ns) or "//" in ns:
        raise UsageError(f"output namespace {output_ns!r} is not a valid ROS name (e.g. /dtd)")
    return ns


def process_bag(in_path: str | os.PathLike, out_path: str | os.PathLike, engine: StereoDepth, left_topic: str,
                right_topic: str, left_info_topic: str | None = None, right_info_topic: str | None = None,
                calibration: StereoCalibration | str | os.PathLike | None = None, output_ns: str = "/dtd",
                sync_tolerance_ms: float = 5.0, copy_input: bool = False,
                progress: bool | None = None) -> BagSummary:
    """Run ``engine`` over the stereo pairs of a bag and write the results to a new bag (module docstring).

    ``calibration`` (or a calibration file path) overrides the bag's camera_info; so does a
    StereoDepth built with one. ``copy_input`` also copies the image topics and their camera_info topics.
    ``progress``: None draws a bar on stderr when it is a terminal. Raises :class:`InputError`,
    :class:`CalibrationError`, :class:`OutputError` or :class:`UsageError` with nothing written
    at ``out_path``; pairs with an undecodable message are skipped and listed in the summary.
    """
    require_rosbags()
    ns = check_args(engine, output_ns, sync_tolerance_ms)
    kind, src, out = bag_kind(in_path), str(in_path), Path(out_path)
    check_output(out, kind)
    need_info = calibration is None and engine.calibration is None
    with open_reader(in_path) as reader:
        topics, connections, scan, plan = read_plan(reader, src, (left_topic, right_topic, left_info_topic,
                                                                  right_info_topic), need_info, copy_input,
                                                    sync_tolerance_ms, progress)
        calib = choose_calibration(calibration, engine, scan if need_info else None, topics, src)
        job = make_job(engine, calib, topics, ros.MessageTypes.from_typestore(typestore(kind.ros_version)))
        with temporary_bag(out) as tmp:
            try:
                sink = _Sink(kind, tmp, ns, connections if copy_input else ())
                stats = _write(reader, job, plan, connections, sink, copy_input, progress, src)
            except FatalPair as fatal:
                raise fatal.error from None
            except (OSError, *write_errors()) as exc:
                raise OutputError(f"cannot write {str(out)!r}: {getattr(exc, 'strerror', None) or exc}") from None
            skipped = (*plan.undecodable, *stats.skipped)
            check_some_done(src, stats.done, skipped)
    n = stats.done
    return BagSummary(input=src, output=str(out), kind=kind, pairs_done=n, skipped=skipped,
                      unmatched_left=plan.unmatched["left"], unmatched_right=plan.unmatched["right"],
                      mean_latency_s=stats.latency / n, mean_pair_s=stats.wall / n,
                      messages_written=stats.written, calibration=calib.source, backend=", ".join(stats.backends))
