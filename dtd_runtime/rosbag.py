"""Stereo depth over a ROS bag, written to a new bag: :func:`process_bag` (``dtd-infer --bag``).

Needs the optional extra ``[ros]`` (the pure-Python ``rosbags`` package; ROS itself is not
needed). Input: a ROS 2 bag folder (``metadata.yaml``, storage ``mcap`` or ``sqlite3``; a bare
``.mcap``/``.db3`` file too) or a ROS 1 ``.bag`` file, told apart by the path. Left and right
image topics hold ``sensor_msgs/Image`` or ``CompressedImage`` (:mod:`dtd_runtime.ros`).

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

import bisect
import collections
import contextlib
import functools
import io
import os
import queue
import re
import shutil
import struct
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from dtd_runtime import ros
from dtd_runtime.backends import backend_label
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import CalibrationError, DTDError, InputError, OutputError, UsageError, first_line, require_extra
from dtd_runtime.geometry import disparity_to_depth
from dtd_runtime.progress import progress_bar
from dtd_runtime.stereo import DISPARITY_EPS, StereoDepth

#: output topic suffix -> message type
OUTPUT_TYPES = {
    "depth": "sensor_msgs/msg/Image",
    "disparity": "stereo_msgs/msg/DisparityImage",
    "points": "sensor_msgs/msg/PointCloud2",
    "mask": "sensor_msgs/msg/Image",
}
_SIDES = ("left", "right")


def require_rosbags() -> None:
    """:class:`UsageError` naming the ``[ros]`` extra unless ``rosbags`` is importable."""
    require_extra("rosbags.highlevel", "reading ROS bags", "ros")


def _read_errors() -> tuple[type[BaseException], ...]:
    """What rosbags (and the storage libraries under it) raise on a damaged bag."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    from rosbags.serde import SerdeError

    errors: list[type[BaseException]] = [AnyReaderError, ReaderError1, ReaderError2, SerdeError, OSError, EOFError,
                                         struct.error, UnicodeDecodeError]
    with contextlib.suppress(ImportError):
        import apsw  # the sqlite3 storage's driver

        errors.append(apsw.Error)
    return tuple(errors)


def _write_errors() -> tuple[type[BaseException], ...]:
    from rosbags.rosbag1 import WriterError as WriterError1
    from rosbags.rosbag2 import WriterError as WriterError2

    return WriterError1, WriterError2


# ---- input and output kinds ---------------------------------------------------
@dataclass(frozen=True)
class BagKind:
    """``ros_version`` 1 or 2; ``storage`` ``"mcap"`` or ``"sqlite3"`` for ROS 2, None for ROS 1."""

    ros_version: int
    storage: str | None = None

    def __str__(self) -> str:
        return "ROS 1 bag" if self.ros_version == 1 else f"ROS 2 bag ({self.storage})"


def bag_kind(path: str | os.PathLike) -> BagKind:
    """The kind of the bag at ``path``; :class:`InputError` if it is none."""
    p = Path(path)
    if p.is_dir():
        meta = p / "metadata.yaml"
        try:
            text = meta.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            raise InputError(f"{str(path)!r}: a folder without a readable metadata.yaml is not a ROS 2 bag") from None
        match = re.search(r"^\s*storage_identifier:\s*['\"]?([\w.-]+)", text, re.M)
        storage = match.group(1) if match else None
        if storage not in ("mcap", "sqlite3"):
            raise InputError(f"{str(path)!r}: ROS 2 bag storage {storage!r} is not supported "
                             "(expected mcap or sqlite3)")
        return BagKind(2, storage)
    if p.is_file():
        kinds = {".bag": BagKind(1), ".mcap": BagKind(2, "mcap"), ".db3": BagKind(2, "sqlite3")}
        if p.suffix.lower() in kinds:
            return kinds[p.suffix.lower()]
        raise InputError(f"{str(path)!r}: not a ROS bag (expected a ROS 2 bag folder with metadata.yaml, "
                         "a .mcap/.db3 file or a ROS 1 .bag file)")
    raise InputError(f"{str(path)!r}: no such bag file or folder")


