"""``dtd-export``: export a DTD checkpoint to one self-contained ONNX file (optionally int8 too).

    dtd-export --dino-weights PATH [--checkpoint PATH] [--encoder dino_vits8|dinov2_vits14]
               [--height H --width W] [--zeta Z] [--normalization none|imagenet]
               [--quantize int8|nncf-int8 ... [--calibration-images DIR] [--eval-pairs DIR]]
               [--int8-scope encoder|all|encoder-late|mlp] [--int8-reduce-range] [--int8-per-channel]
               [--int8-weight-type s8|u8]
               [--random-init] [--check] [--debug] -o model.onnx

The architecture comes from the checkpoint when it carries a config (package checkpoints);
a flag that contradicts it is a usage error. For the authors' checkpoint (no config) or
``--random-init`` without a checkpoint, the config is ``DTDConfig`` defaults (or
``DTDConfig.dinov2_vits14()``) with ``--zeta`` / ``--normalization`` applied. ``--height`` /
``--width`` set the exported input size (default: the config's).

``--random-init`` keeps the head untrained (a checkpoint, if given, supplies only the
architecture) and the metadata says ``weights=random``; without ``--dino-weights`` the
encoder is random too. Otherwise the metadata says ``weights=trained`` (or ``standin``) only when the
checkpoint says so (:attr:`export.checkpoints.Checkpoint.weights`), else ``unknown``; the
files used and their sha256 are recorded either way. The checkpoint is read once.
``--check`` loads the written file in the runtime's onnx backend and compares it with torch.
With ``--quantize int8`` the int8 model is written next to the fp32 one as
``<name>.int8.onnx`` (onnxruntime quantization: dynamic, or static with ``--calibration-images``;
its deviation from fp32 on ``--eval-pairs`` is recorded; ``--int8-scope`` picks its MatMuls,
``--int8-reduce-range`` / ``--int8-per-channel`` / ``--int8-weight-type u8`` are the dynamic mode's
options for CPUs without VNNI, :class:`export.quantize.DynamicOptions`, recorded in its metadata).
With ``--quantize nncf-int8`` (extra ``[nncf]``) the static int8 file of NNCF is written as
``<name>.nncf_int8.onnx``, calibrated on ``--calibration-images`` plus 4 synthetic pairs, with the
recipe the fast mode's contract measured (:mod:`export.nncf_quantize`): ``precision="fast"`` takes it from beside the model.
``--quantize`` may be given twice for both. All files appear or none does.

Progress goes to stderr; the written paths are printed on stdout. Errors: one line on stderr,
exit code from :mod:`dtd_runtime.errors` (usage 2, input 3, model 5, output 6).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from pathlib import Path
from typing import Sequence

from dtd_runtime.cli.common import ArgumentParser, run_cli
from dtd_runtime.errors import ModelError, OutputError, UsageError

log = logging.getLogger("export.cli")
PROG = "dtd-export"
#: --quantize kind -> the suffix of its file beside the fp32 one (dtd_runtime.fast.MODEL_FILES)
QUANTIZED = {"int8": ".int8", "nncf-int8": ".nncf_int8"}
#: --int8-scope and --int8-weight-type choices: export.quantize's SCOPES and WEIGHT_TYPES, spelled out so
#: that the parser does not import onnx (a test holds them equal)
INT8_SCOPES = ("encoder", "all", "encoder-late", "mlp")
INT8_WEIGHT_TYPES = ("s8", "u8")


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Export the DTD network to ONNX (see the module docstring).")
    p.add_argument("--dino-weights", type=Path, help="official DINO ViT-S/8 (or DINOv2 ViT-S/14) weights file")
    p.add_argument("--checkpoint", type=Path, help="the authors' DTD checkpoint or a dtd-runtime checkpoint")
    p.add_argument("--encoder", choices=("dino_vits8", "dinov2_vits14"), help="encoder (must match the checkpoint)")
    p.add_argument("--height", type=int, help="input height baked into the graph (default: the config's)")
    p.add_argument("--width", type=int, help="input width baked into the graph (default: the config's)")
    p.add_argument("--zeta", type=float, help="feature-distance mask threshold (default: the config's, 0.2)")
    p.add_argument("--normalization", choices=("none", "imagenet"),
                   help="input normalisation inside the graph (default 'none', the authors' test.py)")
    p.add_argument("--quantize", choices=QUANTIZED, action="append",
                   help="also write an int8 model: int8 -> <name>.int8.onnx (onnxruntime), nncf-int8 -> "
                        "<name>.nncf_int8.onnx (NNCF static int8 for OpenVINO, the fast mode's file; extra [nncf]); "
                        "repeat for both")
    p.add_argument("--calibration-images", type=Path,
                   help="folder of pair folders (left.*, right.*), not in your evaluation set: int8 becomes static, "
                        "calibrated on them (default: dynamic); nncf-int8 calibrates on them plus 4 synthetic pairs")
    p.add_argument("--eval-pairs", type=Path,
                   help="folder of pair folders for the int8 deviation (default: synthetic pairs)")
    p.add_argument("--int8-scope", choices=INT8_SCOPES,
                   help="the MatMuls --quantize int8 quantizes: the encoder's (default), all, those of the second "
                        "half of the encoder's blocks (encoder-late) or of the blocks' MLPs (mlp)")
    p.add_argument("--int8-reduce-range", action="store_true",
                   help="dynamic int8 with 7-bit weights (no int16 saturation in the u8s8 kernel of CPUs without VNNI)")
    p.add_argument("--int8-per-channel", action="store_true",
                   help="dynamic int8 with one weight scale per output column (default: per tensor)")
    p.add_argument("--int8-weight-type", choices=INT8_WEIGHT_TYPES,
                   help="dynamic int8 weights: s8 (default, u8s8 kernels) or u8 (u8u8)")
    p.add_argument("--random-init", action="store_true", help="untrained head (explicit; metadata says random)")
    p.add_argument("--check", action="store_true",
                   help="load the file in the runtime's onnx backend and compare it with torch on a synthetic pair; "
                        "fail beyond 1e-3 px / 0.1%% mask")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (>= 18)")
    p.add_argument("--no-fuse-attention", action="store_true",
                   help="keep the plain ONNX graph (default: ViT attention fused into com.microsoft."
                        "MultiHeadAttention, GELUs into BiasGelu, constant-index lookups as row copies; same maths)")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .onnx path")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def _config_for(args: argparse.Namespace, checkpoint):
    """The config to build (the checkpoint's when it carries one); UsageError on contradicting flags."""
    from export.config import DTDConfig

    ckpt_cfg = checkpoint.config if checkpoint is not None else None
    if checkpoint is not None and ckpt_cfg is None and args.random_init:
        raise UsageError(f"--random-init with {str(args.checkpoint)!r}: the authors' checkpoint carries no "
                         "config to take the architecture from; drop --checkpoint or --random-init")
    if ckpt_cfg is not None:
        for flag, value in (("encoder", args.encoder), ("zeta", args.zeta), ("normalization", args.normalization)):
            if value is not None and value != getattr(ckpt_cfg, flag):
                raise UsageError(f"--{flag} {value} contradicts the checkpoint {str(args.checkpoint)!r}, whose "
                                 f"config has {flag}={getattr(ckpt_cfg, flag)!r}; omit the flag")
        return ckpt_cfg
    overrides = {k: v for k, v in (("zeta", args.zeta), ("normalization", args.normalization)) if v is not None}
    if args.encoder == "dinov2_vits14":
        return DTDConfig.dinov2_vits14(**overrides)
    return DTDConfig(**overrides)


def _check_args(args: argparse.Namespace) -> tuple[Path, dict[str, Path]]:
    """UsageError/ModelError/OutputError for bad flags or paths, before anything is loaded;
    returns (fp32 output, {--quantize kind: its output})."""
    from export.onnx_export import check_output_path

    if args.checkpoint is None and not args.random_init:
        raise UsageError("--checkpoint is required (or pass --random-init for an untrained head, explicitly)")
    if args.dino_weights is None and not args.random_init:
        raise UsageError("--dino-weights is required (the official DINO checkpoint file)")
    kinds = list(dict.fromkeys(args.quantize or []))
    if not kinds and (args.calibration_images is not None or args.eval_pairs is not None):
        raise UsageError("--calibration-images / --eval-pairs only make sense with --quantize int8 or nncf-int8")
    if args.eval_pairs is not None and "int8" not in kinds:
        raise UsageError("--eval-pairs measures the deviation of --quantize int8; nncf-int8 does not measure one "
                         "(judge it with dtd-eval)")
    dynamic = [f"--int8-{name.replace('_', '-')}" for name in ("reduce_range", "per_channel", "weight_type")
               if getattr(args, f"int8_{name}") not in (None, False)]
    if "int8" not in kinds and (dynamic or args.int8_scope is not None):
        raise UsageError(f"{(dynamic or ['--int8-scope'])[0]} only makes sense with --quantize int8")
    if dynamic and args.calibration_images is not None:
        raise UsageError(f"{dynamic[0]} is an option of dynamic int8; with --calibration-images int8 is static "
                         "(weights per channel, 8 bits)")
    for flag in ("height", "width"):
        value = getattr(args, flag)
        if value is not None and value <= 0:
            raise UsageError(f"--{flag} {value} must be a positive integer")
    out = check_output_path(args.output)
    derived = {kind: check_output_path(out.with_name(out.stem + QUANTIZED[kind] + (out.suffix or ".onnx")))
               for kind in kinds}
    if "nncf-int8" in kinds:
        from export.nncf_quantize import import_nncf

        import_nncf()  # UsageError naming the extra, before the export runs
    for flag in ("dino_weights", "checkpoint"):
        path = getattr(args, flag)
        if path is not None and not path.is_file():
            raise ModelError(f"--{flag.replace('_', '-')} {str(path)!r} does not exist or is not a file")
    for flag in ("calibration_images", "eval_pairs"):
        path = getattr(args, flag)
        if path is not None and not path.is_dir():
            raise UsageError(f"--{flag.replace('_', '-')} {str(path)!r} is not a folder")
    return out, derived


def _load(args: argparse.Namespace):
    """(LoadedModel, height, width): the checkpoint read and hashed once, the size checked before weights load."""
    from export.checkpoints import Checkpoint
    from export.loading import load_model

    checkpoint = Checkpoint.read(args.checkpoint) if args.checkpoint is not None else None
    config = _config_for(args, checkpoint)
    height = args.height if args.height is not None else config.input_height
    width = args.width if args.width is not None else config.input_width
    config.check_input_size(height, width)  # before loading any weights
    if not args.random_init:
        return load_model(args.dino_weights, checkpoint, config=None if checkpoint.config else config), height, width
    loaded = load_model(args.dino_weights, None, config=config, random_encoder=args.dino_weights is None)
    if checkpoint is not None:  # the architecture came from it
        loaded = loaded.with_architecture_from(checkpoint)
    log.info("random-init: head untrained%s", "" if args.dino_weights else ", encoder untrained")
    return loaded, height, width


def run(args: argparse.Namespace) -> list[Path]:
    """Do the export; return the written paths."""
    from dtd_runtime.io.files import atomic_output
    from export.onnx_export import build_onnx

    out, derived = _check_args(args)
    loaded, height, width = _load(args)
    data, report = build_onnx(loaded, height=height, width=width, opset=args.opset,
                              fuse_attention=not args.no_fuse_attention)
    written = []
    with atomic_output(out) as tmp:  # the fp32 model appears only once everything succeeded
        try:
            Path(tmp).write_bytes(data)
        except OSError as exc:
            raise OutputError(f"cannot write {str(out)!r}: {exc.strerror or exc}") from None
        if args.check:
            _check_with_runtime(loaded, Path(tmp), out, height, width)
        try:
            _quantized(args, Path(tmp), out, derived, written)
        except BaseException:  # neither the fp32 model nor a derived file of this run appears
            for path in written:
                with contextlib.suppress(OSError):
                    path.unlink()
            raise
    written.insert(0, out)
    log.info("exported %s (%.1f MB, %dx%d, %s weights) in %.1f s", out, report.size_bytes / 1e6, height, width,
             report.weights, report.seconds)
    return written


def _quantized(args: argparse.Namespace, tmp: Path, out: Path, derived: dict[str, Path], written: list[Path]) -> None:
    """Write the ``--quantize`` files of the fp32 model at ``tmp`` (to become ``out``), appending each
    path to ``written`` once it is written."""
    for kind, path in derived.items():
        if kind == "int8":
            from export.quantize import DynamicOptions, quantize_int8

            options = DynamicOptions(reduce_range=args.int8_reduce_range, per_channel=args.int8_per_channel,
                                     weight_type=args.int8_weight_type or "s8")
            written.append(quantize_int8(tmp, path, calibration_images=args.calibration_images,
                                         eval_pairs=args.eval_pairs, scope=args.int8_scope or "encoder",
                                         options=options, source_name=out.name).path)
        else:
            from export.nncf_quantize import quantize_nncf

            written.append(quantize_nncf(tmp, path, calibration=args.calibration_images, source_name=out.name).path)


def _check_with_runtime(loaded, path: Path, shown_as: Path, height: int, width: int) -> None:
    """``--check``: the file at ``path`` (to become ``shown_as``) loads in the runtime's onnx backend
    (``new_backend("onnx", ...)``, what users run: contract and graph checks), and its outputs on a
    synthetic pair match torch; ModelError beyond the limits."""
    from dtd_runtime.backends import new_backend
    from export.onnx_export import PARITY_MAX_DISPARITY_PX, PARITY_MAX_MASK_SHARE, compare_pairs
    from export.quantize import synthetic_pairs

    try:
        backend = new_backend("onnx", path)
    except ModelError as exc:  # name the file the user asked for, not the temporary one
        raise ModelError(f"--check: {str(exc).replace(str(path), str(shown_as))}") from None
    _, left, right = synthetic_pairs(height, width, 1)[0]
    parity = compare_pairs(loaded, backend, [(left, right)])
    log.info("check: the runtime's onnx backend loads the model; vs torch: max |disparity diff| %.3g px, "
             "mask disagreement %.3g%%", parity.max_abs_disparity_px, 100 * parity.mask_disagreement)
    if not parity.ok():
        raise ModelError(f"--check failed: onnxruntime vs torch max |disparity diff| "
                         f"{parity.max_abs_disparity_px:.3g} px (limit {PARITY_MAX_DISPARITY_PX}), mask "
                         f"disagreement {100 * parity.mask_disagreement:.3g}% "
                         f"(limit {100 * PARITY_MAX_MASK_SHARE}%)")


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at emit time (main() may run many times in one process)."""

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


@contextlib.contextmanager
def _progress_logging(debug: bool):
    """INFO progress of ``export`` and ``dtd_runtime`` on stderr for one run; logger state restored after."""
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter(f"{PROG}: %(message)s"))
    names = ("export", "dtd_runtime", "onnxscript", "onnx_ir", "torch.onnx")
    saved = {n: (logging.getLogger(n).level, logging.getLogger(n).propagate) for n in names}
    try:
        for name in ("export", "dtd_runtime"):
            logger = logging.getLogger(name)
            logger.setLevel(logging.DEBUG if debug else logging.INFO)
            logger.addHandler(handler)
            logger.propagate = False
        # their INFO chatter (and torch's "torchvision is not installed") is not progress
        for noisy, level in (("onnxscript", logging.WARNING), ("onnx_ir", logging.WARNING),
                             ("torch.onnx", logging.ERROR)):
            logging.getLogger(noisy).setLevel(level)
        yield
    finally:
        for name in ("export", "dtd_runtime"):
            logging.getLogger(name).removeHandler(handler)
        for name, (level, propagate) in saved.items():
            logging.getLogger(name).setLevel(level)
            logging.getLogger(name).propagate = propagate


def _run_and_print(args: argparse.Namespace) -> int:
    with _progress_logging(args.debug):
        for path in run(args):
            print(path)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(PROG, build_parser(), _run_and_print, argv)


if __name__ == "__main__":
    sys.exit(main())
