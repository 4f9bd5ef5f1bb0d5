"""Static int8 of an fp32 export by NNCF post-training quantization (ONNX backend), for OpenVINO.

    python -m benchmarks.nncf_int8 dtd.onnx -o dtd.nncf_int8.onnx [--calibration DIR] [--synthetic 4]

NNCF inserts QuantizeLinear/DequantizeLinear pairs (8-bit, per-channel weights, transformer
model type: MatMuls; softmax, norms and GELU stay fp32). ``--attention matmul`` (default) first
rewrites the ViT's fused attention (com.microsoft.MultiHeadAttention) into MatMul-Softmax-MatMul
(``benchmarks.attention_forms.rewrite``), so that NNCF quantizes each block's q.k^T product as well
(the softmax's product with v stays float); ``--attention mha`` quantizes the file as it is, whose
attention NNCF leaves float (with the bf16 hint the matmul-form file took 0.91x the time of the
mha-form one on the Zen 4 VM, 2026-12-21: benchmarks/README.md, "Attention forms").
``--softmax-v-int8`` (a probe, :func:`quantize_softmax_v`) quantizes the softmax @ v product too,
which fails the fast-mode contract on the stand-in. ``--scope encoder`` (default) keeps
every node outside the ViT (the exporter's ``net.encoder`` name scope) fp32, as the dtd-export
int8 does: quantizing the head as well fails the fast-mode contract on the trained stand-in
(``--scope encoder+transformer``: held-back EPE +5.8 %; ``--scope all``: disparities overflow;
2026-12-21, benchmarks/README.md). Calibrated on the pair folders of ``--calibration`` (``left.*``/``right.*``, resized to the
model's input) plus ``--synthetic`` textured-plane pairs (export.synthetic, seeds 5000+:
not the held-back evaluation seeds). OpenVINO's CPU plugin reads the QDQ pairs as int8
kernels; the file keeps the DTD contract (``dtd.precision = "int8"``), so the runtime loads
it like any int8 export. Calibrate on pairs that are NOT in the evaluation set (the
default folder list of ``benchmarks/README.md``: real pairs without GT).
Accuracy is not measured here: judge the file by the stand-in contract (dtd-eval).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("nncf_int8")
#: --scope: the exporter's name scopes whose nodes NNCF may quantize (None: every node it picks)
SCOPES = {"encoder": ("net.encoder",), "encoder+transformer": ("net.encoder", "net.transformer"), "all": None}


def calibration_feeds(folder: str | None, synthetic: int, height: int, width: int) -> list[dict[str, np.ndarray]]:
    """Feeds {"left", "right"} of shape (1, 3, H, W) for calibration: the folder's pairs, then synthetic ones."""
    from export.quantize import load_pairs
    from export.synthetic import render_pair

    feeds = [{"left": left, "right": right} for _, left, right in (load_pairs(folder, height, width) if folder else [])]
    max_disp = min(24.0, width / 4)
    for seed in range(5000, 5000 + synthetic):
        p = render_pair(height, width, seed=seed, min_disp=min(2.0, max_disp / 4), max_disp=max_disp)
        feeds.append({"left": p.left[None].astype(np.float32), "right": p.right[None].astype(np.float32)})
    return feeds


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