def _check_output(out: Path, kind: BagKind) -> None:
    if kind.ros_version == 1 and out.suffix != ".bag":
        raise UsageError(f"--out-bag {str(out)!r}: the output of a ROS 1 bag is a ROS 1 bag, its name must end in .bag")
    if kind.ros_version == 2 and out.suffix.lower() in (".bag", ".mcap", ".db3"):
        raise UsageError(f"--out-bag {str(out)!r}: the output of a ROS 2 bag is a bag folder; give a name without "
                         f"{out.suffix}")
    if out.exists() or out.is_symlink():
        raise OutputError(f"output bag {str(out)!r} exists already; remove it or choose another name")
    if not out.parent.is_dir():
        raise OutputError(f"output folder {str(out.parent)!r} does not exist or is not a folder")


@contextlib.contextmanager
def _temporary_bag(out: Path) -> Iterator[Path]:
    """A path to write the bag at, inside a temporary folder next to ``out``; renamed to ``out`` on success."""
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    except OSError as exc:
        raise OutputError(f"cannot write into {str(out.parent)!r}: {exc.strerror or exc}") from None
    try:
        yield tmp / out.name
        try:
            os.replace(tmp / out.name, out)
        except OSError as exc:
            raise OutputError(f"cannot write {str(out)!r}: {exc.strerror or exc}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@functools.lru_cache(maxsize=None)
def _typestore(ros_version: int) -> Any:
    """The typestore of the output messages, one per process (its serializers are compiled on first use)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE if ros_version == 2 else Stores.ROS1_NOETIC)


#: build, serialise and write the output messages into reused buffers, large MCAP records straight
#: to the file (:class:`_OutBag`); False: rosbags' own path (a new array and bytes object per message)
FAST_OUTPUT = True
#: rosbags versions whose McapWriter chunking :func:`_mcap_direct_writer` reproduces byte for byte (tested)
_MCAP_DIRECT_VERSIONS = ("0.11.",)


class _ReusedSerializer:
    """``typestore.serialize_cdr`` / ``serialize_ros1`` into one reused buffer per message type.

    The returned memoryview is overwritten by the next call for the same type, so the writer must
    have copied it by then (the rosbags writers copy the data in ``write``). The buffer is zeroed
    before each use, as rosbags' fresh ``bytearray`` is (alignment padding is never written).
    """

    def __init__(self, typestore: Any, ros_version: int) -> None:
        self.typestore, self.ros2 = typestore, ros_version == 2
        self.buffers: dict[str, tuple[bytearray, np.ndarray]] = {}

    def __call__(self, msg: Any, typename: str) -> memoryview:
        ts = self.typestore
        msgdef = ts.get_msgdef(typename)
        size = 4 + msgdef.getsize_cdr(0, msg, ts) if self.ros2 else msgdef.getsize_ros1(0, msg, ts)
        buf, zero = self.buffers.get(typename, (None, None))
        if buf is None or len(buf) != size:
            buf = bytearray(size)
            self.buffers[typename] = buf, np.frombuffer(buf, np.uint8)
        else:
            zero.fill(0)
        view = memoryview(buf)
        if self.ros2:  # CDR encapsulation header: plain CDR, native byte order
            view[0], view[1] = 0, int(sys.byteorder == "little")
            func = msgdef.serialize_cdr_le if sys.byteorder == "little" else msgdef.serialize_cdr_be
            end = 4 + func(view[4:], 0, msg, ts)
        else:
            end = msgdef.serialize_ros1(view, 0, msg, ts)
        if end != size:
            raise OutputError(f"serialising {typename}: {end} bytes written, {size} expected")
        return view


@functools.lru_cache(maxsize=None)
def _rosbags_version() -> str:
    from importlib.metadata import version

    return version("rosbags")


def _mcap_direct_writer(storage: Any) -> Callable[[Any, int, Any], None] | None:
    """A ``write`` for rosbags' McapWriter ``storage`` that writes a message which closes the chunk
    (the chunk would exceed 1 MiB) straight to the file, byte for byte what ``McapWriter.write``
    followed by ``close_chunk`` writes, without copying the data through three ``BytesIO``.
    None where this rosbags' writer is not the one reproduced (version, compression, attributes)."""
    needed = ("chunk", "chunks", "bio", "channel_stats", "compression", "message_start_time", "message_end_time")
    if (type(storage).__name__ != "McapWriter" or not all(hasattr(storage, a) for a in needed)
            or storage.compression != "" or not _rosbags_version().startswith(_MCAP_DIRECT_VERSIONS)):
        return None
    buffered = storage.write
    limit = 2 ** 20  # McapWriter closes the chunk once it holds more

    def write(connection: Any, timestamp: int, data: Any) -> None:
        chunk, st, cid = storage.chunk, storage, connection.id
        head = struct.pack("<BQHIQQ", 0x05, 22 + len(data), cid, 0, timestamp, timestamp)  # Message record
        if chunk.bio.tell() + len(head) + len(data) <= limit:
            buffered(connection, timestamp, data)
            return
        st.message_start_time = min(timestamp, st.message_start_time)
        st.message_end_time = max(timestamp, st.message_end_time)
        st.channel_stats[cid] += 1
        chunk.message_start_time = min(timestamp, chunk.message_start_time)
        chunk.message_end_time = max(timestamp, chunk.message_end_time)
        chunk.msgs[cid].append((timestamp, chunk.bio.tell()))
        pending = chunk.bio.getvalue()
        size = len(pending) + len(head) + len(data)  # uncompressed = "compressed" (no compression)
        fields = struct.pack("<QQQIIQ", chunk.message_start_time, chunk.message_end_time, size, 0, 0, size)
        chunk_start = st.bio.tell()
        st.bio.write(struct.pack("<BQ", 0x06, len(fields) + size) + fields + pending + head)  # Chunk record
        st.bio.write(data)
        chunk_end = st.bio.tell()
        offsets = []
        for channel, msgs in chunk.msgs.items():  # MessageIndex records
            offsets.append((channel, st.bio.tell()))
            entries = b"".join(struct.pack("<QQ", t, o) for t, o in msgs)
            st.bio.write(struct.pack("<BQHI", 0x07, 6 + len(entries), channel, len(entries)) + entries)
        index = io.BytesIO()  # the ChunkIndex record's body, written by McapWriter.close
        index.write(struct.pack("<QQQQI", chunk.message_start_time, chunk.message_end_time, chunk_start,
                                chunk_end - chunk_start, 10 * len(offsets)))
        index.write(b"".join(struct.pack("<HQ", channel, o) for channel, o in offsets))
        index.write(struct.pack("<QIQQ", st.bio.tell() - chunk_end, 0, size, size))
        st.chunks.append(index)
        st.chunk = type(chunk)(2 ** 63 - 1, 0, io.BytesIO(), collections.defaultdict(list))

    return write


class _OutBag:
    """A rosbags writer of ``kind`` at ``path``, its typestore and serializer.

    With ``fast`` (:data:`FAST_OUTPUT`), messages are serialised into reused buffers
    (:class:`_ReusedSerializer`) and an MCAP writer's large records go straight to the file
    (:func:`_mcap_direct_writer`); the bag's bytes are the same as rosbags' own path gives.
    """

    def __init__(self, kind: BagKind, path: Path, fast: bool = True) -> None:
        self.kind, self.fast = kind, fast
        self.typestore = _typestore(kind.ros_version)
        if kind.ros_version == 2:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if kind.storage == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin)
            self.serialize = self.typestore.serialize_cdr
        else:
            from rosbags.rosbag1 import Writer as Writer1

            self.writer = Writer1(path)
            self.serialize = self.typestore.serialize_ros1
        if fast:
            self.serialize = _ReusedSerializer(self.typestore, kind.ros_version)

    def open(self) -> None:
        self.writer.open()
        storage = getattr(self.writer, "storage", None)
        direct = _mcap_direct_writer(storage) if self.fast and storage is not None else None
        if direct is not None:
            storage.write = direct  # rosbags' Writer.write (checks, counts) calls storage.write

    def write(self, conn: Any, t: int, msg: Any, msgtype: str) -> None:
        self.writer.write(conn, t, self.serialize(msg, msgtype))

    def add(self, topic: str, msgtype: str) -> Any:
        return self.writer.add_connection(topic, msgtype, typestore=self.typestore)

    def copy(self, conn: Any) -> Any:
        """A connection like the input's ``conn`` (its own definition and hash, QoS / caller id)."""
        from rosbags.interfaces import MessageDefinitionFormat

        if conn.msgdef.format == MessageDefinitionFormat.NONE or not conn.digest:
            return self.add(conn.topic, conn.msgtype)
        if self.kind.ros_version == 2:
            return self.writer.add_connection(conn.topic, conn.msgtype, msgdef=conn.msgdef.data, rihs01=conn.digest,
                                              offered_qos_profiles=conn.ext.offered_qos_profiles)
        return self.writer.add_connection(conn.topic, conn.msgtype, msgdef=conn.msgdef.data, md5sum=conn.digest,
                                          callerid=conn.ext.callerid, latching=conn.ext.latching)


