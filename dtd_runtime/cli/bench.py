"""``dtd-bench``: latency of an exported model (or SGM) through ``StereoDepth.predict`` and the bare session.

    dtd-bench --model M.onnx [--threads 2] [--runs 10] [--warmup 2] [--left L --right R] [--json out.json]
    dtd-bench --model M.onnx --backend openvino [--precision bf16] [...]
    dtd-bench --model M.onnx --providers tensorrt,cuda [--trt-fp16] [--trt-cache DIR] [...]
    dtd-bench --model M.onnx --precision fast [--fast-contract FILE] [--save-choice [FILE]] [...]
    dtd-bench --backend sgm [...]
    dtd-bench --contract OUT.json --model M.onnx --data HELD_BACK [--data DIR] [--latency CLASS=GLOB] [--contract-from R.json]

With ``--precision fast`` the report says which configuration was chosen, why, and its contract
figures; ``--json`` holds them under ``fast``; ``--save-choice`` also writes them with this
run's latency to ``<model>.fast.json`` beside the model (or FILE).

``--contract OUT.json`` writes the fast mode's contract table for your model instead
(:mod:`dtd_runtime.bench.contract`): every mode this machine runs (the int8 files beside the
model included) scored on each ``--data`` set with GT against fp32, judged, and the speed order
of this CPU's class from ``--runs`` timed calls of each mode (other classes from ``--latency``
files of benchmarks/latency.py); ``--json`` keeps the measured figures, which a later
``--contract-from`` reuses (a mode this machine cannot run, measured elsewhere).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

from dtd_runtime.bench.latency import BenchReport, benchmark
from dtd_runtime.backends import backend_label
from dtd_runtime.cli.common import (ArgumentParser, add_backend_arguments, check_fast_arguments, providers_from_args,
                                    run_cli)
from dtd_runtime.model.contract import FAST
from dtd_runtime.errors import OutputError, UsageError
from dtd_runtime.io.files import write_bytes_atomic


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
    p.add_argument("--save-choice", nargs="?", const="", metavar="FILE",
                   help="with --precision fast: write the chosen configuration, its contract figures and this "
                   "run's latency to FILE (default <model>.fast.json beside the model)")
    c = p.add_argument_group("contract table (instead of timing)")
    c.add_argument("--contract", metavar="OUT.json",
                   help="measure every mode of --model on the --data sets and write the fast mode's contract table")
    c.add_argument("--data", action="append", default=[], metavar="DIR",
                   help="with --contract: a task set with GT, as for dtd-eval --data (repeatable; a held-back set "
                        "of your own first)")
    c.add_argument("--latency", action="append", default=[], metavar="CLASS=GLOB",
                   help="with --contract: benchmarks/latency.py files of one run on a CPU of that class (amx, avx2, "
                        "...): its speed order (repeatable)")
    c.add_argument("--contract-from", action="append", default=[], metavar="RESULTS.json",
                   help="with --contract: earlier measured figures (a --json of dtd-bench --contract) for modes this "
                        "run lacks; this run's figures win")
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
    if r.fast is not None:
        f = r.fast
        lines += [f"  fast: mode {f['mode']} = {f['backend']} {f['model_precision']} on {f['model']}",
                  f"    CPU {f['cpu']}; speed order {f['order_class']}: {f['order_basis']}"]
        lines += [f"    skipped {mode}: {why}" for mode, why in f["skipped"]]
        m = f["measurement"]
        lines.append(f"    contract (EPE <= +{100 * f['limits']['epe_relative_max']:g}%, bad-3 <= "
                     f"+{f['limits']['bad3_points_max']:g} points vs fp32): {f['figures']}")
        lines.append(f"    measured: {', '.join(str(m[k]) for k in ('weights', 'input', 'machine', 'date') if m.get(k))}"
                     f" ({m.get('file', '')}); table {f['contract']}")
    return "\n".join(lines)


def choice_record(r: BenchReport) -> dict:
    """What ``--save-choice`` writes: the fast choice, this run's latency and the machine."""
    from dtd_runtime.bench.latency import machine_slug

    return {"fast": r.fast, "latency": {"predict": asdict(r.predict),
                                        "session": None if r.session is None else asdict(r.session),
                                        "threads": r.threads, "image_size": list(r.image_size)},
            "machine": {**r.machine, "slug": machine_slug()}}


