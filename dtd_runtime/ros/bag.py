"""ROS bag input and output for :func:`dtd_runtime.ros.process_bag`: kinds, readers, the output writer.

Needs the optional extra ``[ros]`` (the pure-Python ``rosbags`` package; ROS itself is not
needed). A ROS 2 bag folder (``metadata.yaml``, storage ``mcap`` or ``sqlite3``; a bare
``.mcap``/``.db3`` file too) or a ROS 1 ``.bag`` file, told apart by the path. The output bag has
the input's kind and storage and is written under a temporary name next to its target, renamed
when complete (:func:`temporary_bag`).
"""

from __future__ import annotations

import contextlib
import functools
import os
import re
import shutil
import struct
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from dtd_runtime.errors import InputError, OutputError, UsageError, first_line, require_extra
from dtd_runtime.ros._mcap import mcap_direct_writer

OUTPUT_TYPES = {
    "depth": "sensor_msgs/msg/Image",
    "disparity": "stereo_msgs/msg/DisparityImage",
    "points": "sensor_msgs/msg/PointCloud2",
    "mask": "sensor_msgs/msg/Image",
}
SIDES = ("left", "right")


def require_rosbags() -> None:
    """:class:`UsageError` naming the ``[ros]`` extra unless ``rosbags`` is importable."""
    require_extra("rosbags.highlevel", "reading ROS bags", "ros")


def read_errors() -> tuple[type[BaseException], ...]:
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


def write_errors() -> tuple[type[BaseException], ...]:
    """What the rosbags writers raise."""
    from rosbags.rosbag1 import WriterError as WriterError1
    from rosbags.rosbag2 import WriterError as WriterError2

    return WriterError1, WriterError2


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


def check_output(out: Path, kind: BagKind) -> None:
    """UsageError / OutputError unless ``out`` is a new bag of the input's ``kind`` in an existing folder."""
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
def temporary_bag(out: Path) -> Iterator[Path]:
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
def typestore(ros_version: int) -> Any:
    """The typestore of the output messages, one per process (its serializers are compiled on first use)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE if ros_version == 2 else Stores.ROS1_NOETIC)


#: build, serialise and write the output messages into reused buffers, large MCAP records straight
#: to the file (:class:`OutBag`); False: rosbags' own path (a new array and bytes object per message)
FAST_OUTPUT = True

class ReusedSerializer:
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


class OutBag:
    """A rosbags writer of ``kind`` at ``path``, its typestore and serializer.

    With ``fast`` (:data:`FAST_OUTPUT`), messages are serialised into reused buffers
    (:class:`ReusedSerializer`) and an MCAP writer's large records go straight to the file
    (:func:`mcap_direct_writer`); the bag's bytes are the same as rosbags' own path gives.
    """

    def __init__(self, kind: BagKind, path: Path, fast: bool = True) -> None:
        self.kind, self.fast = kind, fast
        self.typestore = typestore(kind.ros_version)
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
            self.serialize = ReusedSerializer(self.typestore, kind.ros_version)

    def open(self) -> None:
        self.writer.open()
        storage = getattr(self.writer, "storage", None)
        direct = mcap_direct_writer(storage) if self.fast and storage is not None else None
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


@contextlib.contextmanager
def open_reader(path: str | os.PathLike) -> Iterator[Any]:
    """An open rosbags ``AnyReader`` of the bag at ``path``; a damaged bag is one :class:`InputError`."""
    from rosbags.highlevel import AnyReader

    errors = read_errors()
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


def read_messages(reader: Any, connections: Sequence[Any], path: str, start: int | None = None,
                  stop: int | None = None) -> Iterator[tuple[Any, int, bytes]]:
    """``reader.messages`` (bag times ``[start, stop)`` ns) with a damaged bag turned into one :class:`InputError`."""
    errors = read_errors()
    it = reader.messages(connections=connections, start=start, stop=stop)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except errors as exc:
            raise InputError(f"{path}: the bag is truncated or unreadable ({first_line(exc)})") from None
        yield item
