"""Static int8 by NNCF (:mod:`export.nncf_quantize`), with the recipe's probes and an inspector.

    python -m benchmarks.nncf_int8 dtd.onnx -o dtd.nncf_int8.onnx [--calibration DIR] [--synthetic 4]
    python -m benchmarks.nncf_int8 dtd.nncf_int8.onnx --inspect

The file users make is ``dtd-export --quantize nncf-int8`` (:func:`export.nncf_quantize.quantize_nncf`,
the fast contract's recipe). This script writes the same file with the recipe's defaults, and
the measured variants of it as flags: ``--attention mha`` (the fused attention as exported: NNCF
leaves its products float; with the bf16 hint the matmul-form file took 0.91x the time of the
mha-form one on the Zen 4 VM, 2026-12-21: benchmarks/README.md, "Attention forms"),
``--scope encoder+transformer|all`` (the head quantized too: fails the contract on the stand-in),
``--no-smooth-quant``, ``--preset mixed``, and ``--softmax-v-int8`` (a probe,
:func:`quantize_softmax_v`: the softmax @ v product too, which fails the contract by far). A file
of another recipe carries another ``tool`` line, so ``precision="fast"`` does not take it.
``--inspect`` prints :func:`export.quantize.quantized_ops` of a QDQ file.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from export.nncf_quantize import PRESETS, SCOPES, SYNTHETIC_SEED, calibration_feeds, quantize_model, write_int8
from export.quantize import quantized_ops

log = logging.getLogger("nncf_int8")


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
    p.add_argument("--synthetic", type=int, default=4, help=f"synthetic calibration pairs (seeds {SYNTHETIC_SEED}+)")
    p.add_argument("--scope", default="encoder", choices=sorted(SCOPES),
                   help="encoder: quantize the ViT only (the head stays fp32); encoder+transformer: the ViT and "
                        "the head's self/cross transformer; all: every node NNCF picks")
    p.add_argument("--no-smooth-quant", action="store_true", help="switch NNCF's SmoothQuant off")
    p.add_argument("--softmax-v-int8", action="store_true",
                   help="probe: quantize each attention's softmax @ v as well (quantize_softmax_v; fails the contract)")
    p.add_argument("--attention", default="matmul", choices=["mha", "matmul"],
                   help="form of the ViT attention to quantize: matmul (default: rewritten to MatMul-Softmax-MatMul "
                        "by export.attention_forms.rewrite, so NNCF quantizes q.k^T too) or mha (the fused "
                        "MultiHeadAttention as exported: its products stay float)")
    p.add_argument("--preset", default="performance", choices=PRESETS,
                   help="symmetric (performance) or asymmetric activations (mixed)")
    args = p.parse_args(argv)
    import onnx

    if args.inspect:
        print(json.dumps({"model": args.model, **quantized_ops(onnx.load(args.model, load_external_data=False))}))
        return 0
    if not args.output:
        p.error("-o/--output is required (unless --inspect)")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from dtd_runtime.model.contract import parse_contract
    from export.onnx_export import read_metadata

    contract = parse_contract(read_metadata(args.model), source=args.model)
    feeds = calibration_feeds(args.calibration, args.synthetic, contract.input_height, contract.input_width)
    t0 = time.perf_counter()
    quantized, model, tool = quantize_model(onnx.load(args.model), feeds, scope=args.scope, attention=args.attention,
                                            smooth_quant=not args.no_smooth_quant, preset=args.preset)
    if args.softmax_v_int8:
        quantize_softmax_v(quantized, model, feeds)
        tool += ", softmax @ v int8 (probe)"
    seconds = time.perf_counter() - t0
    info = {"tool": tool, "calibration_pairs": len(feeds),
            "calibration": f"{args.calibration or 'none'} + {args.synthetic} synthetic (seeds {SYNTHETIC_SEED}+)"}
    path, size = write_int8(quantized, contract, args.output, info, Path(args.model).name)
    print(json.dumps({"output": str(path), "size_mb": size / 1e6, "quantize_s": seconds, **info,
                      "ops": quantized_ops(quantized)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