def run_contract(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``--contract``: measure, build, check and write the table; print it as markdown."""
    from dtd_runtime.bench import contract

    if not args.model:
        raise UsageError("--contract needs --model M.onnx (the fp32 model; its int8 files beside it are measured too)")
    if args.precision != "fp32" or args.backend is not None:
        raise UsageError("--contract measures every mode itself: give no --backend / --precision")
    if args.threads < 1:
        raise UsageError(f"--threads {args.threads} must be >= 1")
    out = Path(args.contract)
    if not (out.parent if str(out.parent) else Path(".")).is_dir():
        raise OutputError(f"--contract {str(out)!r}: folder {str(out.parent)!r} does not exist")
    latency = contract.latency_files(args.latency)
    earlier = []
    for f in args.contract_from:
        try:
            earlier.append((f, json.loads(Path(f).read_text())))
        except (OSError, ValueError) as exc:
            raise UsageError(f"--contract-from {f!r}: cannot read it as JSON ({exc})") from None
    command = "dtd-bench " + " ".join(argv)
    result = contract.measure_modes(args.model, args.data, threads=args.threads, runs=args.runs, warmup=args.warmup,
                                    command=command)
    for mode, why in result["not_run"].items():
        print(f"dtd-bench: not run: {mode}: {why}")
    own = args.json or str(out)
    table = contract.build_contract([(own, result), *earlier], latency, measured=contract.measured_order(result))
    contract.write_contract(out, table)
    if args.json:
        write_bytes_atomic(args.json, (json.dumps(result, indent=2, sort_keys=True) + "\n").encode())
    print(contract.contract_markdown(table))
    print(f"dtd-bench: wrote {out}")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.contract is not None:
        return run_contract(args, sys.argv[1:] if args.argv is None else args.argv)
    if args.data or args.latency or args.contract_from:
        raise UsageError("--data, --latency and --contract-from go with --contract OUT.json")
    if bool(args.model) == (args.backend == "sgm"):
        raise UsageError("give exactly one of --model M.onnx or --backend sgm")
    if bool(args.left) != bool(args.right):
        raise UsageError("--left and --right go together")
    if args.threads < 1:
        raise UsageError(f"--threads {args.threads} must be >= 1")
    left = right = None
    if args.left:
        from dtd_runtime.io.image import read_image

        left, right = read_image(args.left), read_image(args.right)
    check_fast_arguments(args)
    if args.save_choice is not None and args.precision != FAST:
        raise UsageError(f"--save-choice goes with --precision {FAST}")
    save_to = None
    if args.save_choice is not None:
        save_to = Path(args.save_choice) if args.save_choice else Path(args.model).with_suffix(".fast.json")
        if not (save_to.parent if str(save_to.parent) else Path(".")).is_dir():
            raise OutputError(f"--save-choice {str(save_to)!r}: folder {str(save_to.parent)!r} does not exist")
    report = benchmark(args.model, backend=args.backend, threads=args.threads, runs=args.runs, warmup=args.warmup,
                       left=left, right=right, precision=args.precision, providers=providers_from_args(args),
                       cache_dir=args.cache_dir, fast_contract=args.fast_contract)
    print(format_report(report))
    if args.json:
        write_bytes_atomic(args.json, (json.dumps(report.to_dict(), indent=2) + "\n").encode())
    if save_to is not None:
        write_bytes_atomic(save_to, (json.dumps(choice_record(report), indent=2) + "\n").encode())
        print(f"  wrote {save_to}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    parser.set_defaults(argv=None if argv is None else list(argv))  # --contract records its command line
    return run_cli("dtd-bench", parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
