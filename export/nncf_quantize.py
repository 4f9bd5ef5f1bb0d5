"""Static int8 of an fp32 export by NNCF post-training quantization, for OpenVINO: the fast mode's file.

    dtd-export ... --quantize nncf-int8 [--calibration-images DIR] -o dtd.onnx   # writes dtd.nncf_int8.onnx too
    quantize_nncf("dtd.onnx", "dtd.nncf_int8.onnx", calibration="pairs/")        # the same from Python

NNCF (``pip install "dtd-runtime[export,nncf]"``, pinned: its API moves between releases) inserts
QuantizeLinear/DequantizeLinear pairs: 8-bit, per-channel weights, transformer model type, so the
MatMuls are quantized while softmax, norms and GELU stay fp32. The recipe (:data:`RECIPE`, the
defaults of :func:`quantize_nncf`) is the one the fast mode's contract measured
(``dtd_runtime/fast_contract.json``, mode ``openvino-nncf-int8-bf16``):

- ``attention="matmul"``: the ViT's fused attention is first rewritten to MatMul-Softmax-MatMul
  (:func:`export.attention_forms.rewrite`), so that NNCF quantizes each block's q.k^T product as
  well (the softmax's product with v stays float); ``"mha"`` quantizes the fused file as it is,
  whose attention NNCF leaves float;
- ``scope="encoder"``: every node outside the ViT (the exporter's ``net.encoder`` name scope)
  stays fp32. Quantizing the head as well failed the contract on the trained stand-in
  (``encoder+transformer``: held-back EPE +5.8 %; ``all``: disparities overflow; 2026-12-21,
  benchmarks/README.md);
- SmoothQuant on, preset ``performance`` (symmetric activations).

Calibration: the pair folders of ``calibration`` (``left.*``/``right.*``, resized to the model's
input), then ``synthetic`` textured-plane pairs (:mod:`export.synthetic`, seeds 5000+, not the
held-back evaluation seeds). Calibrate on pairs that are NOT in your evaluation set.

The written file keeps the DTD contract (``dtd.precision = "int8"``; ``dtd.quantization_deviation``
holds the recipe as ``mode``/``tool``, by which ``precision="fast"`` recognises it), so the runtime
loads it like any int8 export; OpenVINO reads the QDQ pairs as int8 kernels, and with the bf16
precision hint runs the other ops in bf16. Accuracy is not measured here: judge the file by the
stand-in contract (``python -m benchmarks.standin.int8_deviation --nncf FILE``) or on your data (``dtd-bench --contract``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dtd_runtime.errors import ModelError, UsageError, require_extra

log = logging.getLogger(__name__)
#: scope -> the exporter's name scopes whose nodes NNCF may quantize (None: every node it picks)
SCOPES: dict[str, tuple[str, ...] | None] = {
    "encoder": ("net.encoder",), "encoder+transformer": ("net.encoder", "net.transformer"), "all": None}
PRESETS = ("performance", "mixed")
#: the mode string of every file written here (``dtd.quantization_deviation["mode"]``)
MODE = "static: NNCF QDQ (OpenVINO int8)"
#: the NNCF version the recipe was measured with (the ``nncf`` extra pins it)
NNCF_VERSION = "3.4.0"
#: first seed of the synthetic calibration pairs
SYNTHETIC_SEED = 5000


@dataclass(frozen=True)
class NncfReport:
    """What :func:`quantize_nncf` wrote."""

    path: Path
    size_bytes: int
    seconds: float  # calibration + quantization + write
    info: dict[str, Any] = field(default_factory=dict)  # the recipe as recorded in the file's metadata
    ops: dict[str, int] = field(default_factory=dict)  # export.quantize.quantized_ops of the written graph


def import_nncf() -> Any:
    """The ``nncf`` module, or UsageError saying how to install it."""
    return require_extra("nncf", "int8 by NNCF", "export,nncf")


@contextlib.contextmanager
def _output_to_stderr():
    """Meanwhile NNCF's progress bars and its logger's warnings go to stderr (stdout is for the CLIs'
    results), and its INFO lines (one per node it leaves unquantized, hundreds) are dropped."""
    nncf_log = logging.getLogger("nncf")
    handlers = [h for h in nncf_log.handlers
                if isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler)]
    streams = [h.setStream(sys.stderr) for h in handlers]  # setStream returns the old stream
    level = nncf_log.level
    nncf_log.setLevel(max(level, logging.WARNING))
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        nncf_log.setLevel(level)
        for handler, stream in zip(handlers, streams):
            if stream is not None:
                handler.setStream(stream)


def calibration_feeds(folder: str | os.PathLike | None, synthetic: int, height: int,
                      width: int) -> list[dict[str, np.ndarray]]:
    """Feeds {"left", "right"} of shape (1, 3, H, W) for calibration: the folder's pairs, then synthetic ones."""
    from export.quantize import load_pairs
    from export.synthetic import render_pair

    if synthetic < 0:
        raise UsageError(f"synthetic={synthetic}: expected a count >= 0")
    feeds = [{"left": left, "right": right} for _, left, right in (load_pairs(folder, height, width) if folder else [])]
    max_disp = min(24.0, width / 4)
    for seed in range(SYNTHETIC_SEED, SYNTHETIC_SEED + synthetic):
        p = render_pair(height, width, seed=seed, min_disp=min(2.0, max_disp / 4), max_disp=max_disp)
        feeds.append({"left": p.left[None].astype(np.float32), "right": p.right[None].astype(np.float32)})
    if not feeds:
        raise UsageError("no calibration pairs: give a folder of pairs or synthetic > 0")
    return feeds


