"""Bag throughput: pairs/s through ``process_bag`` against the same pairs as image files and as bare inference.

    python -m benchmarks.bag_throughput [--model dtd.onnx ...] [--no-sgm] [--pairs 24] [--repeats 3]
                                        [--size 640x480] [--note TEXT]
                                        [--out benchmarks/results/bag_throughput_<machine>_<date>.json]

The pairs are raw (distorted) mono8 views (default 640x480) of the synthetic rig of
dtd_testing/synthetic.py (the ``tests`` package is plain numpy/OpenCV and imports from the
repository root, like ``benchmarks``), with the CameraInfo pair camera_calibration would publish.
For SGM and for every ``--model``, three paths over the same ``--pairs`` pairs, each timed
``--repeats`` times in one process, interleaved (the order rotates from repeat to repeat; the
minimum is kept, as the machine may be shared):

* ``inference``: ``StereoDepth.predict`` on the decoded arrays (rectification and depth included);
* ``files``: the pairs as PNG files, read with ``read_image``, ``predict``, and the disparity,
  depth and mask written atomically (``--save npy,depth,mask`` of dtd-infer);
* ``bag``: ``process_bag`` over an MCAP bag of the pairs (open and scan, pairing, decoding,
  ``predict``, the four output messages built, serialised and written, the output bag closed and
  renamed into place); after it, ``bag1``: the same over a bag of one pair.

The goal is ``bag / inference - 1 <= 5 %`` over the whole run (``overhead_bag_vs_inference``,
the bag's fixed costs included); exit code 1 otherwise. The fixed costs (rosbags opening the
bag, scanning it, writing its index and metadata.yaml) do not grow with the bag: per pair, a bag
costs ``(bag - bag1) / (pairs - 1)`` (``overhead_bag_per_pair_vs_inference`` against
``inference / pairs``), and ``bag_fixed_s = bag1 - that``. ``overhead_bag_vs_inference_median_paired``: the median over
repeats of each repeat's bag / inference (both measured back to back).
``overhead_bag_outside_stereodepth_median``: within each bag run, its wall time over its own
StereoDepth time (``BagSummary.mean_latency_s``), median over repeats: what the bag path adds
around inference, free of the load changing between runs; ``stereodepth_in_bag_vs_inference``:
the bag runs' StereoDepth time against the inference path's (the output thread's interference). ``cpu_overhead_bag_vs_inference`` compares the process CPU time
(all threads): the extra work, which the bag path's output thread does beside the inference.
On a shared machine, run it at a raised priority (``nice -n -10``) when the other jobs are niced.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from dtd_runtime.bench.latency import machine_info, machine_slug
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.io.image import read_image
from dtd_runtime.io.files import write_bytes_atomic, write_files_atomic
from dtd_runtime.ros import process_bag
from dtd_runtime.stereo import StereoDepth
from dtd_testing import synthetic
from dtd_testing.bags import (LEFT, MS, RIGHT, camera_infos, scaled_rig, stereo_messages,
                                           write_bag)

GOAL = 0.05
PATHS = ("inference", "files", "bag", "bag1")


def _npy(array: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def run_inference(engine: StereoDepth, pairs: list[tuple[np.ndarray, np.ndarray]]) -> float:
    t0 = time.perf_counter()
    for left, right in pairs:
        engine.predict(left, right)
    return time.perf_counter() - t0


def run_files(engine: StereoDepth, files: list[tuple[Path, Path]], out: Path) -> float:
    t0 = time.perf_counter()
    for left, right in files:
        result = engine.predict(read_image(left), read_image(right))
        mask_png = cv2.imencode(".png", np.where(result.mask, 255, 0).astype(np.uint8))[1].tobytes()
        write_files_atomic({out / f"{left.stem}_disparity.npy": _npy(result.disparity),
                            out / f"{left.stem}_depth.npy": _npy(result.depth),
                            out / f"{left.stem}_mask.png": mask_png})
    return time.perf_counter() - t0


def run_bag(engine: StereoDepth, bag: Path, out: Path, stereo: list[float] | None = None) -> float:
    """Wall time of ``process_bag``; appends its StereoDepth time (sum over the pairs) to ``stereo``."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    summary = process_bag(bag, out, engine, LEFT, RIGHT, progress=False)
    elapsed = time.perf_counter() - t0
    assert summary.pairs_done and not summary.skipped, summary.lines()
    if stereo is not None:
        stereo.append(summary.mean_latency_s * summary.pairs_done)
    return elapsed