# ---- reading --------------------------------------------------------------------
@contextlib.contextmanager
def _open_reader(path: str | os.PathLike) -> Iterator[Any]:
    from rosbags.highlevel import AnyReader

    errors = _read_errors()
    try:
        reader = AnyReader([Path(path)])
        reader.open()
    except errors as exc:
        raise InputError(f"{str(path)!r}: cannot read the bag ({first_line(exc)})") from None
    try:
        yield reader
    finally:
        with contextlib.suppress(*errors):
            reader.close()


def _messages(reader: Any, connections: Sequence[Any], path: str) -> Iterator[tuple[Any, int, bytes]]:
    """``reader.messages`` with a damaged bag turned into one :class:`InputError`."""
    errors = _read_errors()
    it = reader.messages(connections=connections)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except errors as exc:
            raise InputError(f"{path}: the bag is truncated or unreadable ({first_line(exc)})") from None
        yield item


@dataclass(frozen=True)
class _Topics:
    """Topic of each role ("left", "right", "left_info", "right_info"; infos absent with a given calibration)."""

    names: dict[str, str]

    def role(self, topic: str) -> str:
        return next(r for r, t in self.names.items() if t == topic)


def _find_topics(reader: Any, path: str, left: str, right: str, left_info: str | None, right_info: str | None,
                 need_info: bool, copy_input: bool) -> _Topics:
    """The topics read; camera_info ones when they calibrate, or (if present) to be copied with ``copy_input``."""
    topics = reader.topics
    listing = ", ".join(f"{n} ({i.msgtype})" for n, i in sorted(topics.items())) or "no topics"
    if left == right:
        raise UsageError(f"left and right topics are both {left!r}")
    names = {"left": left, "right": right}
    if (left_info is None) != (right_info is None):
        raise UsageError("give both --left-info-topic and --right-info-topic (or --calib FILE)")
    explicit = left_info is not None
    if not explicit:  # the camera_info next to each image topic, as image_transport publishes it
        left_info, right_info = (t.rsplit("/", 1)[0] + "/camera_info" if "/" in t else "camera_info"
                                 for t in (left, right))
    if not need_info and copy_input:  # copied along when the bag has them, not used
        names.update({r: t for r, t in (("left_info", left_info), ("right_info", right_info))
                      if topics.get(t) is not None and topics[t].msgtype == ros.CAMERA_INFO_TYPE})
    if need_info:
        if not explicit and (left_info not in topics or right_info not in topics):
            raise CalibrationError(f"{path}: no calibration: the bag has no {left_info} / {right_info}; give "
                                   f"--left-info-topic and --right-info-topic or --calib FILE (topics: {listing})")
        names.update(left_info=left_info, right_info=right_info)
    for role, topic in names.items():
        if topic not in topics:
            raise InputError(f"{path}: no topic {topic!r} ({role.replace('_', ' ')}); the bag has: {listing}")
        msgtype = topics[topic].msgtype
        expected = (ros.CAMERA_INFO_TYPE,) if role.endswith("info") else ros.IMAGE_TYPES
        if msgtype not in expected:
            raise InputError(f"{path}: topic {topic} holds {msgtype}, not {' or '.join(expected)}")
    return _Topics(names)