def recipe(*, scope: str = "encoder", attention: str = "matmul", smooth_quant: bool = True,
           preset: str = "performance", version: str = NNCF_VERSION) -> str:
    """The ``tool`` line recorded in the file: what ``precision="fast"`` matches against the contract."""
    return (f"nncf {version} post-training quantization, ONNX backend, transformer model type, preset {preset}, "
            f"scope {scope}, smooth quant {'on' if smooth_quant else 'off'}, attention {attention}")


#: the recipe of the fast mode's contract (the defaults of :func:`quantize_nncf`)
RECIPE = recipe()


def quantize_model(model, feeds: Sequence[dict[str, np.ndarray]], *, scope: str = "encoder",
                   attention: str = "matmul", smooth_quant: bool = True, preset: str = "performance"):
    """(quantized ``onnx.ModelProto``, the graph NNCF quantized, its ``tool`` line) of an fp32 export's
    ``model``, calibrated on ``feeds`` (:func:`calibration_feeds`). ``attention``: the form NNCF sees
    (:func:`export.attention_forms.rewrite`: "matmul" or "mha")."""
    from export.attention_forms import rewrite
    from export.naming import in_scope

    if scope not in SCOPES:
        raise UsageError(f"scope={scope!r}, expected one of {', '.join(map(repr, SCOPES))}")
    if attention not in ("matmul", "mha"):
        raise UsageError(f"attention={attention!r}, expected 'matmul' or 'mha'")
    if preset not in PRESETS:
        raise UsageError(f"preset={preset!r}, expected one of {', '.join(map(repr, PRESETS))}")
    nncf = import_nncf()
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters, AdvancedSmoothQuantParameters

    model = rewrite(model, attention)
    scopes = SCOPES[scope]
    stay_float = [n.name for n in model.graph.node
                  if scopes is not None and not any(in_scope(n, name) for name in scopes)]
    if scopes is not None and len(stay_float) == len(model.graph.node):
        raise ModelError(f"no node in the {'/'.join(scopes)} name scope (not a dtd-export model?)")
    ignored = nncf.IgnoredScope(names=stay_float) if scopes is not None else None
    advanced = None if smooth_quant else AdvancedQuantizationParameters(
        smooth_quant_alphas=AdvancedSmoothQuantParameters(matmul=-1))
    try:
        with _output_to_stderr():
            quantized = nncf.quantize(model, nncf.Dataset(list(feeds)), subset_size=len(feeds),
                                      model_type=nncf.ModelType.TRANSFORMER, preset=nncf.QuantizationPreset(preset),
                                      ignored_scope=ignored, advanced_parameters=advanced)
    except (RuntimeError, ValueError, TypeError, OSError) as exc:  # NNCF's and onnxruntime's own errors
        from dtd_runtime.errors import first_line

        raise ModelError(f"NNCF quantization failed: {first_line(exc)}") from exc
    tool = recipe(scope=scope, attention=attention, smooth_quant=smooth_quant, preset=preset, version=nncf.__version__)
    return quantized, model, tool


