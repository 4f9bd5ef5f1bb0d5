"""Static int8 of an fp32 export by NNCF post-training quantization (ONNX backend), for OpenVINO.

    python -m benchmarks.nncf_int8 dtd.onnx -o dtd.nncf_int8.onnx [--calibration DIR] [--synthetic 4]

NNCF inserts QuantizeLinear/DequantizeLinear pairs (8-bit, per-channel weights, transformer
model type: MatMuls; softmax, norms and GELU stay fp32). ``--scope encoder`` (default) keeps
every node outside the ViT (the exporter's ``net.encoder`` name scope) fp32, as the dtd-export
int8 does: quantizing the head as well (``--scope all``) gave a disparity 120 px off fp32 on
the recorded pair (OpenVINO, reference fixture weights, 2026-12-17). Calibrated
calibrated on the pair folders of ``--calibration`` (``left.*``/``right.*``, resized to the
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


def quantized_ops(model) -> dict[str, int]:
    """What a QDQ graph (an ``onnx.ModelProto``) quantizes: MatMul nodes, those with an input from a
    DequantizeLinear, fused attention nodes (com.microsoft MultiHeadAttention), those with one."""
    made_by = {out: node.op_type for node in model.graph.node for out in node.output}

    def count(op: str) -> tuple[int, int]:
        nodes = [n for n in model.graph.node if n.op_type == op]
        return len(nodes), sum(any(made_by.get(i) == "DequantizeLinear" for i in n.input) for n in nodes)

    (mm, qmm), (mha, qmha) = count("MatMul"), count("MultiHeadAttention")
    return {"matmul": mm, "matmul_quantized": qmm, "attention": mha, "attention_quantized": qmha}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", help="fp32 export (dtd-export)")
    p.add_argument("-o", "--output")
    p.add_argument("--inspect", action="store_true", help="print quantized_ops of MODEL (a QDQ file) and stop")
    p.add_argument("--calibration", help="folder of pair folders (left.*, right.*), not in the evaluation set")
    p.add_argument("--synthetic", type=int, default=4, help="synthetic calibration pairs (seeds 5000+)")
    p.add_argument("--scope", default="encoder", choices=["encoder", "all"],
                   help="encoder: quantize the ViT only (the head stays fp32); all: every node NNCF picks")
    p.add_argument("--no-smooth-quant", action="store_true", help="switch NNCF's SmoothQuant off")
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
    head = [n.name for n in model.graph.node if "'net.encoder'" not in next(
        (p.value for p in n.metadata_props if p.key == "pkg.torch.onnx.name_scopes"), "")]
    if args.scope == "encoder" and len(head) == len(model.graph.node):
        raise SystemExit(f"{args.model}: no node in the net.encoder name scope (not a dtd-export model?)")
    ignored = nncf.IgnoredScope(names=head) if args.scope == "encoder" else None
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters, AdvancedSmoothQuantParameters

    advanced = AdvancedQuantizationParameters(
        smooth_quant_alphas=AdvancedSmoothQuantParameters(matmul=-1)) if args.no_smooth_quant else None
    quantized = nncf.quantize(model, nncf.Dataset(feeds), subset_size=len(feeds),
                              model_type=nncf.ModelType.TRANSFORMER,
                              preset=nncf.QuantizationPreset(args.preset), ignored_scope=ignored,
                              advanced_parameters=advanced)
    seconds = time.perf_counter() - t0
    info = {"tool": f"nncf {nncf.__version__} post-training quantization, ONNX backend, transformer model type, "
                    f"preset {args.preset}, scope {args.scope}, smooth quant {'off' if args.no_smooth_quant else 'on'}", "calibration_pairs": len(feeds),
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