@dataclass
class _Frame:
    bag_time: int
    stamp: int | None  # header stamp, ns; None: undecodable
    size: tuple[int, int] | None = None  # (width, height) of a raw Image
    error: str = ""


@dataclass
class _Scan:
    frames: dict[str, list[_Frame]] = field(default_factory=lambda: {s: [] for s in _SIDES})
    #: per side, (bag time, camera_info_key or None when undecodable) in bag order
    infos: dict[str, list[tuple[int, tuple | None]]] = field(default_factory=lambda: {s: [] for s in _SIDES})
    first_info: dict[str, Any] = field(default_factory=dict)
    messages: int = 0


def _scan(reader: Any, connections: Sequence[Any], topics: _Topics, path: str, progress: bool | None) -> _Scan:
    """Pass 1: stamps, sizes and encodings of the image frames, camera_info keys (module docstring)."""
    from rosbags.highlevel import AnyReaderError

    scan = _Scan()
    with progress_bar(sum(max(c.msgcount, 0) for c in connections), "scanning bag", enabled=progress) as bar:
        for conn, t, raw in _messages(reader, connections, path):
            scan.messages += 1
            bar.update()
            role = topics.role(conn.topic)
            side = role.split("_")[0]
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except AnyReaderError as exc:
                if role.endswith("info"):
                    scan.infos[side].append((t, None))
                else:
                    scan.frames[side].append(_Frame(t, None, error=f"cannot deserialise ({first_line(exc)})"))
                continue
            if role.endswith("info"):
                scan.infos[side].append((t, ros.camera_info_key(msg)))
                scan.first_info.setdefault(side, msg)
                continue
            ros.check_encoding(msg, conn.topic)  # UnsupportedEncodingError: the whole bag
            size = None if conn.msgtype.endswith("CompressedImage") else (int(msg.width), int(msg.height))
            scan.frames[side].append(_Frame(t, ros.stamp_ns(msg.header), size))
    return scan


