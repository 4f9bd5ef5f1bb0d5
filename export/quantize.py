"""int8 version of an exported DTD model, with its deviation from fp32 measured and recorded.

Two modes (onnxruntime.quantization, after ``quant_pre_process``, which is needed or half the
MatMuls stay fp32 behind Identity nodes):

* ``dynamic`` (default, no calibration images): weight MatMuls (constant B) quantized u8s8
  (activations uint8 quantized per call, weights int8 per tensor); Convs, attention
  MatMuls, softmax and the matching stay fp32. Its options (:class:`DynamicOptions`, the levers
  for CPUs without VNNI, whose u8s8 kernel (AVX2's VPMADDUBSW) sums pairs of u8*s8 products in
  saturating int16): ``reduce_range`` (7-bit weights, onnxruntime's remedy), ``per_channel``
  (one weight scale per output column) and ``weight_type`` "u8" (u8u8, another kernel);
* ``static`` (``calibration_images`` given): QDQ, every MatMul of the scope with uint8
  activations whose ranges come from running the fp32 model on the calibration pairs: the
  weight MatMuls, and attention's products only in an export without fused attention
  (``--no-fuse-attention``; the default export's attention nodes hold no MatMul). The mode
  string in the metadata counts both (:func:`quantized_ops`).

Scopes (:data:`SCOPES`): the encoder's MatMuls (default), all MatMuls, those of the second half
of the encoder's blocks (``encoder-late``: blocks 7-12 of ViT-S's 12) or those of the blocks' MLPs
(``mlp``: fc1 and fc2), as the exporter's name scopes place them (:func:`export.naming.encoder_block`).
The scope and a dynamic file's options are recorded in its metadata (``scope``, and
:data:`~dtd_runtime.model.contract.QUANTIZATION_OPTIONS` as strings), which the fast contract matches.

The deviation (mean |disparity_int8 - disparity_fp32| in input pixels, share of pixels off by
more than 1 px, per pair and overall) is measured on ``eval_pairs`` (pair folders, resized to
the model's input size) or, without them, on deterministic synthetic pairs, and written into
the int8 model's metadata (``dtd.quantization_deviation``, ``dtd.precision = "int8"``).
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import onnx

from dtd_runtime.model.contract import QUANTIZATION_OPTIONS, build_metadata, parse_contract
from dtd_runtime.errors import InputError, ModelError, UsageError, first_line
from dtd_runtime.io.files import write_bytes_atomic
from export.naming import encoder_block, in_scope
from export.onnx_export import check_output_path, finalize, ort_session, read_metadata, run_session

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
#: synthetic pairs used for the deviation when no eval pairs are given
N_SYNTHETIC = 4


@dataclass(frozen=True)
class QuantReport:
    path: Path
    size_bytes: int
    seconds: float  # quantization + deviation measurement + write
    mode: str  # "dynamic" or "static"
    deviation: dict[str, Any] = field(default_factory=dict)


# ---- stereo pairs --------------------------------------------------------------------------
def find_pairs(folder: str | os.PathLike) -> list[tuple[str, Path, Path]]:
    """(name, left, right) for every folder at or below ``folder`` holding ``left.*`` and ``right.*``."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"pair folder {str(root)!r} does not exist or is not a folder")
    found = []
    for d in sorted([root, *(p for p in root.rglob("*") if p.is_dir())]):
        views = {}
        for view in ("left", "right"):
            hits = sorted(p for p in d.iterdir() if p.stem == view and p.suffix.lower() in IMAGE_SUFFIXES)
            if hits:
                views[view] = hits[0]
        if len(views) == 2:
            found.append((str(d.relative_to(root)) if d != root else d.name, views["left"], views["right"]))
    if not found:
        raise InputError(f"no stereo pairs (folders with left.* and right.* images) under {str(root)!r}")
    return found


