"""``dtd-infer``: stereo depth for one pair, a batch, or the offline demo.

    dtd-infer LEFT RIGHT [options]            one pair
    dtd-infer LEFT_DIR RIGHT_DIR [options]    every file name present in both folders
    dtd-infer SEQ_DIR [options]               an MS2 sequence folder (sync_data/<seq>): rgb/img_left and
                                              rgb/img_right matched by id, calibrated by its calib.npy
    dtd-infer --pairs LIST [options]          one "LEFT RIGHT" pair per line (tab or
                                              shell quoting for spaces; relative to LIST)
    dtd-infer --demo [options]                scikit-image's Middlebury motorcycle, offline
    dtd-infer --bag IN --left-topic T --right-topic T --out-bag OUT [options]
                                              a ROS bag's stereo topics (dtd_runtime.cli.bag)

Model: ``--model``, else ``$DTD_MODEL``, else the user cache file
(``$XDG_CACHE_HOME/dtd-runtime/model.onnx``, default ``~/.cache/...``), else
the SGM backend (said in one line on stderr); ``--backend sgm`` forces SGM,
``--backend openvino [--precision bf16]`` runs the model on OpenVINO (extra ``[openvino]``);
``--precision fast`` picks the fastest configuration that meets the accuracy contract on this
CPU (:mod:`dtd_runtime.fast`) and says which on stderr.
Errors: one line on stderr, exit code from :mod:`dtd_runtime.errors`,
traceback only with ``--debug``; a failed pair leaves none of its files.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import sys
import traceback
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.backends import NETWORK_BACKENDS, backend_label, find_model
from dtd_runtime.cli.bag import add_bag_arguments, check_bag_arguments, run_bag
from dtd_runtime.cli.common import (ArgumentParser, add_backend_arguments, check_fast_arguments, fast_choice_line,
                                    providers_from_args, run_cli)
from dtd_runtime.model.contract import FAST
from dtd_runtime.errors import CalibrationError, DTDError, InputError, OutputError, UsageError, require_extra
from dtd_runtime.io.image import read_image
from dtd_runtime.limits import DEFAULT_MAX_PIXELS
from dtd_runtime.io.outputs import DEFAULT_SAVE, SAVE_CHOICES, encode_outputs, parse_save  # noqa: F401 (re-exported)
from dtd_runtime.io.pairs import Pair, check_stems, input_pairs, sequence_calibration
from dtd_runtime.io.files import write_files_atomic
from dtd_runtime.io.progress import progress_bar, progress_write
from dtd_runtime.sgm import SGMParams
from dtd_runtime.stereo import StereoDepth, StereoResult

log = logging.getLogger("dtd-infer")

#: calibration of skimage.data.stereo_motorcycle (from its docstring, scikit-image 0.26)
DEMO_CALIB = dict(fx=994.978, baseline=0.193001, doffs=31.086, cx=311.193, cy=254.877)
#: the motorcycle's disparities lie in 7-60 px
DEMO_NUM_DISPARITIES = 80


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="dtd-infer", description="Stereo depth (DTD ONNX model or SGM) for rectified or calibrated pairs.")
    p.add_argument("left", nargs="?", help="left image, folder of left images, or an MS2 sequence folder (sync_data/<seq>) alone")
    p.add_argument("right", nargs="?", help="right image, or folder of right images")
    p.add_argument("--pairs", metavar="LIST", help="text file, one 'LEFT RIGHT' pair per line")
    p.add_argument("--demo", action="store_true", help="run offline on scikit-image's motorcycle pair and print its error")
    p.add_argument("--model", help="exported DTD .onnx (default: $DTD_MODEL, then the user cache file)")
    add_backend_arguments(p)
    p.add_argument("--calib", metavar="FILE", help="OpenCV YAML/XML, ROS (left camera) or Kalibr camchain YAML, "
                   "KITTI, Middlebury or RobotCar calibration")
    p.add_argument("--calib-right", metavar="FILE",
                   help="with a ROS camera_calibration --calib: the right camera's YAML")
    p.add_argument("--focal", type=float, help="focal length of the rectified pair, px")
    p.add_argument("--baseline", type=float, help="baseline, metres")
    p.add_argument("--doffs", type=float, default=0.0, help="principal point offset cx_right - cx_left, px")
    p.add_argument("--out-dir", help="output folder (default: ., or ./dtd-demo for --demo)")
    p.add_argument("--save", help=f"comma-separated outputs among {','.join(SAVE_CHOICES)} "
                   f"(default: {','.join(DEFAULT_SAVE)}; without calibration no depth)")
    p.add_argument("--ply-ascii", action="store_true", help="write the PLY as ASCII instead of binary")
    p.add_argument("--crop-bottom", type=float, default=0.0, help="fraction of bottom rows to drop (e.g. 0.2)")
    p.add_argument("--num-disparities", type=int,
                   help=f"SGM search range, px, a multiple of 16 (default {SGMParams.num_disparities}; "
                   f"{DEMO_NUM_DISPARITIES} for --demo)")
    p.add_argument("--threads", type=int, default=2, help="inference threads (default 2)")
    p.add_argument("--max-pixels", type=int, default=DEFAULT_MAX_PIXELS, help="largest image accepted")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--debug", action="store_true", help="tracebacks and debug logging")
    add_bag_arguments(p)
    return p


def calibration_from_args(args: argparse.Namespace,
                          inputs: Sequence[tuple[str | None, str | None]] | None = None,
                          prog: str = "dtd-infer") -> StereoCalibration | None:
    """The calibration the options give (--calib [--calib-right] or --focal/--baseline); without them the
    ``calib.npy`` of MS2 sequence inputs (``inputs``: the (left, right) of each image input, default the
    positional LEFT RIGHT; :func:`sequences_calibration`); else None."""
    if args.calib and (args.focal is not None or args.baseline is not None):
        raise UsageError("give --calib FILE or --focal/--baseline, not both")
    if args.calib_right and not args.calib:
        raise UsageError("--calib-right needs --calib (the left camera's ROS calibration YAML)")
    if args.calib_right:
        return StereoCalibration.from_ros_yaml(args.calib, args.calib_right)
    if args.calib:
        return StereoCalibration.from_file(args.calib)
    if (args.focal is None) != (args.baseline is None):
        raise UsageError("--focal and --baseline must be given together")
    if args.focal is not None:
        return StereoCalibration.from_focal_baseline(args.focal, args.baseline, args.doffs)
    return sequences_calibration([(args.left, args.right)] if inputs is None else inputs, prog)


def sequences_calibration(inputs: Sequence[tuple[str | None, str | None]], prog: str = "dtd-infer") -> StereoCalibration | None:
    """The calibration of image inputs that are all MS2 sequence folders: their ``calib.npy`` (rgb), one
    for all of them (said on stderr); None when none is a sequence. A mix of sequences and other inputs,
    or sequences that disagree, is a :class:`UsageError` (one run has one calibration); a missing
    ``calib.npy`` a :class:`CalibrationError`."""
    files = [sequence_calibration(left, right) for left, right in inputs]
    found = [f for f in files if f is not None]
    if not found:
        return None
    if len(found) != len(files):
        raise UsageError("some inputs are MS2 sequence folders (calibrated by their calib.npy) and some are not; "
                         "one run has one calibration: give --calib FILE or --focal/--baseline, or run them apart")
    calibrations = []
    for path in found:
        if not path.is_file():
            raise CalibrationError(f"{path}: no such file; an MS2 sequence folder carries its calibration there "
                                   "(or give --calib FILE or --focal F --baseline B)")
        calibrations.append(StereoCalibration.from_file(path))
    first = calibrations[0]
    for path, c in zip(found[1:], calibrations[1:]):
        if not (math.isclose(c.fx, first.fx, rel_tol=1e-9) and math.isclose(c.baseline, first.baseline, rel_tol=1e-9)):
            raise UsageError(f"{found[0]} (fx {first.fx:g} px, baseline {first.baseline:g} m) and {path} (fx {c.fx:g} px, "
                             f"baseline {c.baseline:g} m) differ; one run has one calibration: run them apart")
    print(f"{prog}: calibration from {found[0]}{' and the other sequences' if len(found) > 1 else ''}: "
          f"fx {first.fx:g} px, baseline {first.baseline:g} m", file=sys.stderr)
    return first


def _pairs(args: argparse.Namespace) -> tuple[list[Pair], list[tuple[str, str]]]:
    """Pairs to run and (name, reason) of unmatched inputs."""
    return input_pairs(args.left, args.right, args.pairs)


def _out_dir(path: str) -> tuple[Path, bool]:
    """The output folder (created if missing) and whether it was created here."""
    out = Path(path)
    if out.exists():
        if not out.is_dir():
            raise OutputError(f"output path {path!r} is not a folder")
        if not os.access(out, os.W_OK | os.X_OK):
            raise OutputError(f"output folder {path!r} is not writable")
        return out, False
    try:
        out.mkdir(parents=True)
    except OSError as exc:
        raise OutputError(f"cannot create output folder {path!r}: {exc.strerror or exc}") from None
    return out, True


def summary(name: str, result: StereoResult) -> str:
    """One line: size, backend (and onnxruntime provider: onnx (cuda)), latency, depth range."""
    h, w = result.disparity.shape
    valid = result.mask.mean() * 100
    line = (f"{name}: {w}x{h} {backend_label(result.backend, result.provider)} "
            f"{result.timings['total'] * 1000:.0f} ms, {valid:.0f}% valid")
    if result.depth is not None and (result.depth > 0).any():
        d = result.depth[result.depth > 0]
        line += f", depth {d.min():.2f}-{d.max():.2f} m"
    elif result.depth is None:
        line += ", no calibration (disparity only)"
    return line


@contextlib.contextmanager
def _quiet_native_stderr(enabled: bool) -> Iterator[None]:
    """Silence libpng/libjpeg messages written straight to fd 2 (our own error line says it all)."""
    if not enabled:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _run_pair(engine: StereoDepth, pair: Pair, out: Path, save: Sequence[str], args: argparse.Namespace) -> str:
    with _quiet_native_stderr(not args.debug):
        left = read_image(pair.left, max_pixels=args.max_pixels)
        right = read_image(pair.right, max_pixels=args.max_pixels)
    result = engine.predict(left, right)
    files = encode_outputs(pair.left.stem, result, save, engine.calibration, ply_binary=not args.ply_ascii)
    write_files_atomic({out / name: data for name, data in files.items()})
    return summary(pair.left.name, result)


def engine_kwargs(args: argparse.Namespace, calibration: StereoCalibration | None,
                  num_disparities: int = SGMParams.num_disparities, prog: str = "dtd-infer") -> dict:
    """StereoDepth's keyword arguments for these options (the model found as --model, $DTD_MODEL, the user
    cache, else SGM, said on stderr)."""
    check_fast_arguments(args)
    model = None if args.backend == "sgm" else find_model(args.model)
    if model is None:
        if args.precision == FAST:
            raise UsageError(f"--precision {FAST} needs a model (--model, $DTD_MODEL or the user cache file)")
        if args.backend in NETWORK_BACKENDS:
            raise UsageError(f"--backend {args.backend} needs a model (--model, $DTD_MODEL or the user cache file)")
        if args.backend != "sgm":
            print(f"{prog}: no model configured (--model, $DTD_MODEL, user cache); using the SGM backend",
                  file=sys.stderr)
    sgm = SGMParams(num_disparities=args.num_disparities or num_disparities)
    return dict(model=model, backend=args.backend if model else "sgm", calibration=calibration,
                threads=args.threads, crop_bottom=args.crop_bottom, sgm_params=sgm, max_pixels=args.max_pixels,
                precision=args.precision, providers=providers_from_args(args), cache_dir=args.cache_dir,
                fast_contract=args.fast_contract)


def _engine(args: argparse.Namespace, calibration: StereoCalibration | None,
            num_disparities: int = SGMParams.num_disparities) -> StereoDepth:
    engine = StereoDepth(**engine_kwargs(args, calibration, num_disparities))
    if engine.fast_choice is not None:
        print(fast_choice_line("dtd-infer", engine.fast_choice), file=sys.stderr)
    return engine


def run_demo(args: argparse.Namespace, save: Sequence[str]) -> int:
    """Motorcycle pair from scikit-image, its calibration, outputs into --out-dir, error against GT."""
    stereo_motorcycle = require_extra("skimage.data", "--demo", "demo", "scikit-image").stereo_motorcycle
    if args.calib or args.calib_right or args.focal is not None or args.left or args.pairs:
        raise UsageError("--demo brings its own pair and calibration; drop the image and calibration arguments")
    left, right, gt = stereo_motorcycle()
    calib = StereoCalibration(**DEMO_CALIB, source="skimage motorcycle")
    engine = _engine(args, calib, DEMO_NUM_DISPARITIES)
    out, created = _out_dir(args.out_dir or "dtd-demo")
    try:
        result = engine.predict(left, right)
        files = encode_outputs("motorcycle", result, save, calib, ply_binary=not args.ply_ascii)
        write_files_atomic({out / name: data for name, data in files.items()})
    except BaseException:
        _remove_if_empty(out, created)
        raise
    print(summary("motorcycle", result))
    gt_valid = np.isfinite(gt) & (gt > 0)
    both = gt_valid & result.mask
    err = np.abs(result.disparity - gt)[both]
    print(f"motorcycle vs GT ({both.sum() / gt_valid.sum() * 100:.0f}% of GT pixels have a prediction): "
          f"EPE {err.mean():.3f} px, bad-3px {(err > 3).mean() * 100:.2f}%  -> {out}/")
    return 0


def _remove_if_empty(out: Path, created: bool) -> None:
    if created:
        try:
            out.rmdir()
        except OSError:
            pass


def _run_batch(engine: StereoDepth, pairs: Sequence[Pair], out: Path, save: Sequence[str], args: argparse.Namespace,
               errors: list[tuple[str, DTDError]]) -> None:
    """Run every pair; a failed pair of a batch is appended to ``errors`` and the batch goes on."""
    with progress_bar(len(pairs), "dtd-infer", enabled=False if args.no_progress or len(pairs) == 1 else None) as bar:
        for pair in pairs:
            try:
                line = _run_pair(engine, pair, out, save, args)
            except DTDError as exc:
                if len(pairs) == 1:
                    raise
                if args.debug:
                    traceback.print_exc()
                errors.append((str(pair.left), exc))
                progress_write(f"dtd-infer: {pair.left}: {exc}", sys.stderr)
            else:
                progress_write(line, sys.stdout)
            bar.update()


def run(args: argparse.Namespace) -> int:
    check_bag_arguments(args)
    if args.bag is not None:
        return run_bag(args, calibration_from_args(args), lambda: _engine(args, None))
    if args.demo:
        return run_demo(args, parse_save(args.save, True))
    calibration = calibration_from_args(args)
    save = parse_save(args.save, calibration is not None)
    pairs, failures = _pairs(args)
    check_stems(pairs)
    engine = _engine(args, calibration)
    out, created = _out_dir(args.out_dir or ".")
    errors: list[tuple[str, DTDError]] = []
    try:
        _run_batch(engine, pairs, out, save, args, errors)
    except BaseException:  # a single pair's error, or an interrupt: leave no empty folder we created
        _remove_if_empty(out, created)
        raise
    errors += [(name, InputError(reason)) for name, reason in failures]
    if not errors:
        return 0
    if len(errors) == len(pairs) + len(failures):
        _remove_if_empty(out, created)
    print(f"dtd-infer: {len(pairs) + len(failures) - len(errors)} of {len(pairs) + len(failures)} pairs done, "
          f"{len(errors)} failed:", file=sys.stderr)
    for name, exc in errors:
        print(f"  {name}: {exc}", file=sys.stderr)
    codes = {type(exc).exit_code for _, exc in errors}
    return codes.pop() if len(codes) == 1 else DTDError.exit_code


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("dtd-infer", build_parser(), run, argv)


if __name__ == "__main__":
    sys.exit(main())