def prepare(folder: Path, n: int, size: tuple[int, int] = (640, 480)):
    """The rig's raw pair n times: arrays, PNG files, MCAP bags with camera_info (n pairs, 1 pair), the calibration."""
    rig = scaled_rig(*size)
    left, right = synthetic.render_pair(rig)
    infos = camera_infos(rig)
    calib = StereoCalibration.from_camera_info(*[dict(i, distortion_model="plumb_bob", width=rig.size[0],
                                                      height=rig.size[1]) for i in infos])
    files = []
    for i in range(n):
        for side, img in (("left", left), ("right", right)):
            (folder / side).mkdir(exist_ok=True)
            write_bytes_atomic(folder / side / f"{i:04d}.png", cv2.imencode(".png", img)[1].tobytes())
        files.append((folder / "left" / f"{i:04d}.png", folder / "right" / f"{i:04d}.png"))
    stamps = [1_700_000_000 * 1_000_000_000 + i * 100 * MS for i in range(n)]
    bags = [write_bag(folder / name, "mcap", stereo_messages(left, right, infos, rig.size, s))
            for name, s in (("in", stamps), ("in1", stamps[:1]))]
    return [(left, right)] * n, files, bags, calib


def measure(name: str, make_engine, calib, pairs, files, bags, folder: Path, repeats: int) -> dict:
    calibrated, plain = make_engine(calib), make_engine(None)  # plain: the bag's camera_info calibrates
    calibrated.predict(*pairs[0])  # warm-up (first onnxruntime run, SGBM allocation)
    plain.predict(*pairs[0])
    times: dict[str, list[float]] = {k: [] for k in PATHS}
    cpu: dict[str, list[float]] = {k: [] for k in PATHS}  # process CPU time (all threads, user + system)
    stereo_in_bag: list[float] = []  # the bag runs' own StereoDepth time (BagSummary.mean_latency_s * pairs)
    (folder / "files_out").mkdir(exist_ok=True)
    runs = {"inference": lambda: run_inference(calibrated, pairs),
            "files": lambda: run_files(calibrated, files, folder / "files_out"),
            "bag": lambda: run_bag(plain, bags[0], folder / "out", stereo_in_bag),
            "bag1": lambda: run_bag(plain, bags[1], folder / "out")}
    def timed(path: str) -> None:
        c0 = _cpu_seconds()
        times[path].append(runs[path]())
        cpu[path].append(_cpu_seconds() - c0)

    for rep in range(repeats):
        k = rep % 3  # rotate inference / files / bag+bag1, so drift hits every path alike
        for path in (PATHS[k:3] + PATHS[:k]):
            timed(path)
            if path == "bag":
                timed("bag1")
    best = {k: min(v) for k, v in times.items()}
    n = len(pairs)
    per_pair = (best["bag"] - best["bag1"]) / (n - 1) if n > 1 else float("nan")
    row = {"engine": name, "backend": calibrated.backend, "provider": calibrated.provider,
           "precision": calibrated.precision, "pairs": n, "repeats": repeats,
           "seconds_min": best, "seconds_all": times, "cpu_seconds_all": cpu,
           "bag_stereodepth_seconds_all": stereo_in_bag,
           "pairs_per_s": {k: n / best[k] for k in PATHS[:3]},
           "bag_per_pair_s": per_pair, "bag_fixed_s": best["bag1"] - per_pair,
           "overhead_bag_vs_inference": best["bag"] / best["inference"] - 1,
           "overhead_bag_per_pair_vs_inference": per_pair / (best["inference"] / n) - 1,
           "overhead_files_vs_inference": best["files"] / best["inference"] - 1,
           "overhead_bag_vs_files": best["bag"] / best["files"] - 1,
           # the same repeat's bag / inference, median over repeats (robust to load that changes between repeats)
           "overhead_bag_vs_inference_median_paired": float(np.median(np.array(times["bag"])
                                                                      / np.array(times["inference"]))) - 1,
           # within each bag run: the time around its StereoDepth calls (reading, decoding, pairing, fixed
           # costs, waiting for the output thread) over those calls, median over repeats; and the bag's
           # StereoDepth time against the inference path's (the output thread slowing inference down)
           "overhead_bag_outside_stereodepth_median": float(np.median(np.array(times["bag"]) / np.array(stereo_in_bag)))
           - 1,
           "stereodepth_in_bag_vs_inference": min(stereo_in_bag) / best["inference"] - 1,
           # extra CPU work of the bag path (its output thread overlaps the next pair's inference)
           "cpu_overhead_bag_vs_inference": min(cpu["bag"]) / max(min(cpu["inference"]), 1e-9) - 1}
    print(f"{name}: inference {n / best['inference']:.2f} pairs/s, files {n / best['files']:.2f}, bag "
          f"{n / best['bag']:.2f}; bag overhead {row['overhead_bag_vs_inference'] * 100:+.1f} % over inference, "
          f"per pair {row['overhead_bag_per_pair_vs_inference'] * 100:+.1f} % (fixed {row['bag_fixed_s']:.2f} s "
          f"per bag), {row['overhead_bag_vs_files'] * 100:+.1f} % over files; median of the repeats' bag / "
          f"inference {row['overhead_bag_vs_inference_median_paired'] * 100:+.1f} %; around StereoDepth "
          f"{row['overhead_bag_outside_stereodepth_median'] * 100:+.1f} %, its StereoDepth vs inference "
          f"{row['stereodepth_in_bag_vs_inference'] * 100:+.1f} %; CPU time "
          f"{row['cpu_overhead_bag_vs_inference'] * 100:+.1f} %", flush=True)
    return row