def load_image(path: Path, height: int, width: int) -> np.ndarray:
    """Image file -> float32 RGB in [0, 1] of shape (1, 3, height, width) (area resize)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)  # [h, w, 3] BGR uint8
    if img is None:
        raise InputError(f"cannot decode image {str(path)!r}")
    img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    rgb = img[:, :, ::-1].astype(np.float32) / 255.0  # [H, W, 3]
    return np.ascontiguousarray(rgb.transpose(2, 0, 1)[None])  # [1, 3, H, W]


def load_pairs(folder: str | os.PathLike, height: int, width: int,
               limit: int | None = None) -> list[tuple[str, np.ndarray, np.ndarray]]:
    pairs = find_pairs(folder)[:limit]
    return [(name, load_image(lp, height, width), load_image(rp, height, width)) for name, lp, rp in pairs]


def synthetic_pairs(height: int, width: int, n: int = N_SYNTHETIC) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Deterministic textured-plane pairs (``export.synthetic.render_pair``, seeds 0..n-1)."""
    from export.synthetic import render_pair

    max_disp = min(24.0, width / 4)
    out = []
    for seed in range(n):
        p = render_pair(height, width, seed=seed, min_disp=min(2.0, max_disp / 4), max_disp=max_disp)
        out.append((f"synthetic_{seed}", p.left[None].astype(np.float32), p.right[None].astype(np.float32)))
    return out


# ---- deviation -------------------------------------------------------------------------------
def measure_deviation(reference: Any, candidate: Any, pairs: Sequence[tuple[str, np.ndarray, np.ndarray]],
                      *, data: str = "") -> dict[str, Any]:
    """Disparity deviation of ``candidate`` from ``reference`` (paths, bytes or sessions).

    Returns {"mean_abs_px", "share_gt_1px", "max_abs_px", "pairs", "data", "per_case":
    {name: {"mean_abs_px", "share_gt_1px", "max_abs_px"}}}; the overall numbers are over all
    pixels of all pairs (every pair has the same size).
    """
    ref = reference if hasattr(reference, "run") else ort_session(reference)
    cand = candidate if hasattr(candidate, "run") else ort_session(candidate)
    per_case: dict[str, dict[str, float]] = {}
    total_abs = total_gt1 = 0.0
    total_px = 0
    worst = 0.0
    for name, left, right in pairs:
        diff = np.abs(run_session(cand, left, right)["disparity"] - run_session(ref, left, right)["disparity"])
        per_case[name] = {"mean_abs_px": float(diff.mean()), "share_gt_1px": float((diff > 1.0).mean()),
                          "max_abs_px": float(diff.max())}
        total_abs += float(diff.sum())
        total_gt1 += float((diff > 1.0).sum())
        total_px += diff.size
        worst = max(worst, float(diff.max()))
        log.info("deviation %s: mean %.4f px, > 1 px %.3f%%", name, per_case[name]["mean_abs_px"],
                 100 * per_case[name]["share_gt_1px"])
    if not total_px:
        raise UsageError("measure_deviation needs at least one pair")
    return {"mean_abs_px": total_abs / total_px, "share_gt_1px": total_gt1 / total_px, "max_abs_px": worst,
            "pairs": len(per_case), "data": data, "per_case": per_case}


# ---- quantization ----------------------------------------------------------------------------
class _PairReader:
    """onnxruntime CalibrationDataReader over (name, left, right) pairs."""

    def __init__(self, pairs: Sequence[tuple[str, np.ndarray, np.ndarray]]) -> None:
        self._feeds = iter([{"left": left, "right": right} for _, left, right in pairs])

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._feeds, None)

    def rewind(self) -> None:  # pragma: no cover - part of the reader protocol, unused here
        raise NotImplementedError


#: which MatMuls a scope quantizes (see the module docstring)
SCOPES = ("encoder", "all", "encoder-late", "mlp")
#: DynamicOptions.weight_type -> onnxruntime's QuantType member, and the words of the mode string
WEIGHT_TYPES = {"s8": ("QInt8", "int8"), "u8": ("QUInt8", "uint8")}


