"""The MCAP fast path of the output bag: large records written straight to the file (private; our addition).

rosbags' ``McapWriter.write`` copies each message through three ``BytesIO`` before it reaches the
file. :func:`mcap_direct_writer` replaces ``storage.write`` of a rosbags ``McapWriter`` with one
that writes a message which closes the chunk straight to the file, byte for byte what rosbags'
own path writes (tests/runtime/test_rosbag_output.py). It reproduces rosbags' chunking, so it is
used only with the rosbags versions in :data:`MCAP_DIRECT_VERSIONS`; any other version takes
rosbags' own path.
"""

from __future__ import annotations

import collections
import functools
import io
import struct
from typing import Any, Callable

#: rosbags versions whose McapWriter chunking :func:`mcap_direct_writer` reproduces byte for byte (tested)
MCAP_DIRECT_VERSIONS = ("0.11.",)


@functools.lru_cache(maxsize=None)
def _rosbags_version() -> str:
    from importlib.metadata import version

    return version("rosbags")


def mcap_direct_writer(storage: Any) -> Callable[[Any, int, Any], None] | None:
    """A ``write`` for rosbags' McapWriter ``storage`` that writes a message which closes the chunk
    (the chunk would exceed 1 MiB) straight to the file, byte for byte what ``McapWriter.write``
    followed by ``close_chunk`` writes, without copying the data through three ``BytesIO``.
    None where this rosbags' writer is not the one reproduced (version, compression, attributes)."""
    needed = ("chunk", "chunks", "bio", "channel_stats", "compression", "message_start_time", "message_end_time")
    if (type(storage).__name__ != "McapWriter" or not all(hasattr(storage, a) for a in needed)
            or storage.compression != "" or not _rosbags_version().startswith(MCAP_DIRECT_VERSIONS)):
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