def _cpu_seconds() -> float:
    return time.process_time()  # the process's CPU time, all threads, user + system


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not WIDTHxHEIGHT") from None
    if w < 64 or h < 48:
        raise argparse.ArgumentTypeError(f"size {text!r} is below 64x48")
    return w, h


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", action="append", default=[], help="exported DTD .onnx (repeatable)")
    p.add_argument("--pairs", type=int, default=24)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--size", type=_size, default=(640, 480), metavar="WxH", help="image size (default 640x480)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-sgm", action="store_true", help="only the --model engines")
    p.add_argument("--note", default="", help="free text kept in the JSON (e.g. that the machine was shared)")
    p.add_argument("--out", help="results JSON (default benchmarks/results/bag_throughput_<machine>_<date>.json)")
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bag_throughput_") as tmp:
        folder = Path(tmp)
        pairs, files, bags, calib = prepare(folder, args.pairs, args.size)
        engines = [] if args.no_sgm else [("sgm", lambda c: StereoDepth(backend="sgm", calibration=c))]
        engines += [(m, lambda c, m=m: StereoDepth(model=m, calibration=c, threads=args.threads)) for m in args.model]
        for name, make in engines:
            rows.append(measure(name, make, calib, pairs, files, bags, folder, args.repeats))
    out = Path(args.out or f"benchmarks/results/bag_throughput_{machine_slug()}_{dt.date.today().isoformat()}.json")
    command = " ".join(["python -m benchmarks.bag_throughput", *(argv if argv is not None else sys.argv[1:])])
    machine = machine_info()
    report = {"benchmark": "bag_throughput", "command": command, "cpu": machine["cpu"], "machine": machine,
              "note": args.note, "image_size": list(args.size), "pairs": args.pairs, "repeats": args.repeats,
              "goal_overhead": GOAL, "results": rows}
    write_bytes_atomic(out, (json.dumps(report, indent=2) + "\n").encode())
    print(f"-> {out}")
    return 0 if all(r["overhead_bag_vs_inference"] <= GOAL for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