def match_stamps(left: Sequence[int | None], right: Sequence[int | None], tolerance_ns: int) -> list[tuple[int, int]]:
    """(left index, right index) of frames that are each other's nearest stamp within ``tolerance_ns``.

    None stamps never pair. Every other frame pairs at most once; one with no partner in reach
    stays unmatched (never paired with a far-off frame).
    """
    def sorted_stamps(stamps: Sequence[int | None]) -> list[tuple[int, int]]:
        return sorted((s, i) for i, s in enumerate(stamps) if s is not None)

    def nearest(pool: list[tuple[int, int]], keys: list[int], s: int) -> tuple[int, int] | None:
        k = bisect.bisect_left(keys, s)
        cands = [pool[j] for j in (k - 1, k) if 0 <= j < len(pool)]
        return min(cands, key=lambda c: (abs(c[0] - s), c[0], c[1])) if cands else None

    lp, rp = sorted_stamps(left), sorted_stamps(right)
    lk, rk = [s for s, _ in lp], [s for s, _ in rp]
    pairs = []
    for s, i in lp:
        r = nearest(rp, rk, s)
        if r is None or abs(r[0] - s) > tolerance_ns:
            continue
        back = nearest(lp, lk, r[0])
        if back is not None and back[1] == i:
            pairs.append((i, r[1]))
    return pairs