@dataclass(frozen=True)
class DynamicOptions:
    """The knobs of onnxruntime's ``quantize_dynamic`` a dynamic int8 file is made with; the defaults
    are the file ``dtd-export --quantize int8`` has always written."""

    #: 7-bit weights ([-64, 64] int8, [0, 127] uint8): no int16 saturation in AVX2's u8s8 kernel
    reduce_range: bool = False
    #: one weight scale (and zero point) per output column instead of one per tensor
    per_channel: bool = False
    #: "s8" (u8s8, int8 weights) or "u8" (u8u8, uint8 weights)
    weight_type: str = "s8"

    def __post_init__(self) -> None:
        if self.weight_type not in WEIGHT_TYPES:
            raise UsageError(f"weight_type={self.weight_type!r}, expected one of {', '.join(map(repr, WEIGHT_TYPES))}")
        for name in ("reduce_range", "per_channel"):
            if not isinstance(getattr(self, name), bool):
                raise UsageError(f"{name}={getattr(self, name)!r}, expected True or False")

    def metadata(self) -> dict[str, str]:
        """The options as ``dtd.quantization_deviation`` records them (strings, the keys of
        :data:`~dtd_runtime.model.contract.QUANTIZATION_OPTIONS`)."""
        meta = {"reduce_range": str(self.reduce_range).lower(), "per_channel": str(self.per_channel).lower(),
                "weight_type": self.weight_type}
        assert set(meta) == set(QUANTIZATION_OPTIONS)
        return meta

    def words(self) -> str:
        """``u8s8 (weights int8 per tensor, activations uint8 per call)`` and so on, for the mode string."""
        bits = ", 7-bit" if self.reduce_range else ""
        return (f"u8{self.weight_type} (weights {WEIGHT_TYPES[self.weight_type][1]}{bits} per "
                f"{'channel' if self.per_channel else 'tensor'}, activations uint8 per call)")


def _in_matmul_scope(node, scope: str, late_from: int) -> bool:
    if scope == "all":
        return True
    if scope == "encoder":
        return bool(in_scope(node, "net.encoder"))
    block = encoder_block(node)
    if block is None:
        return False
    return block[0] >= late_from if scope == "encoder-late" else block[1].split(".")[0] == "mlp"


def _scoped_matmuls(model_path: Path, scope: str) -> list[str]:
    """Names of the MatMul nodes in ``scope`` (:data:`SCOPES`; "encoder": those the exporter scoped under
    net.encoder, "encoder-late": those of blocks depth // 2 and later, "mlp": those of the blocks' MLPs)."""
    model = onnx.load(str(model_path))
    blocks = [b[0] for b in map(encoder_block, model.graph.node) if b is not None]
    late_from = (max(blocks) + 1) // 2 if blocks else 0
    names = [node.name for node in model.graph.node
             if node.op_type == "MatMul" and _in_matmul_scope(node, scope, late_from)]
    if not names:
        raise ModelError(f"no MatMul nodes in scope {scope!r} in {str(model_path)!r} (not a dtd-export model?)")
    return names


#: ops that only move or select values: a DequantizeLinear behind them still feeds an int8 kernel
_LAYOUT_OPS = {"Gather", "Transpose", "Reshape", "Squeeze", "Unsqueeze", "Flatten", "Slice", "Split"}


