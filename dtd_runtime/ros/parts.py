""":func:`process_bag` in parts, so that one long bag spreads over many workers (``dtd-batch``; our addition).

The result is the bag ``process_bag`` writes, byte for byte:

1. :func:`plan_parts` (one task): pass 1 of ``process_bag`` (scan, pair plan, calibration), then a
   raw pass listing the pairs in the order ``process_bag`` emits them (when the later frame of a
   pair has been read). They are cut into ranges of consecutive pairs (:class:`BagPart`), each with
   the bag-time window that holds its frames and each side's count of frames before that window.
2. :func:`run_part` (where an engine is): reads only its window, runs its pairs and writes their
   serialised output messages, the bytes ``process_bag`` hands its writer, to a part file, under a
   temporary name and then renamed, so a rerun writes the same file and a killed one none.
3. :func:`merge_parts` (one task): reads the bag in ``process_bag``'s order again, copying the input
   messages when asked, and writes each pair's messages from the part files where ``process_bag``
   writes them; the output bag appears under its name when complete. The part files are removed.

A part file is a sequence of records, one per pair in emission order: an 8-byte little-endian
length and a JSON header (left frame index, status, bag time, stamp, latency, backend, worker,
skip reason, the lengths of its messages), then the serialised messages.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Iterator

from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import OutputError, UsageError
from dtd_runtime.ros import bag
from dtd_runtime.ros import messages as ros
from dtd_runtime.ros.bag import (OUTPUT_TYPES, SIDES, BagKind, OutBag, ReusedSerializer, bag_kind, check_output,
                                 open_reader, require_rosbags, temporary_bag, typestore, write_errors)
from dtd_runtime.ros.process import (BagSummary, FatalPair, PairStats, check_args, check_some_done, choose_calibration,
                                     emit_pair, make_job, read_plan, walk_pairs)
from dtd_runtime.ros.sync import Plan, SkippedPair, Topics
from dtd_runtime.stereo import StereoDepth

_LEN = struct.Struct("<Q")
#: pairs per part by default: small enough to spread a bag and to lose little when a worker dies, large
#: enough that reopening the bag (a seek to the part's window) costs nothing beside the pairs
PART_PAIRS = 8


@dataclass(frozen=True)
class BagPart:
    """Consecutive pairs of a bag: their left frame indices, the bag-time window ``[start, stop)`` ns holding
    both frames of each, and each side's frames before ``start``."""

    index: int
    lefts: frozenset[int]
    start: int
    stop: int
    offsets: dict[str, int]


@dataclass(frozen=True)
class PartsPlan:
    """What every part and the merge need (picklable: it travels to the workers)."""

    input: str
    output: str
    kind: BagKind
    topics: Topics
    plan: Plan
    calibration: StereoCalibration
    output_ns: str
    copy_input: bool
    parts: tuple[BagPart, ...]
    #: the part files' folder, beside the output (removed by the merge)
    parts_dir: str

    def part_file(self, index: int) -> Path:
        return Path(self.parts_dir) / f"part-{index:05d}.bin"


def _connections(reader: Any, topics: Topics) -> list[Any]:
    return [c for c in reader.connections if c.topic in topics.names.values()]


