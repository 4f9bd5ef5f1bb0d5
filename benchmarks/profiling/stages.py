"""Per-stage time (onnxruntime profiler) and FLOPs (from the exported graph) of a DTD ONNX model.

    python -m benchmarks.profiling.stages MODEL.onnx [--threads 2] [--runs 3] [--json out.json]
    python -m benchmarks.profiling.stages MODEL.onnx --backend openvino [--precision bf16]   # OpenVINO's PERF_COUNT

Stages come from the module name scopes the torch exporter writes on every node:
encoder blocks 1-6 / 7-12, projection, mask, transformer (both scales), global and
local matching, propagation, refinement (upsample + warp), convex upsampling. Nodes that onnxruntime
(or OpenVINO) creates while optimising take the stage of the original node they are named after,
else of the node that ran before them. FLOPs count MatMul/Gemm/Conv multiply-adds as 2 FLOPs from the shapes
after onnx shape inference; elementwise work is not counted.
"""

from __future__ import annotations

import argparse
import ast
import collections
import json
import re
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import shape_inference

#: module name scope (as the exporter records it) -> stage
SCOPES = {"projector": "projection", "distance_mask": "mask", "transformer": "transformer",
          "global_matching": "global matching", "feature_flow_attn": "propagation",
          "refinement": "refinement (upsample, warp)", "local_matching": "local matching",
          "upsampler": "convex upsampling"}
#: the reported rows: encoder halves, then the head's stages in forward order
GROUPS = {
    "encoder blocks 1-6": ["encoder patch + pos", "encoder blocks 1-6"],
    "encoder blocks 7-12": ["encoder blocks 7-12"],
    "head: projection + mask": ["projection", "mask"],
    "head: transformer (1/8 + 1/4)": ["transformer"],
    "head: matching + propagation": ["global matching", "local matching", "propagation"],
    "head: refinement (upsample, warp)": ["refinement (upsample, warp)"],
    "head: convex upsampling": ["convex upsampling"],
    "other": ["other"],
}
def _meta(node) -> dict[str, str]:
    return {p.key: p.value for p in node.metadata_props}


def node_stage(node, split_block: int = 6) -> str:
    meta = _meta(node)
    scopes = meta.get("pkg.torch.onnx.name_scopes", "")
    try:
        scopes = ast.literal_eval(scopes) if scopes else []
    except (ValueError, SyntaxError):
        scopes = []
    for s in scopes:
        m = re.search(r"encoder\.blocks\.(\d+)$", s)
        if m:
            return "encoder blocks 1-6" if int(m.group(1)) < split_block else "encoder blocks 7-12"
    leaves = [s.rsplit(".", 1)[-1] for s in scopes]
    if "encoder" in leaves:
        return "encoder patch + pos"
    for leaf in reversed(leaves):
        if leaf in SCOPES:
            return SCOPES[leaf]
    return "other"


def _shape(vi) -> list[int] | None:
    dims = vi.type.tensor_type.shape.dim
    if not dims or any(not d.HasField("dim_value") for d in dims):
        return None
    return [d.dim_value for d in dims]


def node_flops(node, shapes: dict[str, list[int]]) -> float:
    """Multiply-add FLOPs of a MatMul / Gemm / Conv / MultiHeadAttention node from its inferred shapes (else 0)."""
    if node.op_type in ("MatMul", "Gemm", "FusedMatMul", "MatMulInteger"):
        a, out = shapes.get(node.input[0]), shapes.get(node.output[0])
        if a is None or out is None:
            return 0.0
        k = a[-1] if not (node.op_type == "Gemm" and any(at.name == "transA" and at.i for at in node.attribute)) else a[-2]
        return 2.0 * float(np.prod(out)) * k
    if node.op_type == "MultiHeadAttention":  # q k^T and attention . v: 2 * 2 * B * S * S_kv * C
        q, k = shapes.get(node.input[0]), shapes.get(node.input[1])
        if q is None or k is None or len(q) != 3:
            return 0.0
        return 4.0 * q[0] * q[1] * k[1] * q[2]
    if node.op_type in ("Conv", "ConvInteger"):
        w, out = shapes.get(node.input[1]), shapes.get(node.output[0])
        if w is None or out is None:
            return 0.0
        return 2.0 * float(np.prod(out)) * float(np.prod(w[1:]))
    return 0.0


def graph_shapes(model: onnx.ModelProto) -> dict[str, list[int]]:
    """Static shape of every tensor onnx shape inference resolves (initializers included)."""
    inferred = shape_inference.infer_shapes(model)
    shapes = {vi.name: s for vi in list(inferred.graph.value_info) + list(inferred.graph.input)
              + list(inferred.graph.output) if (s := _shape(vi)) is not None}
    for init in model.graph.initializer:
        shapes[init.name] = list(init.dims)
    return shapes


def split_block(model: onnx.ModelProto) -> int:
    """The encoder block after which tokens are subsampled, from the dtd.config metadata (default 6)."""
    cfg = {p.key: p.value for p in model.metadata_props}.get("dtd.config")
    return int(json.loads(cfg).get("split_block", 6)) if cfg else 6