def quantized_ops(model) -> dict[str, int]:
    """What a QDQ graph (an ``onnx.ModelProto``) quantizes: MatMul nodes, those whose inputs are all
    quantized (each from a DequantizeLinear, possibly through layout ops such as the Gather/Transpose
    that pick q and k of a ViT block), those with one such input only, the attention products among
    them (MatMuls with no constant input), and fused attention nodes (com.microsoft
    MultiHeadAttention) with a quantized input."""
    made_by = {out: node for node in model.graph.node for out in node.output}
    constants = {init.name for init in model.graph.initializer}

    def dequantized(name: str) -> bool:
        node = made_by.get(name)
        while node is not None and node.op_type in _LAYOUT_OPS:
            node = made_by.get(node.input[0])
        return node is not None and node.op_type == "DequantizeLinear"

    def constant(name: str) -> bool:
        node = made_by.get(name)
        while node is not None and node.op_type in _LAYOUT_OPS | {"DequantizeLinear"}:
            name, node = node.input[0], made_by.get(node.input[0])
        return name in constants or (node is not None and node.op_type == "Constant")

    matmuls = [n for n in model.graph.node if n.op_type == "MatMul"]
    products = [n for n in matmuls if not any(constant(i) for i in n.input)]  # activation x activation
    mha = [n for n in model.graph.node if n.op_type == "MultiHeadAttention"]
    return {"matmul": len(matmuls),
            "matmul_quantized": sum(all(dequantized(i) for i in n.input) for n in matmuls),
            "matmul_one_input_quantized": sum(sum(dequantized(i) for i in n.input) == 1 for n in matmuls),
            "activation_products": len(products),
            "activation_products_quantized": sum(all(dequantized(i) for i in n.input) for n in products),
            "attention": len(mha), "attention_quantized": sum(any(dequantized(i) for i in n.input) for n in mha)}


def _quantize(fp32_path: Path, work: Path, mode: str, calibration: Sequence | None, scope: str,
              options: DynamicOptions) -> Path:
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_dynamic, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre = work / "pre.onnx"
    out = work / "int8.onnx"
    t = time.perf_counter()
    # static shapes are already inferred by onnx (export_onnx); onnxruntime's symbolic inference
    # trips over the exporter's Expand nodes, so only its optimisation and onnx inference run
    # skip_optimization: export_onnx already folded the weight transposes (no Identity/Transpose
    # in front of the weights), and onnxruntime's optimizer would rename the MatMuls into Gemms
    quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True, skip_optimization=True)
    nodes = _scoped_matmuls(pre, scope)
    log.info("quant_pre_process: %.1f s", time.perf_counter() - t)
    t = time.perf_counter()
    if mode == "dynamic":
        quantize_dynamic(str(pre), str(out), op_types_to_quantize=["MatMul"], nodes_to_quantize=nodes,
                         weight_type=getattr(QuantType, WEIGHT_TYPES[options.weight_type][0]),
                         per_channel=options.per_channel, reduce_range=options.reduce_range,
                         extra_options={"MatMulConstBOnly": True})
    else:
        quantize_static(str(pre), str(out), _PairReader(calibration or []), quant_format=QuantFormat.QDQ,
                        op_types_to_quantize=["MatMul"], nodes_to_quantize=nodes, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, per_channel=True,
                        extra_options={"MatMulConstBOnly": False})
    log.info("quantize_%s: %.1f s", mode, time.perf_counter() - t)
    return out