def plan_parts(in_path: str | os.PathLike, out_path: str | os.PathLike, left_topic: str, right_topic: str,
               left_info_topic: str | None = None, right_info_topic: str | None = None,
               calibration: StereoCalibration | str | os.PathLike | None = None, output_ns: str = "/dtd",
               sync_tolerance_ms: float = 5.0, copy_input: bool = False, part_pairs: int | None = None,
               spread: int = 1) -> PartsPlan:
    """Pass 1 of :func:`process_bag` (same checks, same errors, nothing written) and the pairs cut into parts
    of at most ``part_pairs`` consecutive pairs (None: :data:`PART_PAIRS`, fewer when that leaves fewer than
    ``spread`` parts, so that a short bag still spreads over ``spread`` workers). The engine is not needed:
    the bag is calibrated by ``calibration`` or its camera_info."""
    require_rosbags()
    if part_pairs is not None and (not isinstance(part_pairs, int) or part_pairs < 1):
        raise UsageError(f"pairs per bag part must be an integer >= 1, got {part_pairs!r}")
    ns = check_args(None, output_ns, sync_tolerance_ms, need_engine=False)
    kind, src, out = bag_kind(in_path), str(in_path), Path(out_path)
    check_output(out, kind)
    need_info = calibration is None
    with open_reader(in_path) as reader:
        topics, connections, scan, plan = read_plan(reader, src, (left_topic, right_topic, left_info_topic,
                                                                  right_info_topic), need_info, copy_input,
                                                    sync_tolerance_ms, False)
        calib = choose_calibration(calibration, None, scan if need_info else None, topics, src)
        order: list[tuple[int, int, int]] = []  # (left index, first and last bag time of its frames)
        walk_pairs(reader, plan, topics, connections, src,
                   on_pair=lambda left, right: order.append((left[0], min(left[1], right[1]), max(left[1], right[1]))))
    times = {s: [f.bag_time for f in scan.frames[s]] for s in SIDES}
    parts = []
    n = part_pairs or max(1, min(PART_PAIRS, -(-len(order) // max(int(spread), 1))))
    for k in range(0, len(order), n):
        chunk = order[k:k + n]
        start, stop = min(c[1] for c in chunk), max(c[2] for c in chunk) + 1
        parts.append(BagPart(len(parts), frozenset(c[0] for c in chunk), start, stop,
                             {s: sum(t < start for t in times[s]) for s in SIDES}))
    return PartsPlan(input=src, output=str(out), kind=kind, topics=topics, plan=plan, calibration=calib,
                     output_ns=ns, copy_input=copy_input, parts=tuple(parts),
                     parts_dir=str(out.parent / f".{out.name}.parts"))


class _PartSink:
    """Stands in for process_bag's writer thread: serialises each pair's messages at once, as that thread does."""

    def __init__(self, kind: BagKind) -> None:
        store = typestore(kind.ros_version)
        self.build = ros.ResultMessageBuilder() if bag.FAST_OUTPUT else ros.result_messages
        self.serialize = (ReusedSerializer(store, kind.ros_version) if bag.FAST_OUTPUT else
                          store.serialize_cdr if kind.ros_version == 2 else store.serialize_ros1)
        self.conns = {name: name for name in OUTPUT_TYPES}
        self.out = self
        self.messages: list[tuple[str, int, bytes]] = []

    def put(self, task: Any) -> None:
        task()

    def write(self, conn: str, t: int, msg: Any, msgtype: str) -> None:
        self.messages.append((conn, t, bytes(self.serialize(msg, msgtype))))


def _record(handle: BinaryIO, head: dict[str, Any], blobs: list[bytes]) -> None:
    data = json.dumps({**head, "sizes": [len(b) for b in blobs]}, sort_keys=True).encode()
    handle.write(_LEN.pack(len(data)) + data)
    for blob in blobs:
        handle.write(blob)


def _records(path: Path) -> Iterator[tuple[dict[str, Any], list[bytes]]]:
    try:
        with open(path, "rb") as handle:
            while size := handle.read(_LEN.size):
                head = json.loads(handle.read(_LEN.unpack(size)[0]))
                blobs = [handle.read(n) for n in head["sizes"]]
                if any(len(b) != n for b, n in zip(blobs, head["sizes"])):
                    raise OutputError(f"{path}: part file is truncated")
                yield head, blobs
    except (OSError, ValueError) as exc:
        raise OutputError(f"cannot read the part file {str(path)!r}: {getattr(exc, 'strerror', None) or exc}") from None


@dataclass(frozen=True)
class PartResult:
    index: int
    pairs_done: int
    skipped: int
    latency_s: float
    wall_s: float
    worker: str


def run_part(parts: PartsPlan, index: int, engine: StereoDepth, worker: str = "") -> PartResult:
    """Run part ``index`` of ``parts`` with ``engine`` and write its part file (module docstring); a pair that
    concerns the whole bag (left and right sizes, the calibration's) raises its error, as process_bag does.
    ``worker``: who ran it, as the caller names its workers (dtd-batch: host:pid), in every pair's record."""
    check_args(engine, parts.output_ns, 0)
    part, t0 = parts.parts[index], time.perf_counter()
    types = ros.MessageTypes.from_typestore(typestore(parts.kind.ros_version))
    job = make_job(engine, parts.calibration, parts.topics, types)
    stats, sink = PairStats(), _PartSink(parts.kind)
    path = parts.part_file(index)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open_reader(parts.input) as reader, open(tmp, "wb") as handle:
            def on_pair(left: tuple[int, int, Any, str], right: tuple[int, int, Any, str]) -> None:
                if left[0] not in part.lefts:
                    return
                skipped, latency = len(stats.skipped), stats.latency
                emit_pair(job, reader, parts.plan, stats, sink, left, right)
                head: dict[str, Any] = {"left": left[0], "bag_time": left[1], "worker": worker}
                if len(stats.skipped) > skipped:
                    s = stats.skipped[-1]
                    head.update(status="skipped", stamp_ns=s.stamp_ns, reason=s.reason, exit_code=s.exit_code)
                    _record(handle, head, [])
                    return
                names = [m[0] for m in sink.messages]
                head.update(status="done", names=names, times=[m[1] for m in sink.messages],
                            latency=stats.latency - latency, backend=next(reversed(stats.backends)))
                _record(handle, head, [m[2] for m in sink.messages])
                sink.messages.clear()

            walk_pairs(reader, parts.plan, parts.topics, _connections(reader, parts.topics), parts.input,
                       on_pair=on_pair, window=(part.start, part.stop, part.offsets))
        os.replace(tmp, path)
    except FatalPair as fatal:
        raise fatal.error from None
    except OSError as exc:
        raise OutputError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return PartResult(index, stats.done, len(stats.skipped), stats.latency, time.perf_counter() - t0, worker)


def merge_parts(parts: PartsPlan, wall_s: float = float("nan")) -> tuple[BagSummary, list[dict[str, Any]]]:
    """The output bag from the part files (module docstring): (the summary ``process_bag`` would give, one row
    per pair: left frame index, bag time, header stamp ns, status, error, latency, worker). ``wall_s``: the
    parts' summed wall time, for the summary's time per pair. Raises as process_bag does when no pair ran."""
    require_rosbags()
    out = Path(parts.output)
    records = (rec for part in parts.parts for rec in _records(parts.part_file(part.index)))
    rows: list[dict[str, Any]] = []
    stats = PairStats()
    with open_reader(parts.input) as reader, temporary_bag(out) as tmp:
        connections = _connections(reader, parts.topics)
        try:
            sink = OutBag(parts.kind, tmp, fast=bag.FAST_OUTPUT)
            sink.open()
        except (OSError, *write_errors()) as exc:
            raise OutputError(f"cannot write {str(out)!r}: {getattr(exc, 'strerror', None) or exc}") from None
        ok = False
        try:
            conns = {name: sink.add(f"{parts.output_ns}/{name}", msgtype) for name, msgtype in OUTPUT_TYPES.items()}
            copies = {c.id: sink.copy(c) for c in connections} if parts.copy_input else {}

            def copy(conn: Any, t: int, raw: Any) -> None:
                sink.writer.write(copies[conn.id], t, raw)
                stats.written += 1

            def on_pair(left: tuple[int, int, Any, str], right: tuple[int, int, Any, str]) -> None:
                head, blobs = next(records, (None, None))
                if head is None or head["left"] != left[0]:
                    raise OutputError(f"{parts.parts_dir}: the part files do not match the bag's pairs")
                row = {k: head.get(k) for k in ("left", "bag_time", "worker")}
                if head["status"] == "skipped":
                    stats.skipped.append(SkippedPair(head["stamp_ns"], head["reason"], head["exit_code"]))
                    rows.append({**row, "stamp_ns": head["stamp_ns"], "status": "failed", "error": head["reason"],
                                 "exit_code": head["exit_code"], "latency": 0.0})
                    return
                for name, t, blob in zip(head["names"], head["times"], blobs):
                    sink.writer.write(conns[name], t, blob)
                stats.done += 1
                stats.written += len(blobs)
                stats.latency += head["latency"]
                stats.backends.setdefault(head["backend"])
                lmsg = reader.deserialize(left[2], left[3])
                rows.append({**row, "stamp_ns": ros.stamp_ns(lmsg.header), "status": "done", "error": "",
                             "exit_code": 0, "latency": head["latency"]})

            walk_pairs(reader, parts.plan, parts.topics, connections, parts.input,
                       on_message=copy if parts.copy_input else None, on_pair=on_pair)
            if next(records, None) is not None:
                raise OutputError(f"{parts.parts_dir}: the part files hold more pairs than the bag")
            ok = True
        except (OSError, *write_errors()) as exc:
            raise OutputError(f"cannot write {str(out)!r}: {exc}") from None
        finally:
            sink.writer.close() if ok else sink.writer.abort()
        skipped = (*parts.plan.undecodable, *stats.skipped)
        check_some_done(parts.input, stats.done, skipped)
    shutil.rmtree(parts.parts_dir, ignore_errors=True)
    n, plan = stats.done, parts.plan
    summary = BagSummary(input=parts.input, output=str(out), kind=parts.kind, pairs_done=n, skipped=skipped,
                         unmatched_left=plan.unmatched["left"], unmatched_right=plan.unmatched["right"],
                         mean_latency_s=stats.latency / n, mean_pair_s=wall_s / n, messages_written=stats.written,
                         calibration=parts.calibration.source, backend=", ".join(stats.backends))
    return summary, rows
