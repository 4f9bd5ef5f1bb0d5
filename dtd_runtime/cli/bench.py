"""``dtd-bench``: latency of an exported model (or SGM) through ``StereoDepth.predict`` and the bare session.

    dtd-bench --model M.onnx [--threads 2] [--runs 10] [--warmup 2] [--left L --right R] [--json out.json]
    dtd-bench --model M.onnx --backend openvino [--precision bf16] [...]
    dtd-bench --model M.onnx --providers tensorrt,cuda [--trt-fp16] [--trt-cache DIR] [...]
    dtd-bench --backend sgm [...]
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

from dtd_runtime.bench import BenchReport, benchmark
from dtd_runtime.backends import backend_label
from dtd_runtime.cli.common import ArgumentParser, add_backend_arguments, providers_from_args, run_cli
from dtd_runtime.errors import UsageError
from dtd_runtime.io import write_bytes_atomic


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="dtd-bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", help="exported DTD .onnx")
    add_backend_arguments(p)
    p.add_argument("--threads", type=int, default=2, help="inference threads (default 2)")
    p.add_argument("--runs", type=int, default=10, help="timed runs (default 10)")
    p.add_argument("--warmup", type=int, default=2, help="untimed warm-up runs (default 2)")
    p.add_argument("--left", help="left image (default: synthetic pair at the network size)")
    p.add_argument("--right", help="right image")
    p.add_argument("--json", metavar="FILE", help="write the full report as JSON")
    p.add_argument("--debug", action="store_true", help="tracebacks and debug logging")
    return p


def _line(name: str, t) -> str:
    return (f"{name:8s} p50 {t.p50 * 1e3:9.1f} ms  p90 {t.p90 * 1e3:9.1f} ms  mean {t.mean * 1e3:9.1f} ms  "
            f"std {t.std * 1e3:7.1f} ms  (n={t.runs})")


def _runtime(r: BenchReport) -> str:
    if r.backend == "openvino":
        return f"openvino {r.machine.get('openvino')}"
    return f"onnxruntime {r.machine.get('onnxruntime')}" + (f" on {r.provider}" if r.provider else "")


def format_report(r: BenchReport) -> str:
    lines = [f"dtd-bench: {backend_label(r.backend, r.provider)} {r.precision} {r.model or ''}".rstrip(),
             f"  network input {r.input_size[0]}x{r.input_size[1]}, image {r.image_size[0]}x{r.image_size[1]}, "
             f"{r.threads} threads, {_runtime(r)}, CPU {r.machine.get('cpu')}",
             "  " + _line("predict", r.predict)]
    if r.session is not None:
        lines.append("  " + _line("session", r.session))
    lines.append(f"  peak RSS {r.peak_rss_mb:.0f} MiB")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if bool(args.model) == (args.backend == "sgm"):
        raise UsageError("give exactly one of --model M.onnx or --backend sgm")
    if bool(args.left) != bool(args.right):
        raise UsageError("--left and --right go together")
    if args.threads < 1:
        raise UsageError(f"--threads {args.threads} must be >= 1")
    left = right = None
    if args.left:
        from dtd_runtime.image import read_image

        left, right = read_image(args.left), read_image(args.right)
    report = benchmark(args.model, backend=args.backend, threads=args.threads, runs=args.runs, warmup=args.warmup,
                       left=left, right=right, precision=args.precision, providers=providers_from_args(args))
    print(format_report(report))
    if args.json:
        write_bytes_atomic(args.json, (json.dumps(report.to_dict(), indent=2) + "\n").encode())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("dtd-bench", build_parser(), run, argv)


if __name__ == "__main__":
    sys.exit(main())