def quantize_softmax_v(quantized, fp32, feeds: list[dict[str, np.ndarray]]):
    """Add QDQ pairs to both inputs of each ViT attention's second product (softmax @ v) of a
    matmul-form NNCF file, which NNCF leaves float: the softmax output as uint8 with scale 1/255
    (its range is [0, 1]), v as symmetric int8 with scale max|v| / 127 over ``feeds`` (``fp32``,
    the same graph unquantized, run on onnxruntime). Returns the count of products.

    A measured probe, not a recipe: it fails the fast-mode contract by far on the stand-in (held-back
    EPE 5.49 px against fp32's 2.41, benchmarks/README.md "Attention forms"); which of the two
    quantized inputs costs the accuracy is not measured.
    """
    import onnx
    import onnxruntime as ort
    from onnx import helper, numpy_helper

    products = [n for n in quantized.graph.node if n.op_type == "MatMul" and n.name.endswith("_mha_ctx")]
    if not products:
        raise SystemExit("--softmax-v-int8 needs --attention matmul (no *_mha_ctx product in the graph)")
    probe = onnx.ModelProto()
    probe.CopyFrom(fp32)
    probe.graph.output.extend(helper.make_tensor_value_info(n.input[1], onnx.TensorProto.FLOAT, None) for n in products)
    session = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    vmax = np.zeros(len(products))
    for feed in feeds:
        vmax = np.maximum(vmax, [np.abs(v).max() for v in session.run([n.input[1] for n in products], feed)])
    edits = {}
    for node, top in zip(products, vmax):
        p = node.name
        quantized.graph.initializer.extend([
            numpy_helper.from_array(np.array(1 / 255, np.float32), f"{p}_probs_scale"),
            numpy_helper.from_array(np.array(0, np.uint8), f"{p}_probs_zero"),
            numpy_helper.from_array(np.array(max(top, 1e-6) / 127, np.float32), f"{p}_v_scale"),
            numpy_helper.from_array(np.array(0, np.int8), f"{p}_v_zero")])
        edits[node.name] = [
            helper.make_node("QuantizeLinear", [node.input[0], f"{p}_probs_scale", f"{p}_probs_zero"], [f"{p}_probs_q"]),
            helper.make_node("DequantizeLinear", [f"{p}_probs_q", f"{p}_probs_scale", f"{p}_probs_zero"], [f"{p}_probs_dq"]),
            helper.make_node("QuantizeLinear", [node.input[1], f"{p}_v_scale", f"{p}_v_zero"], [f"{p}_v_q"]),
            helper.make_node("DequantizeLinear", [f"{p}_v_q", f"{p}_v_scale", f"{p}_v_zero"], [f"{p}_v_dq"])]
        node.input[0], node.input[1] = f"{p}_probs_dq", f"{p}_v_dq"
    nodes = [new for n in quantized.graph.node for new in edits.get(n.name, []) + [n]]
    del quantized.graph.node[:]
    quantized.graph.node.extend(nodes)
    return len(products)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", help="fp32 export (dtd-export)")
    p.add_argument("-o", "--output")
    p.add_argument("--inspect", action="store_true", help="print quantized_ops of MODEL (a QDQ file) and stop")
    p.add_argument("--calibration", help="folder of pair folders (left.*, right.*), not in the evaluation set")
    p.add_argument("--synthetic", type=int, default=4, help="synthetic calibration pairs (seeds 5000+)")
    p.add_argument("--scope", default="encoder", choices=sorted(SCOPES),
                   help="encoder: quantize the ViT only (the head stays fp32); encoder+transformer: the ViT and "
                        "the head's self/cross transformer; all: every node NNCF picks")
    p.add_argument("--no-smooth-quant", action="store_true", help="switch NNCF's SmoothQuant off")
    p.add_argument("--softmax-v-int8", action="store_true",
                   help="probe: quantize each attention's softmax @ v as well (quantize_softmax_v; fails the contract)")
    p.add_argument("--attention", default="matmul", choices=["mha", "matmul"],
                   help="form of the ViT attention to quantize: matmul (default: rewritten to MatMul-Softmax-MatMul "
                        "by benchmarks.attention_forms.rewrite, so NNCF quantizes q.k^T too) or mha (the fused "
                        "MultiHeadAttention as exported: its products stay float)")
    p.add_argument("--preset", default="performance", choices=["performance", "mixed"],
                   help="symmetric (performance) or asymmetric activations (mixed)")
    args = p.parse_args(argv)
    import onnx

    if args.inspect:
        print(json.dumps({"model": args.model, **quantized_ops(onnx.load(args.model, load_external_data=False))}))
        return 0
    if not args.output:
        p.error("-o/--output is required (unless --inspect)")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    import nncf

    from dtd_runtime.contract import build_metadata, parse_contract
    from dtd_runtime.io import write_bytes_atomic
    from export.onnx_export import finalize, read_metadata

    meta = read_metadata(args.model)
    contract = parse_contract(meta, source=args.model)
    feeds = calibration_feeds(args.calibration, args.synthetic, contract.input_height, contract.input_width)
    t0 = time.perf_counter()
    model = onnx.load(args.model)
    if args.attention != "mha":
        from benchmarks.attention_forms import rewrite

        model = rewrite(model, args.attention)
    scopes = SCOPES[args.scope]
    stay_float = [n.name for n in model.graph.node if scopes is not None and not any(f"'{name}'" in next(
        (p.value for p in n.metadata_props if p.key == "pkg.torch.onnx.name_scopes"), "") for name in scopes)]
    if scopes is not None and len(stay_float) == len(model.graph.node):
        raise SystemExit(f"{args.model}: no node in the {'/'.join(scopes)} name scope (not a dtd-export model?)")
    ignored = nncf.IgnoredScope(names=stay_float) if scopes is not None else None
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters, AdvancedSmoothQuantParameters

    advanced = AdvancedQuantizationParameters(
        smooth_quant_alphas=AdvancedSmoothQuantParameters(matmul=-1)) if args.no_smooth_quant else None
    quantized = nncf.quantize(model, nncf.Dataset(feeds), subset_size=len(feeds),
                              model_type=nncf.ModelType.TRANSFORMER,
                              preset=nncf.QuantizationPreset(args.preset), ignored_scope=ignored,
                              advanced_parameters=advanced)
    if args.softmax_v_int8:
        quantize_softmax_v(quantized, model, feeds)
    seconds = time.perf_counter() - t0
    info = {"tool": f"nncf {nncf.__version__} post-training quantization, ONNX backend, transformer model type, "
                    f"preset {args.preset}, scope {args.scope}, smooth quant {'off' if args.no_smooth_quant else 'on'}, "
                    f"attention {args.attention}" + (", softmax @ v int8 (probe)" if args.softmax_v_int8 else ""),
            "calibration_pairs": len(feeds),
            "calibration": f"{args.calibration or 'none'} + {args.synthetic} synthetic (seeds 5000+)"}
    new_meta = build_metadata(config=contract.config, zeta=contract.zeta, input_height=contract.input_height,
                              input_width=contract.input_width, weights=contract.weights,
                              package_version=contract.package_version, precision="int8",
                              export_date=contract.export_date, source_sha256=contract.source_sha256,
                              quantization_deviation={"mode": "static: NNCF QDQ (OpenVINO int8)", **info},
                              sources=contract.sources)
    data = finalize(quantized, new_meta, doc=f"int8 (NNCF) of {Path(args.model).name}")
    write_bytes_atomic(Path(args.output), data)
    print(json.dumps({"output": args.output, "size_mb": len(data) / 1e6, "quantize_s": seconds, **info,
                      "ops": quantized_ops(quantized)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
