"""``dtd-eval``: the paper's unweighted (U) and depth-weighted (W) metrics over a dataset.

Methods (any number, scored in one pass on identical GT pixels):

- ``--model M.onnx`` (repeatable) and ``--backend sgm``: run :class:`dtd_runtime.stereo.StereoDepth`;
  ``--precision`` applies to every model (the bf16 modes run on OpenVINO; ``fast`` is resolved
  once per model, :mod:`dtd_runtime.fast`, and the choice said on stderr);
- ``--pred DIR``: precomputed ``*_depth.npy`` (metres) or ``*_disparity.npy`` (pixels) per case;
- ``--pred preds.npy --gt gt.npy``: the authors' format, disparities [N, h, w] in their units
  (depth = ``--scale-factor`` / (disp + 1e-6), default 23.998) and GT depths [N, H, W]; no ``--data``.

Disparity metrics (EPE px, bad-1 %, bad-3 %; :data:`dtd_runtime.evaluation.metrics.DISPARITY_METRIC_NAMES`) are
scored beside the depth metrics wherever the GT is a disparity map (``n/a`` otherwise).

Datasets (``--data``, layout auto-detected): a folder of cases, KITTI, the authors' RobotCar split and
KAIST MS2 (``sync_data/`` + ``proj_depth/``; ``--split``, default ``test_night_list.txt``; images and
GT centre-cropped to 384 x 640): :mod:`dtd_runtime.evaluation.datasets`.

Outputs: the table on stdout, ``--json``, ``--csv``, ``--plot`` (PNG: GT histogram over the bins and
per-bin error curves per method; needs the ``[plot]`` extra). ``--paper robotcar|ms2`` adds the
paper's published Table I / II rows under ours, labelled "published" (in the JSON under
``published``; :mod:`dtd_runtime.evaluation.paper`); alone, it prints just those. Errors are one line on stderr with the
exit code of their class (:mod:`dtd_runtime.errors`); ``--debug`` adds tracebacks. The work is done by
:mod:`dtd_runtime.evaluation` and :mod:`dtd_runtime.evaluation.reporting`.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Sequence

from dtd_runtime.cli.common import (ArgumentParser, add_precision_arguments, add_provider_arguments,
                                    check_fast_arguments, fast_choice_line, providers_from_args, run_cli)
from dtd_runtime.backends import BACKENDS
from dtd_runtime.model.contract import FAST, PRECISIONS
from dtd_runtime.errors import UsageError
from dtd_runtime.evaluation.evaluate import EvaluationRun, Method, evaluate, evaluate_authors_files, unique_names
from dtd_runtime.evaluation.metrics import AGGREGATIONS, AUTHORS_SCALE_FACTOR, EvalSettings
from dtd_runtime.evaluation.paper import TABLES, published_table
from dtd_runtime.evaluation.reporting import check_plot_path, format_published, format_table, write_reports

LOG = logging.getLogger("dtd_runtime.cli.eval")
#: precisions only OpenVINO runs: ``--precision bf16`` evaluates the model on OpenVINO
OPENVINO_ONLY = tuple(p for p in PRECISIONS if p not in BACKENDS["onnx"].precisions)


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="dtd-eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", action="append", default=[], metavar="M.onnx", help="ONNX model to run (repeatable)")
    p.add_argument("--backend", choices=["sgm"], action="append", default=[], help="classical backend to run")
    p.add_argument("--pred", action="append", default=[], metavar="PATH",
                   help="folder of *_depth.npy / *_disparity.npy (with --data), or the authors' disparities .npy (with --gt); repeatable")
    p.add_argument("--gt", metavar="GT.npy", help="GT depths [N, H, W] (.npy): the authors' format, or the RobotCar layout's GT file")
    p.add_argument("--data", metavar="DIR", help="dataset folder: cases, KITTI, RobotCar or MS2 layout (auto-detected)")
    p.add_argument("--split", metavar="FILE",
                   help="split file, as given or in --data: RobotCar rows 'timestamp chunk' (default *_test.txt), "
                   "MS2 sequence names (default test_night_list.txt; without one every sequence)")
    p.add_argument("--scale-factor", type=float, default=AUTHORS_SCALE_FACTOR,
                   help="authors' format: depth = s / (disp + 1e-6) (default %(default)s)")
    p.add_argument("--aggregation", choices=AGGREGATIONS, default="dataset-bins",
                   help="weighted aggregation: dataset-bins (authors' code, paper tables) or per-image (paper's formula)")
    p.add_argument("--bins", type=int, default=10, help="depth bins over [0, max-depth) (default %(default)s)")
    p.add_argument("--min-depth", type=float, default=1e-3, help="metres, GT must be above (default %(default)s)")
    p.add_argument("--max-depth", type=float, default=50.0, help="metres, GT must be below (default %(default)s)")
    p.add_argument("--fill-invalid", action="store_true",
                   help="fill invalid predicted pixels along rows (KITTI devkit style) instead of scoring them as max-depth")
    p.add_argument("--threads", type=int, default=2, help="CPU threads for --model / --backend (default %(default)s)")
    add_precision_arguments(p)
    add_provider_arguments(p)
    p.add_argument("--paper", choices=TABLES,
                   help="also print the paper's published rows (Table I: robotcar, Table II: ms2), labelled, "
                   "under ours; alone: only those")
    p.add_argument("--json", metavar="OUT.json", help="write every number as JSON")
    p.add_argument("--csv", metavar="OUT.csv", help="write the U/W rows and the per-bin rows as CSV")
    p.add_argument("--plot", metavar="OUT.png", help='write the GT histogram and per-bin error curves (PNG; pip install "dtd-runtime[plot]")')
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--debug", action="store_true", help="tracebacks and debug logging")
    return p


def _model_method(model: str, args: argparse.Namespace, providers: list | None) -> Method:
    """One --model as a method; with --precision fast the configuration is resolved here, once, and said on stderr."""
    if args.precision != FAST:
        return Method.from_model(model, threads=args.threads, providers=providers, precision=args.precision,
                                 backend="openvino" if args.precision in OPENVINO_ONLY else None,
                                 cache_dir=args.cache_dir)
    if providers is not None:
        raise UsageError(f"--precision {FAST} chooses among CPU configurations; give an explicit --precision "
                         f"with --providers")
    if not Path(model).is_file():
        raise UsageError(f"--model {model!r}: no such file")
    from dtd_runtime.fast import resolve_fast

    choice = resolve_fast(model, contract=args.fast_contract)
    print(fast_choice_line("dtd-eval", choice), file=sys.stderr)
    return Method.from_model(choice.model, threads=args.threads, name=Path(model).stem, backend=choice.backend,
                             precision=choice.precision, cache_dir=args.cache_dir, fast=choice.to_dict())


def methods_from_args(args: argparse.Namespace) -> list[Method]:
    """--model, --backend and --pred folders as methods, in that order, names made unique."""
    providers = providers_from_args(args)
    if providers is not None and not args.model:
        raise UsageError("--providers applies to --model (onnxruntime); SGM and --pred take none")
    check_fast_arguments(args)
    if args.precision != "fp32" and not args.model:
        raise UsageError(f"--precision {args.precision} applies to --model; SGM and --pred take none")
    specs = [_model_method(m, args, providers) for m in args.model]
    specs += [Method.sgm(threads=args.threads, name=b) for b in args.backend]
    specs += [Method.from_predictions(p) for p in args.pred]
    names = unique_names([m.name for m in specs])
    return [dataclasses.replace(m, name=n) for n, m in zip(names, specs)]


def _evaluate(args: argparse.Namespace) -> EvaluationRun:
    common = dict(bins=args.bins, min_depth=args.min_depth, max_depth=args.max_depth, fill_invalid=args.fill_invalid,
                  aggregation=args.aggregation, progress=False if args.no_progress else None)
    pred_files = [p for p in args.pred if not Path(p).is_dir()]
    if pred_files and args.data is None:
        if args.gt is None:
            raise UsageError("--pred FILE.npy (the authors' format) needs --gt GT.npy")
        if args.model or args.backend or args.providers or len(pred_files) != len(args.pred):
            raise UsageError("the authors' format (--pred FILE.npy --gt GT.npy) takes only .npy predictions, "
                             "no --model/--backend/--providers/folders")
        return evaluate_authors_files(pred_files, args.gt, scale_factor=args.scale_factor, **common)
    if args.data is None:
        raise UsageError("give --data DIR (with --model, --backend sgm or --pred DIR), or --pred preds.npy --gt gt.npy")
    return evaluate(methods_from_args(args), args.data, gt_file=args.gt, split_file=args.split, **common)


def run(args: argparse.Namespace) -> int:
    EvalSettings(min_depth=args.min_depth, max_depth=args.max_depth, bins=args.bins)  # bad ranges before anything else
    if args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}")
    published = published_table(args.paper) if args.paper else None
    if published is not None and not (args.data or args.pred or args.model or args.backend or args.gt):
        if args.json or args.csv or args.plot:
            raise UsageError("--paper alone prints the published rows; --json, --csv and --plot need an evaluation")
        print(format_published(published))
        return 0
    if args.plot:
        check_plot_path(args.plot)  # before a long evaluation, not after
    started = time.perf_counter()
    result = _evaluate(args)
    print(format_table(result.report, published))
    write_reports(result, json_path=args.json, csv_path=args.csv, plot_path=args.plot, published=published)
    LOG.debug("done in %.1f s", time.perf_counter() - started)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("dtd-eval", build_parser(), run, argv, log_format="dtd-eval: %(levelname)s: %(message)s")


if __name__ == "__main__":
    sys.exit(main())