# ---- planning -------------------------------------------------------------------
@dataclass(frozen=True)
class SkippedPair:
    """A pair (or frame) not processed: left stamp (or bag time) in ns, the reason, its error's exit code."""

    stamp_ns: int
    reason: str
    exit_code: int = InputError.exit_code


@dataclass(frozen=True)
class _Plan:
    partner: dict[str, dict[int, int]]  # side -> frame index -> partner's frame index
    skip: dict[int, SkippedPair]  # left index -> why the pair is skipped before decoding
    unmatched: dict[str, int]
    undecodable: tuple[SkippedPair, ...]


def _info_changed(scan: _Scan, side: str) -> Callable[[int], int | None]:
    """bag time -> bag time of the camera_info in force then when it differs from the side's first one, else None."""
    infos = scan.infos[side]
    if side not in scan.first_info or not infos:
        return lambda bag_time: None
    ref = ros.camera_info_key(scan.first_info[side])
    times = [t for t, _ in infos]

    def changed(bag_time: int) -> int | None:
        t, key = infos[max(bisect.bisect_right(times, bag_time) - 1, 0)]
        return t if key != ref else None
    return changed


def _plan(scan: _Scan, topics: _Topics, path: str, tolerance_ns: int, check_infos: bool) -> _Plan:
    lf, rf = scan.frames["left"], scan.frames["right"]
    pairs = match_stamps([f.stamp for f in lf], [f.stamp for f in rf], tolerance_ns)
    skip: dict[int, SkippedPair] = {}
    changed = {side: _info_changed(scan, side) if check_infos else (lambda bag_time: None) for side in _SIDES}
    for li, ri in pairs:
        a, b = lf[li], rf[ri]
        if a.size is not None and b.size is not None and a.size != b.size:
            raise InputError(f"{path}: left {topics.names['left']} is {a.size[0]}x{a.size[1]} but right "
                             f"{topics.names['right']} is {b.size[0]}x{b.size[1]} (stamp {a.stamp / 1e9:.6f} s); "
                             "they must match")
        for side, frame in (("left", a), ("right", b)):
            since = changed[side](frame.bag_time)
            if since is not None and li not in skip:
                skip[li] = SkippedPair(a.stamp, f"pair at bag time {a.bag_time / 1e9:.6f} s: "
                                       f"{topics.names[side + '_info']} changed at bag time "
                                       f"{since / 1e9:.6f} s (differs from the first camera_info, used for the "
                                       "calibration)", CalibrationError.exit_code)
    undecodable = tuple(SkippedPair(f.bag_time, f"{topics.names[side]} message at bag time {f.bag_time / 1e9:.6f} s: "
                                    f"{f.error}") for side in _SIDES for f in scan.frames[side] if f.stamp is None)
    paired = len(pairs)
    return _Plan(partner={"left": dict(pairs), "right": {r: l for l, r in pairs}}, skip=skip,
                 unmatched={s: sum(f.stamp is not None for f in scan.frames[s]) - paired for s in _SIDES},
                 undecodable=undecodable)


def _choose_calibration(calibration: StereoCalibration | str | os.PathLike | None, engine: StereoDepth,
                        scan: _Scan | None, topics: _Topics, path: str) -> StereoCalibration:
    if isinstance(calibration, (str, os.PathLike)):
        calibration = StereoCalibration.from_file(calibration)
    if calibration is not None:
        if not isinstance(calibration, StereoCalibration):
            raise UsageError(f"calibration must be a StereoCalibration or a file path, "
                             f"got {type(calibration).__name__}")
        return calibration
    if engine.calibration is not None:
        return engine.calibration
    assert scan is not None  # camera_info topics were read
    for side in _SIDES:
        if side not in scan.first_info:
            raise CalibrationError(f"{path}: no decodable message on {topics.names[side + '_info']}; "
                                   "give --calib FILE")
    return StereoCalibration.from_camera_info(scan.first_info["left"], scan.first_info["right"],
                                              source=(topics.names["left_info"], topics.names["right_info"]))