def write_int8(quantized, contract, out_path: str | os.PathLike, info: dict[str, Any], source_name: str) -> tuple[Path, int]:
    """Write ``quantized`` atomically with the fp32 file's ``contract`` (``dtd_runtime.model.contract.parse_contract``
    of it), ``dtd.precision = "int8"`` and ``dtd.quantization_deviation = {"mode": MODE, **info}``;
    ``source_name``: the fp32 model's name in the description. Returns (path, bytes written)."""
    from dtd_runtime.model.contract import build_metadata
    from dtd_runtime.io.files import write_bytes_atomic
    from export.onnx_export import check_output_path, finalize

    target = check_output_path(out_path)
    meta = build_metadata(config=contract.config, zeta=contract.zeta, input_height=contract.input_height,
                          input_width=contract.input_width, weights=contract.weights,
                          package_version=contract.package_version, precision="int8",
                          export_date=contract.export_date, source_sha256=contract.source_sha256,
                          quantization_deviation={"mode": MODE, **info}, sources=contract.sources)
    data = finalize(quantized, meta, doc=f"int8 (NNCF) of {source_name}")
    write_bytes_atomic(target, data)
    return target, len(data)


def quantize_nncf(fp32_path: str | os.PathLike, out_path: str | os.PathLike, *,
                  calibration: str | os.PathLike | None = None, synthetic: int = 4, scope: str = "encoder",
                  attention: str = "matmul", smooth_quant: bool = True, preset: str = "performance",
                  source_name: str | None = None) -> NncfReport:
    """Quantize the fp32 export ``fp32_path`` to ``out_path`` by NNCF (see the module docstring).

    Args:
        fp32_path: a model written by ``dtd-export`` (with the contract; fp32).
        out_path: the int8 file, written atomically (``<name>.nncf_int8.onnx`` beside the fp32
            model is where ``precision="fast"`` looks for it).
        calibration: folder of pair folders (``left.*``, ``right.*``), not in the evaluation set.
        synthetic: synthetic calibration pairs added after the folder's (seeds 5000+).
        scope, attention, smooth_quant, preset: the recipe; the defaults are the fast contract's.
        source_name: the fp32 model's name in the file's description (default: ``fp32_path``'s).
    """
    import onnx

    from dtd_runtime.model.contract import parse_contract
    from export.onnx_export import check_output_path, read_metadata
    from export.quantize import quantized_ops

    t0 = time.perf_counter()
    fp32_path = Path(fp32_path)
    check_output_path(out_path)  # before the calibration runs
    contract = parse_contract(read_metadata(fp32_path), source=str(fp32_path))
    if contract.precision != "fp32":
        raise UsageError(f"{str(fp32_path)!r} is already {contract.precision}; quantize the fp32 export")
    feeds = calibration_feeds(calibration, synthetic, contract.input_height, contract.input_width)
    log.info("NNCF int8 of %s: %d calibration pairs", source_name or fp32_path.name, len(feeds))
    quantized, _, tool = quantize_model(onnx.load(str(fp32_path)), feeds, scope=scope, attention=attention,
                                        smooth_quant=smooth_quant, preset=preset)
    info = {"tool": tool, "calibration_pairs": len(feeds),
            "calibration": f"{Path(calibration).name if calibration else 'none'} + {synthetic} synthetic "
                           f"(seeds {SYNTHETIC_SEED}+)"}
    path, size = write_int8(quantized, contract, out_path, info, source_name or fp32_path.name)
    seconds = time.perf_counter() - t0
    ops = quantized_ops(quantized)
    log.info("wrote %s (%.1f MB, %d of %d MatMuls quantized) in %.1f s", path, size / 1e6, ops["matmul_quantized"],
             ops["matmul"], seconds)
    return NncfReport(path=path, size_bytes=size, seconds=seconds, info=info, ops=ops)