def quantize_int8(fp32_path: str | os.PathLike, out_path: str | os.PathLike, *,
                  calibration_images: str | os.PathLike | Sequence[tuple[str, np.ndarray, np.ndarray]] | None = None,
                  eval_pairs: str | os.PathLike | Sequence[tuple[str, np.ndarray, np.ndarray]] | None = None,
                  calibration_limit: int | None = 8, scope: str = "encoder",
                  options: DynamicOptions | None = None, source_name: str | None = None) -> QuantReport:
    """Quantize an exported fp32 DTD model to int8 and record its deviation from fp32.

    Args:
        fp32_path: a model written by :func:`export.onnx_export.export_onnx` (with the contract).
        out_path: the int8 model, written atomically.
        calibration_images: folder of pair folders (``left.*``, ``right.*``) or loaded pairs;
            given, the static QDQ mode is used with up to ``calibration_limit`` pairs, else dynamic.
        eval_pairs: folder of pair folders, or loaded (name, left, right) pairs of shape
            (1, 3, H, W), for the deviation; default: synthetic pairs.
        scope: "encoder" (default: the ViT's MatMuls only; the head's matching features stay
            fp32), "all" MatMuls, "encoder-late" (the second half of the ViT's blocks) or "mlp"
            (the ViT blocks' MLPs).
        options: the dynamic mode's :class:`DynamicOptions` (default: today's file); the static
            mode takes none (UsageError).
        source_name: the fp32 model's name in the int8 model's description (default: the
            name of ``fp32_path``; ``dtd-export`` passes the final name of its temporary file).
    """
    if scope not in SCOPES:
        raise UsageError(f"scope={scope!r}, expected one of {SCOPES}")
    if calibration_images is not None and options not in (None, DynamicOptions()):
        raise UsageError(f"{options} are options of dynamic int8; static int8 (calibration images given) "
                         "quantizes its weights per channel to 8 bits")
    options = options or DynamicOptions()
    start = time.perf_counter()
    fp32_path = Path(fp32_path)
    target = check_output_path(out_path)
    meta = read_metadata(fp32_path)
    contract = parse_contract(meta, source=str(fp32_path))
    if contract.precision != "fp32":
        raise UsageError(f"{str(fp32_path)!r} is already {contract.precision}; quantize the fp32 export")
    h, w = contract.input_height, contract.input_width
    mode = "static" if calibration_images is not None else "dynamic"
    calibration = None
    if isinstance(calibration_images, (str, os.PathLike)):
        calibration = load_pairs(calibration_images, h, w, calibration_limit)
    elif calibration_images is not None:
        calibration = list(calibration_images)[:calibration_limit]
    if eval_pairs is None:
        pairs, data = synthetic_pairs(h, w), f"{N_SYNTHETIC} synthetic pairs (export.synthetic.render_pair)"
    elif isinstance(eval_pairs, (str, os.PathLike)):
        pairs = load_pairs(eval_pairs, h, w)
        data = f"{len(pairs)} pairs from {Path(eval_pairs).name}/ resized to {w}x{h}"
    else:
        pairs, data = list(eval_pairs), f"{len(eval_pairs)} given pairs"
    with tempfile.TemporaryDirectory(prefix="dtd-quant-") as tmp:
        try:
            qpath = _quantize(fp32_path, Path(tmp), mode, calibration, scope, options)
        except (OSError, RuntimeError, ValueError, TypeError, onnx.checker.ValidationError) as exc:
            raise ModelError(f"int8 quantization of {str(fp32_path)!r} failed: {first_line(exc)}") from exc
        deviation = measure_deviation(fp32_path, qpath, pairs, data=data)
        proto = onnx.load(str(qpath))
        if mode == "dynamic":
            deviation["mode"] = f"{mode}: {scope} weight MatMuls {options.words()}, Conv fp32"
            deviation.update(options.metadata())
        else:
            ops = quantized_ops(proto)
            deviation["mode"] = (f"{mode}: QDQ, {ops['matmul_quantized']} {scope} MatMuls u8s8 "
                                 f"({ops['activation_products_quantized']} of them activation products), "
                                 f"per-channel weights, {len(calibration or [])} calibration pairs, Conv fp32")
        deviation["scope"] = scope
    new_meta = build_metadata(config=contract.config, zeta=contract.zeta, input_height=h, input_width=w,
                              weights=contract.weights, package_version=contract.package_version, precision="int8",
                              export_date=contract.export_date, source_sha256=contract.source_sha256,
                              quantization_deviation=deviation, sources=contract.sources)
    data_bytes = finalize(proto, new_meta, doc=f"int8 ({mode}) of {source_name or fp32_path.name}")
    write_bytes_atomic(target, data_bytes)
    seconds = time.perf_counter() - start
    log.info("wrote %s (%.1f MB, %s) in %.1f s: deviation mean %.4f px, > 1 px %.3f%%", target,
             len(data_bytes) / 1e6, mode, seconds, deviation["mean_abs_px"], 100 * deviation["share_gt_1px"])
    return QuantReport(path=target, size_bytes=len(data_bytes), seconds=seconds, mode=mode, deviation=deviation)