# ---- running ----------------------------------------------------------------------
class _FatalPair(Exception):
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
    topics: _Topics
    types: ros.MessageTypes
    search_range: tuple[float, float] | None
    delta_d: float


def _job(engine: StereoDepth, calibration: StereoCalibration, topics: _Topics, types: ros.MessageTypes) -> _Job:
    own = engine.calibration is None and calibration.needs_rectification
    if engine.backend == "sgm":
        lo = float(engine.sgm_params.min_disparity)
        search, delta = (lo, lo + engine.sgm_params.num_disparities), 1.0 / 16
    else:
        search, delta = None, 0.0  # network: any disparity up to the image width, continuous
    return _Job(engine, calibration, calibration.rectifier() if own else None, topics, types, search, delta)


def _run_pair(job: _Job, lmsg: Any, rmsg: Any) -> tuple[Any, np.ndarray, float]:
    """StereoResult, depth (m, 0 invalid) and the StereoDepth latency (rectification to depth, s) of one pair."""
    names, engine, c = job.topics.names, job.engine, job.calibration
    left = ros.message_to_numpy(lmsg, names["left"], max_pixels=engine.max_pixels)
    right = ros.message_to_numpy(rmsg, names["right"], max_pixels=engine.max_pixels)
    (lh, lw), (rh, rw) = left.shape[:2], right.shape[:2]
    if (lh, lw) != (rh, rw):
        raise _FatalPair(InputError(f"left {names['left']} is {lw}x{lh} but right {names['right']} is {rw}x{rh}; "
                                    "they must match"))
    if c.image_size is not None and c.image_size != (lw, lh):
        raise _FatalPair(CalibrationError(f"{c.source}: calibration is for {c.image_size[0]}x{c.image_size[1]} images "
                                          f"but {names['left']} is {lw}x{lh}"))
    t0 = time.perf_counter()
    if engine.calibration is None:
        if job.rectifier is not None:
            left, right = job.rectifier(left, right)
        result = engine.predict(left, right)
        depth = disparity_to_depth(result.disparity, c.fx, c.baseline, c.doffs, eps=DISPARITY_EPS)
    else:
        result = engine.predict(left, right)
        depth = result.depth
    return result, depth, time.perf_counter() - t0


class _Sink:
    """The output bag, owned by one worker thread (sqlite3 objects must stay on the thread that made
    them): it opens the writer, then runs the queued output work (build, serialise, write) in order,
    overlapping the next pair's decoding and inference, and closes or aborts the writer at
    :meth:`finish`. The first error of the worker is raised in the caller's thread."""

    def __init__(self, kind: BagKind, path: Path, output_ns: str, copy_from: Sequence[Any], depth: int = 2) -> None:
        self.out: _OutBag | None = None
        #: the output arrays, reused from pair to pair (this thread serialises a pair's messages before the next)
        self.build = ros.ResultMessageBuilder() if FAST_OUTPUT else ros.result_messages
        self.conns: dict[str, Any] = {}
        self.copies: dict[int, Any] = {}
        self.queue: queue.Queue = queue.Queue(maxsize=depth)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._work, name="dtd-bag-writer", daemon=True)
        self.thread.start()
        self.put(functools.partial(self._open, kind, path, output_ns, copy_from))

    def _open(self, kind: BagKind, path: Path, output_ns: str, copy_from: Sequence[Any]) -> None:
        self.out = _OutBag(kind, path, fast=FAST_OUTPUT)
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
class _Stats:
    done: int = 0
    skipped: list[SkippedPair] = field(default_factory=list)
    latency: float = 0.0
    wall: float = 0.0
    written: int = 0
    #: backend_label of what ran each pair (``onnx (cpu)``, ``sgm``), in order of first use
    backends: dict[str, None] = field(default_factory=dict)


