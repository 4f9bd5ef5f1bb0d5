"""Which frames of a bag pair up: the first pass over the bag (scan), stereo pairing, the plan of pairs.

A left and a right frame pair up when they are each other's nearest header stamp and differ by
at most the sync tolerance; other frames are counted as unmatched, never paired with a far-off
frame. A frame seen while a camera_info differing from the first one is in force is skipped with
that reason, never mixed. An unsupported encoding, left/right of different sizes, a missing topic
or a non-image topic stop the scan, before any output exists.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from dtd_runtime.errors import CalibrationError, InputError, UsageError, first_line
from dtd_runtime.io.progress import progress_bar
from dtd_runtime.ros import messages as ros
from dtd_runtime.ros.bag import SIDES, read_messages


@dataclass(frozen=True)
class Topics:
    """Topic of each role ("left", "right", "left_info", "right_info"; infos absent with a given calibration)."""

    names: dict[str, str]

    def role(self, topic: str) -> str:
        return next(r for r, t in self.names.items() if t == topic)


def find_topics(reader: Any, path: str, left: str, right: str, left_info: str | None, right_info: str | None,
                 need_info: bool, copy_input: bool) -> Topics:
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
    return Topics(names)


@dataclass
class Frame:
    bag_time: int
    stamp: int | None  # header stamp, ns; None: undecodable
    size: tuple[int, int] | None = None  # (width, height) of a raw Image
    error: str = ""


@dataclass
class Scan:
    frames: dict[str, list[Frame]] = field(default_factory=lambda: {s: [] for s in SIDES})
    #: per side, (bag time, camera_info_key or None when undecodable) in bag order
    infos: dict[str, list[tuple[int, tuple | None]]] = field(default_factory=lambda: {s: [] for s in SIDES})
    first_info: dict[str, Any] = field(default_factory=dict)
    messages: int = 0


def scan_bag(reader: Any, connections: Sequence[Any], topics: Topics, path: str, progress: bool | None) -> Scan:
    """Pass 1: stamps, sizes and encodings of the image frames, camera_info keys (module docstring)."""
    from rosbags.highlevel import AnyReaderError

    scan = Scan()
    with progress_bar(sum(max(c.msgcount, 0) for c in connections), "scanning bag", enabled=progress) as bar:
        for conn, t, raw in read_messages(reader, connections, path):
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
                    scan.frames[side].append(Frame(t, None, error=f"cannot deserialise ({first_line(exc)})"))
                continue
            if role.endswith("info"):
                scan.infos[side].append((t, ros.camera_info_key(msg)))
                scan.first_info.setdefault(side, msg)
                continue
            ros.check_encoding(msg, conn.topic)  # UnsupportedEncodingError: the whole bag
            size = None if conn.msgtype.endswith("CompressedImage") else (int(msg.width), int(msg.height))
            scan.frames[side].append(Frame(t, ros.stamp_ns(msg.header), size))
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


@dataclass(frozen=True)
class SkippedPair:
    """A pair (or frame) not processed: left stamp (or bag time) in ns, the reason, its error's exit code."""

    stamp_ns: int
    reason: str
    exit_code: int = InputError.exit_code


@dataclass(frozen=True)
class Plan:
    partner: dict[str, dict[int, int]]  # side -> frame index -> partner's frame index
    skip: dict[int, SkippedPair]  # left index -> why the pair is skipped before decoding
    unmatched: dict[str, int]
    undecodable: tuple[SkippedPair, ...]


def _info_changed(scan: Scan, side: str) -> Callable[[int], int | None]:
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


def plan_pairs(scan: Scan, topics: Topics, path: str, tolerance_ns: int, check_infos: bool) -> Plan:
    lf, rf = scan.frames["left"], scan.frames["right"]
    pairs = match_stamps([f.stamp for f in lf], [f.stamp for f in rf], tolerance_ns)
    skip: dict[int, SkippedPair] = {}
    changed = {side: _info_changed(scan, side) if check_infos else (lambda bag_time: None) for side in SIDES}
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
                                    f"{f.error}") for side in SIDES for f in scan.frames[side] if f.stamp is None)
    paired = len(pairs)
    return Plan(partner={"left": dict(pairs), "right": {r: l for l, r in pairs}}, skip=skip,
                 unmatched={s: sum(f.stamp is not None for f in scan.frames[s]) - paired for s in SIDES},
                 undecodable=undecodable)
