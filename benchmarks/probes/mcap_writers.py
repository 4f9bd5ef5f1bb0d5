"""Probe: the cost of writing dtd-infer --bag's output messages to MCAP with three writers.

(a) rosbags' McapWriter with the package's direct path for large records (dtd_runtime.ros._mcap),
(b) rosbags' McapWriter as it ships, (c) the ``mcap`` package's writer (``pip install mcap``), all
uncompressed, 1 MiB chunks, the same pre-serialised CDR messages of a WxH pair (depth, disparity,
points, mask). Prints and records the median seconds per pair over --repeats runs.

    python -m benchmarks.probes.mcap_writers --pairs 40 --width 320 --height 240 --repeats 5
"""

from __future__ import annotations

import argparse
import logging
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.results_file import write_record
from dtd_runtime.bench.latency import machine_info


def messages(width: int, height: int) -> list[tuple[str, bytes]]:
    rng = np.random.default_rng(0)
    sizes = {"depth": width * height * 4, "disparity": width * height * 4 + 120, "points": width * height * 16 + 200,
             "mask": width * height + 80}
    return [(f"/dtd/{name}", rng.integers(0, 256, n, dtype=np.uint8).tobytes()) for name, n in sizes.items()]


def write_rosbags(path: Path, msgs, pairs: int, direct: bool) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from dtd_runtime.ros.bag import typestore
    from dtd_runtime.ros._mcap import mcap_direct_writer

    writer = Writer(path, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    if direct:
        fast = mcap_direct_writer(writer.storage)
        assert fast is not None, "this rosbags version has no direct path"
        writer.storage.write = fast
    ts = typestore(2)
    conns = {t: writer.add_connection(t, "sensor_msgs/msg/Image", typestore=ts) for t, _ in msgs}
    for i in range(pairs):
        for topic, data in msgs:
            writer.write(conns[topic], 10**9 + i * 10**8, data)
    writer.close()


def write_mcap_package(path: Path, msgs, pairs: int) -> None:
    from mcap.writer import CompressionType, Writer

    path.mkdir()
    with open(path / "out.mcap", "wb") as f:
        w = Writer(f, chunk_size=2 ** 20, compression=CompressionType.NONE)
        w.start(profile="ros2", library="probe")
        schema = w.register_schema("sensor_msgs/msg/Image", "ros2msg", b"")
        chans = {t: w.register_channel(t, "cdr", schema) for t, _ in msgs}
        for i in range(pairs):
            t = 10**9 + i * 10**8
            for topic, data in msgs:
                w.add_message(chans[topic], log_time=t, data=data, publish_time=t)
        w.finish()


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=40)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    msgs = messages(args.width, args.height)
    writers = {"rosbags+direct": lambda d: write_rosbags(d, msgs, args.pairs, True),
               "rosbags": lambda d: write_rosbags(d, msgs, args.pairs, False),
               "mcap-package": lambda d: write_mcap_package(d, msgs, args.pairs)}
    times: dict[str, list[float]] = {k: [] for k in writers}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for name, fn in writers.items():  # interleaved: drift hits every writer alike
                out = Path(tmp) / f"{name}_{r}"
                t0 = time.perf_counter()
                fn(out)
                times[name].append((time.perf_counter() - t0) / args.pairs)
    from importlib.metadata import version

    result = {name: {"median_ms_per_pair": 1000 * statistics.median(v), "runs_ms": [1000 * x for x in v]}
              for name, v in times.items()}
    for name, r in result.items():
        print(f"{name:16s} {r['median_ms_per_pair']:7.2f} ms per pair")
    write_record({"machine": machine_info(), "pairs": args.pairs, "size": [args.width, args.height],
                  "bytes_per_pair": sum(len(d) for _, d in msgs), "rosbags": version("rosbags"),
                  "mcap": version("mcap"), "writers": result}, "mcap_writers", args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