def _emit_pair(job: _Job, reader: Any, plan: _Plan, stats: _Stats, sink: _Sink, left: tuple[int, int, Any, str],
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


def _write(reader: Any, job: _Job, plan: _Plan, connections: Sequence[Any], sink: _Sink, copy_input: bool,
           progress: bool | None, path: str) -> _Stats:
    """Pass 2 (module docstring): pairs are run as soon as both frames have been read."""
    stats = _Stats()
    t0 = time.perf_counter()
    pending: dict[tuple[str, int], tuple[int, int, Any, str]] = {}
    seen = {s: 0 for s in _SIDES}
    try:
        with progress_bar(sum(max(c.msgcount, 0) for c in connections), "dtd-infer --bag", enabled=progress) as bar:
            for conn, t, raw in _messages(reader, connections, path):
                bar.update()
                if copy_input:
                    sink.copy(conn.id, t, raw)
                    stats.written += 1
                side = job.topics.role(conn.topic)
                partner = plan.partner[side].get(seen[side]) if side in _SIDES else None
                if side in _SIDES:
                    seen[side] += 1
                if partner is None:
                    continue
                other = "right" if side == "left" else "left"
                mine = (seen[side] - 1, t, raw, conn.msgtype)  # raw stays valid: rosbags hands out immutable buffers
                if (other, partner) not in pending:
                    pending[(side, mine[0])] = mine
                    continue
                theirs = pending.pop((other, partner))
                _emit_pair(job, reader, plan, stats, sink, *((mine, theirs) if side == "left" else (theirs, mine)))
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


def _check_args(engine: Any, output_ns: str, sync_tolerance_ms: float) -> str:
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
    ns = _check_args(engine, output_ns, sync_tolerance_ms)
    kind, src, out = bag_kind(in_path), str(in_path), Path(out_path)
    _check_output(out, kind)
    need_info = calibration is None and engine.calibration is None
    with _open_reader(in_path) as reader:
        topics = _find_topics(reader, src, left_topic, right_topic, left_info_topic, right_info_topic, need_info,
                              copy_input)
        connections = [c for c in reader.connections if c.topic in topics.names.values()]
        scan = _scan(reader, connections, topics, src, progress)
        plan = _plan(scan, topics, src, int(round(float(sync_tolerance_ms) * 1e6)), need_info)
        if not plan.partner["left"]:
            raise InputError(f"{src}: no left/right frames within {sync_tolerance_ms} ms of each other "
                             f"({len(scan.frames['left'])} left, {len(scan.frames['right'])} right frames)")
        calib = _choose_calibration(calibration, engine, scan if need_info else None, topics, src)
        job = _job(engine, calib, topics, ros.MessageTypes.from_typestore(_typestore(kind.ros_version)))
        with _temporary_bag(out) as tmp:
            try:
                sink = _Sink(kind, tmp, ns, connections if copy_input else ())
                stats = _write(reader, job, plan, connections, sink, copy_input, progress, src)
            except _FatalPair as fatal:
                raise fatal.error from None
            except (OSError, *_write_errors()) as exc:
                raise OutputError(f"cannot write {str(out)!r}: {getattr(exc, 'strerror', None) or exc}") from None
            skipped = (*plan.undecodable, *stats.skipped)
            if stats.done == 0:
                first = skipped[0] if skipped else SkippedPair(0, "no pair ran")
                err = {c.exit_code: c for c in (InputError, CalibrationError)}.get(first.exit_code, InputError)
                raise err(f"{src}: no pair could be processed, nothing written; first: {first.reason}")
    n = stats.done
    return BagSummary(input=src, output=str(out), kind=kind, pairs_done=n, skipped=skipped,
                      unmatched_left=plan.unmatched["left"], unmatched_right=plan.unmatched["right"],
                      mean_latency_s=stats.latency / n, mean_pair_s=stats.wall / n,
                      messages_written=stats.written, calibration=calib.source, backend=", ".join(stats.backends))
