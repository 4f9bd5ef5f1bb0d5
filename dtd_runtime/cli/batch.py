"""``dtd-batch``: dtd-infer over many inputs on Ray (extra ``[ray]``), resumable, one engine per actor.

    dtd-batch LEFT RIGHT --out-dir DIR [dtd-infer options] [--workers N --threads T] [--address auto]
    dtd-batch SEQ_DIR --out-dir DIR ...            an MS2 sequence folder, calibrated by its calib.npy
    dtd-batch --pairs LIST --out-dir DIR ...
    dtd-batch --bag IN --left-topic T --right-topic T --out-bag OUT ...
    dtd-batch --inputs FILE --out-dir DIR ...      one input per line: 'LEFT RIGHT', 'SEQ_DIR', '--pairs LIST', '--bag BAG'

With one input, DIR holds what dtd-infer writes for it, byte for byte, and ``manifest.jsonl`` (one
line per pair: input, left, right, files, status, error, latency, worker). With ``--inputs``, each
input writes into ``DIR/<its name>`` (a bag into ``DIR/<name>/<bag>_depth``). A second run skips
the pairs the manifest records as done. Exit codes: dtd-infer's (3 when some pairs failed).
Local Ray by default; ``--address auto`` or ``ray://HOST:PORT`` for a running cluster (docs/batch.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from dtd_runtime.cli import infer
from dtd_runtime.cli.common import fast_choice_line, run_cli
from dtd_runtime.errors import DTDError, UsageError


def build_parser() -> argparse.ArgumentParser:
    """dtd-infer's parser (every option that applies, the same names) plus the batch options."""
    p = infer.build_parser()
    p.prog = "dtd-batch"
    p.description = __doc__.split("\n\n")[0].strip("`")
    g = p.add_argument_group("batch (extra [ray])")
    g.add_argument("--inputs", metavar="FILE",
                   help="one input per line: 'LEFT RIGHT', 'SEQ_DIR' (MS2), '--pairs LIST' or '--bag BAG'")
    g.add_argument("--workers", type=int, default=1, help="actors, each with its own StereoDepth (default 1)")
    g.add_argument("--address", help="an existing Ray cluster: auto or ray://HOST:PORT (default: start a local one)")
    g.add_argument("--part-pairs", type=int, metavar="N",
                   help="a bag runs in parts of N consecutive pairs, spread over the workers (default: 8, fewer "
                        "when a short bag would not reach every worker)")
    return p


def _inputs(args: argparse.Namespace):
    from dtd_runtime.batch import BatchInput, parse_inputs_file

    given = [args.inputs is not None, args.bag is not None, args.pairs is not None, bool(args.left or args.right)]
    if sum(given) != 1:
        raise UsageError("give one of LEFT RIGHT, SEQ_DIR (MS2), --pairs LIST, --bag BAG or --inputs FILE")
    if args.inputs is not None:
        return parse_inputs_file(args.inputs), True
    if args.bag is not None:
        return [BatchInput(bag=args.bag)], False
    if args.pairs is not None:
        return [BatchInput(pairs=args.pairs)], False
    return [BatchInput(left=args.left, right=args.right)], False


def run(args: argparse.Namespace) -> int:
    from dtd_runtime.batch import expand, require_ray, run_plan
    from dtd_runtime.io.outputs import parse_save
    from dtd_runtime.io.progress import progress_bar, progress_write
    from dtd_runtime.stereo import StereoDepth

    if args.demo:
        raise UsageError("dtd-batch runs inputs; --demo is dtd-infer's")
    inputs, several = _inputs(args)
    has_bag = any(i.bag is not None for i in inputs)
    if has_bag and not (args.left_topic and args.right_topic):
        raise UsageError("a bag input needs --left-topic and --right-topic")
    if not has_bag and any(getattr(args, d) for d in ("left_topic", "right_topic", "out_bag")):
        raise UsageError("--left-topic, --right-topic and --out-bag go with a bag input")
    if args.part_pairs is not None and args.part_pairs < 1:
        raise UsageError(f"--part-pairs {args.part_pairs} must be >= 1")
    if args.out_bag and several:
        raise UsageError("--out-bag names one bag's output; with --inputs each bag writes into --out-dir")
    if not args.out_dir and not (args.out_bag and not several):
        raise UsageError("dtd-batch needs --out-dir DIR (the outputs and manifest.jsonl)")
    require_ray()
    image_inputs = [(i.left, i.right) for i in inputs if i.bag is None]  # a bag is calibrated by its camera_info
    calibration = infer.calibration_from_args(args, image_inputs, prog="dtd-batch")
    save = parse_save(args.save, calibration is not None)
    out_dir = Path(args.out_dir) if args.out_dir else Path(args.out_bag).parent / (Path(args.out_bag).name + ".batch")
    plan = expand(inputs, out_dir, subfolders=several, out_bag=args.out_bag)
    spec = infer.engine_kwargs(args, calibration, prog="dtd-batch")
    engine = StereoDepth(**spec)  # the model and options checked here, before any actor loads them
    if engine.fast_choice is not None:
        print(fast_choice_line("dtd-batch", engine.fast_choice), file=sys.stderr)
    del engine
    bag_options = dict(left_topic=args.left_topic, right_topic=args.right_topic,
                       left_info_topic=args.left_info_topic, right_info_topic=args.right_info_topic,
                       calibration=calibration, output_ns=args.output_ns, sync_tolerance_ms=args.sync_tolerance_ms,
                       copy_input=args.copy_input)
    total = len(plan.pairs) + len(plan.bags)
    with progress_bar(total, "dtd-batch", enabled=False if args.no_progress else None) as bar:
        def on_row(row):
            if row["status"] != "done":
                progress_write(f"dtd-batch: {row['left'] if 'left' in row else row['bag']}: {row['error']}", sys.stderr)

        def on_progress(done, more):
            if more:
                bar.total += more
                bar.refresh()
            bar.update(done)

        summary = run_plan(plan, out_dir, engine=spec, save=save, calibration=calibration, workers=args.workers,
                           threads=args.threads, address=args.address, max_pixels=args.max_pixels,
                           ply_binary=not args.ply_ascii, bag_options=bag_options, part_pairs=args.part_pairs,
                           on_row=on_row, on_progress=on_progress)
    for name, file, why in plan.unmatched:
        print(f"dtd-batch: {file}: {why} ({name})", file=sys.stderr)
    print(summary.line())
    codes = set(summary.failure_codes) | ({3} if plan.unmatched else set())
    if not codes:
        return 0
    return codes.pop() if len(codes) == 1 else DTDError.exit_code


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("dtd-batch", build_parser(), run, argv)


if __name__ == "__main__":
    sys.exit(main())