def graph_stages(model: onnx.ModelProto) -> tuple[dict[str, str], dict[str, float]]:
    """Stage of every node name, and FLOPs per stage."""
    shapes = graph_shapes(model)
    stage_of, flops = {}, collections.Counter()
    split = split_block(model)
    producer_stage: dict[str, str] = {}
    for node in model.graph.node:
        st = node_stage(node, split)
        if st == "other" and not _meta(node):  # a node added by a rewrite: the stage of its input
            st = next((producer_stage[i] for i in node.input if i in producer_stage), "other")
        stage_of[node.name] = st
        for o in node.output:
            producer_stage[o] = st
        flops[st] += node_flops(node, shapes)
    return stage_of, dict(flops)


def profile(path: str, *, threads: int = 2, runs: int = 3, warmup: int = 1) -> dict[str, float]:
    """Mean seconds per stage over ``runs`` profiled runs (after warm-up)."""
    model = onnx.load(path)
    stage_of, _ = graph_stages(model)
    with tempfile.TemporaryDirectory() as tmp:
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.enable_profiling = True
        so.profile_file_prefix = str(Path(tmp) / "prof")
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        feeds = {i.name: np.random.default_rng(k).random([d if isinstance(d, int) else 1 for d in i.shape],
                                                          dtype=np.float32)
                 for k, i in enumerate(sess.get_inputs())}
        for _ in range(warmup + runs):
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_run = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    totals: collections.Counter = collections.Counter()
    last = "other"
    n_nodes = len(per_run) // (warmup + runs)
    for e in per_run[n_nodes * warmup:]:
        name = e["name"][: -len("_kernel_time")]
        base = name.split("/")[0]
        st = stage_of.get(name) or stage_of.get(base) or last
        last = st
        totals[st] += e["dur"] * 1e-6
    return {k: v / runs for k, v in totals.items()}


def profile_openvino(path: str, *, threads: int = 2, runs: int = 3, warmup: int = 1,
                     precision: str = "fp32") -> dict[str, float]:
    """Mean seconds per stage from OpenVINO's per-node counters (``PERF_COUNT``), in execution order."""
    import openvino as ov

    from dtd_runtime.backends.openvino import PRECISION_HINTS, compile_config

    stage_of, _ = graph_stages(onnx.load(path))
    compiled = ov.Core().compile_model(path, "CPU", compile_config(PRECISION_HINTS[precision][0], threads, PERF_COUNT=True))
    request = compiled.create_infer_request()
    feeds = {i.get_any_name(): np.random.default_rng(k).random(list(i.get_shape()), dtype=np.float32)
             for k, i in enumerate(compiled.inputs)}
    for _ in range(warmup):
        request.infer(feeds)
    totals: collections.Counter = collections.Counter()
    for _ in range(runs):
        request.infer(feeds)
        last = "other"
        for info in request.profiling_info:
            st = stage_of.get(info.node_name) or last
            last = st
            totals[st] += info.real_time.total_seconds()
    return {k: v / runs for k, v in totals.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--json")
    p.add_argument("--backend", choices=("onnxruntime", "openvino"), default="onnxruntime")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32", help="OpenVINO inference precision")
    p.add_argument("--peak-gflops", type=float, default=333.0, help="fp32 peak of the machine, GFLOP/s")
    args = p.parse_args(argv)
    _, flops = graph_stages(onnx.load(args.model))
    if args.backend == "openvino":
        times = profile_openvino(args.model, threads=args.threads, runs=args.runs, precision=args.precision)
    else:
        times = profile(args.model, threads=args.threads, runs=args.runs)
    rows = []
    total_t = sum(times.values())
    for group, members in GROUPS.items():
        t = sum(times.get(m, 0.0) for m in members)
        f = sum(flops.get(m, 0.0) for m in members)
        rows.append({"stage": group, "seconds": t, "share": t / total_t if total_t else 0.0, "gflop": f / 1e9,
                     "gflops_per_s": (f / 1e9 / t) if t else 0.0, "detail": {m: times.get(m, 0.0) for m in members}})
    print(f"{'stage':36s} {'ms':>9s} {'share':>7s} {'GFLOP':>8s} {'GFLOP/s':>8s} {'of peak':>8s}")
    for r in rows:
        print(f"{r['stage']:36s} {r['seconds'] * 1e3:9.1f} {r['share']:7.1%} {r['gflop']:8.2f} "
              f"{r['gflops_per_s']:8.1f} {r['gflops_per_s'] / args.peak_gflops:8.1%}")
    tf = sum(flops.values()) / 1e9
    print(f"{'total (kernel time)':36s} {total_t * 1e3:9.1f} {'':7s} {tf:8.2f} {tf / total_t if total_t else 0:8.1f}")
    if args.json:
        from dtd_runtime.bench.latency import machine_info

        Path(args.json).write_text(json.dumps({"model": args.model, "backend": args.backend,
                                               "precision": args.precision, "threads": args.threads, "runs": args.runs,
                                               "stages": rows, "peak_gflops": args.peak_gflops,
                                               "machine": machine_info(), "command": "python -m benchmarks.profiling.stages " +
                                               " ".join(sys.argv[1:] if argv is None else argv)}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
