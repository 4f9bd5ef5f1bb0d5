"""Kernel ceiling: how fast the network's FLOP-carrying ops run on this machine, each op alone.

    python -m benchmarks.profiling.ceiling MODEL.onnx [--threads 2] [--runs 5] [--rounds 3] [--torch] [--json out.json]

Every MatMul / Gemm / Conv / com.microsoft.MultiHeadAttention node of an fp32 export is copied
into a one-node model with the same attributes and input shapes (random data; initializers keep
their role as constants) and timed alone on onnxruntime and, when the ``[openvino]`` extra is
installed, on OpenVINO's CPU plugin in f32. Each op is charged the best run of the faster
runtime. Nodes with the same signature are timed once per round; with ``--rounds R`` every kernel
is timed in each of R rounds over all kernels and charged its best round, so a slow stretch of a
shared VM (on the Zen 4 VM the same MatMul's best of 5 moved 42-50 ms between rounds a few seconds
apart) does not stand in the bound.

The sum over the nodes, grouped by stage as ``benchmarks/profiling/stages.py`` groups them, bounds the
whole network's fp32 latency from below for these runtimes' kernels. The bound leaves out every
norm, elementwise op, copy and transpose, and it charges each kernel its best warm-cache run.
A 2048^3 MatMul gives the machine's best dense fp32 rate for comparison. With ``--torch`` every
kernel is also timed as the ATen op torch runs for it (``torch_node``: the kernels torch.compile
calls for GEMMs, convolutions and attention), summed apart: how far any exact fp32 runtime can be
ahead of torch.compile on kernels alone. FLOPs are counted as
``stages.node_flops`` counts them (multiply-adds x 2).
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from benchmarks.profiling.stages import GROUPS, graph_shapes, graph_stages, node_flops

log = logging.getLogger("ceiling")
RESULTS = Path(__file__).resolve().parents[1] / "results"


def one_node_model(node: onnx.NodeProto, shapes: dict[str, list[int]], constants: set[str],
                   opsets) -> onnx.ModelProto:
    """``node`` alone: constant inputs become random initializers, the others graph inputs, all fp32."""
    rng = np.random.default_rng(0)
    inputs, inits = [], []
    for name in node.input:
        if not name:  # an omitted optional input stays omitted
            continue
        if name in constants:
            inits.append(numpy_helper.from_array(rng.standard_normal(shapes[name]).astype(np.float32) * 0.05, name))
        else:
            inputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, shapes[name]))
    copy = helper.make_node(node.op_type, list(node.input), [node.output[0]] + [""] * (len(node.output) - 1),
                            domain=node.domain)
    copy.attribute.extend(node.attribute)
    out = node.output[0]
    graph = helper.make_graph([copy], "one_node", inputs, [], inits)
    model = helper.make_model(graph, opset_imports=list(opsets))
    shape = shapes.get(out)
    if shape is None:  # not in the caller's table: what onnx infers for the copy
        inferred = {vi.name: vi for vi in onnx.shape_inference.infer_shapes(model).graph.value_info}
        shape = [d.dim_value for d in inferred[out].type.tensor_type.shape.dim]
    model.graph.output.append(helper.make_tensor_value_info(out, TensorProto.FLOAT, shape))
    return model


def signature(node: onnx.NodeProto, shapes: dict[str, list[int]], constants: set[str]) -> str:
    """Op type, attributes and (shape, constant?) of every input: nodes that run the same kernel."""
    ins = [(tuple(shapes[i]), i in constants) if i else None for i in node.input]
    attrs = sorted((a.name, str(helper.get_attribute_value(a))) for a in node.attribute)
    return json.dumps([node.domain, node.op_type, ins, attrs])


def _best(fn, runs: int) -> float:
    fn()  # warm-up: first-run allocations and weight packing
    best = float("inf")
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def time_onnxruntime(model: onnx.ModelProto, threads: int, runs: int) -> float:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    feeds = random_feeds(model)
    return _best(lambda: sess.run(None, feeds), runs)


def time_openvino(model: onnx.ModelProto, threads: int, runs: int) -> float:
    import openvino as ov

    from dtd_runtime.backends.openvino import compile_config

    core = ov.Core()
    compiled = core.compile_model(core.read_model(model.SerializeToString(), b""), "CPU",
                                  compile_config("f32", threads))
    request = compiled.create_infer_request()
    feeds = {i.get_any_name(): np.random.default_rng(k).standard_normal(list(i.get_shape())).astype(np.float32)
             for k, i in enumerate(compiled.inputs)}
    # shared buffers: no copy of the inputs in or of the output out, as inside a whole-graph run
    return _best(lambda: request.infer(feeds, share_inputs=True, share_outputs=True), runs)


def random_feeds(model: onnx.ModelProto) -> dict[str, np.ndarray]:
    """Standard-normal fp32 data for each graph input of a one-node model (the k-th from seed k)."""
    return {i.name: np.random.default_rng(k).standard_normal([d.dim_value for d in i.type.tensor_type.shape.dim])
            .astype(np.float32) for k, i in enumerate(model.graph.input)}


def torch_node(model: onnx.ModelProto, feeds: dict[str, np.ndarray]):
    """() -> output: the one node of ``model`` on ``feeds`` as the ATen kernel torch runs for it (what
    torch.compile calls too: a MatMul by a constant as nn.Linear runs it, with the weight stored
    [out, in]; mm / bmm for the other MatMuls, addmm for Gemm, convolution, flash attention for
    MultiHeadAttention, with its head split and merge)."""
    import torch
    import torch.nn.functional as F

    node = model.graph.node[0]
    vals = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in model.graph.initializer}
    consts = set(vals)
    vals.update({name: torch.from_numpy(a) for name, a in feeds.items()})
    x = [vals[n] if n else None for n in node.input]
    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    if node.op_type == "MatMul" and node.input[1] in consts and x[1].dim() == 2:  # a Linear: weight [N, K] as stored
        weight = x[1].T.contiguous()
        return lambda: F.linear(x[0], weight)
    if node.op_type == "MatMul":
        return lambda: torch.matmul(x[0], x[1])
    if node.op_type == "Gemm":
        a = x[0].T if attrs.get("transA") else x[0]
        b = x[1].T if attrs.get("transB") else x[1]
        c = x[2] if len(x) > 2 and x[2] is not None else torch.zeros(())
        return lambda: torch.addmm(c, a, b, beta=attrs.get("beta", 1.0), alpha=attrs.get("alpha", 1.0))
    if node.op_type == "Conv" and x[0].dim() == 4:
        pads = list(attrs.get("pads", [0, 0, 0, 0]))
        if pads[:2] != pads[2:] or attrs.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
            raise ValueError(f"Conv pads {pads}: only symmetric explicit padding is timed in torch")
        return lambda: F.conv2d(x[0], x[1], x[2] if len(x) > 2 else None, stride=attrs.get("strides", [1, 1]),
                                padding=pads[:2], dilation=attrs.get("dilations", [1, 1]), groups=attrs.get("group", 1))
    if node.op_type == "MultiHeadAttention" and all(t.dim() == 3 for t in x[:3]):
        h = attrs["num_heads"]
        b, n, c = x[0].shape
        q, k, v = (t.view(b, t.shape[1], h, c // h).transpose(1, 2) for t in x[:3])  # [B, h, N, C/h] views
        scale = attrs.get("scale") or None
        return lambda: F.scaled_dot_product_attention(q, k, v, scale=scale).transpose(1, 2).reshape(b, n, c)
    raise ValueError(f"{node.op_type} with inputs {[tuple(t.shape) for t in x if t is not None]}: no torch kernel here")


def time_torch(model: onnx.ModelProto, threads: int, runs: int) -> float:
    """Best time of the node's torch kernel (eager, fp32, no autograd) on ``threads`` threads."""
    import torch

    torch.set_num_threads(threads)
    fn = torch_node(model, random_feeds(model))
    with torch.no_grad():
        return _best(fn, runs)


def timers() -> dict:
    """The runtimes to time on: onnxruntime, and OpenVINO when the ``[openvino]`` extra is installed."""
    from dtd_runtime.backends.openvino import openvino_version

    found = {"onnxruntime": time_onnxruntime}
    if openvino_version():
        found["openvino"] = time_openvino
    return found


def graph_constants(model: onnx.ModelProto) -> set[str]:
    """Names of the tensors that are constant in ``model``: initializers and Constant-node outputs."""
    return {i.name for i in model.graph.initializer} | {
        o for n in model.graph.node if n.op_type == "Constant" for o in n.output}


def reference_gemm(n: int, threads: int, runs: int, backends) -> dict[str, float]:
    """GFLOP/s of an n x n x n fp32 MatMul against a constant, per runtime."""
    node = helper.make_node("MatMul", ["a", "w"], ["y"])
    model = one_node_model(node, {"a": [n, n], "w": [n, n]}, {"w"}, [helper.make_opsetid("", 17)])
    return {name: 2.0 * n ** 3 / fn(model, threads, runs) / 1e9 for name, fn in backends.items()}


def ceiling(path: str | Path, *, threads: int = 2, runs: int = 5, rounds: int = 1, torch: bool = False) -> dict:
    """Best isolated-kernel seconds per stage and in total for the FLOP-carrying nodes of ``path``:
    each kernel's best of ``runs`` runs, the best of ``rounds`` rounds over all kernels. With
    ``torch``, each kernel is also timed as torch's ATen op (``time_torch``), kept apart from the
    runtimes' best: ``torch_seconds`` per kernel and stage, ``torch_total_seconds``."""
    if rounds < 1 or runs < 1:
        raise ValueError(f"runs={runs}, rounds={rounds}: expected at least 1 each")
    model = onnx.load(str(path))
    shapes = graph_shapes(model)
    stage_of, _ = graph_stages(model)
    constants = graph_constants(model)
    backends = timers()
    groups: dict[str, list[onnx.NodeProto]] = collections.defaultdict(list)
    skipped = 0
    for node in model.graph.node:
        flops = node_flops(node, shapes)
        if flops <= 0.0:
            continue
        if any(i and i not in shapes for i in node.input):
            skipped += 1
            continue
        groups[signature(node, shapes, constants)].append(node)
    models = {sig: one_node_model(nodes[0], shapes, constants, model.opset_import) for sig, nodes in groups.items()}
    rounds_s: dict[str, dict[str, list[float]]] = {sig: collections.defaultdict(list) for sig in groups}
    for r in range(rounds):
        for k, (sig, nodes) in enumerate(groups.items()):
            times = {name: fn(models[sig], threads, runs) for name, fn in backends.items()}
            if torch:
                times["torch"] = time_torch(models[sig], threads, runs)
            for name, t in times.items():
                rounds_s[sig][name].append(t)
            log.info("round %d/%d [%d/%d] %s x%d: %s", r + 1, rounds, k + 1, len(groups), nodes[0].op_type,
                     len(nodes), ", ".join(f"{n} {t * 1e3:.1f} ms" for n, t in times.items()))
    kernels, per_stage = [], collections.defaultdict(lambda: {"gflop": 0.0, "seconds": 0.0, "torch_seconds": 0.0})
    for sig, nodes in groups.items():
        node = nodes[0]
        times = {name: min(ts) for name, ts in rounds_s[sig].items()}  # [backend] best round
        best = min(backends, key=times.get)  # the runtimes' best; torch is kept apart
        gflop = node_flops(node, shapes) / 1e9
        kernels.append({"op": node.op_type, "count": len(nodes), "inputs": json.loads(sig)[2], "gflop": gflop,
                        "seconds": times, "rounds": {n: ts for n, ts in rounds_s[sig].items()},
                        "best": best, "best_gflops_per_s": gflop / times[best]})
        for n in nodes:
            row = per_stage[stage_of.get(n.name, "other")]
            row["gflop"] += gflop
            row["seconds"] += times[best]
            row["torch_seconds"] += times.get("torch", 0.0)
    stages = []
    for group, members in GROUPS.items():
        g = sum(per_stage[m]["gflop"] for m in members if m in per_stage)
        s = sum(per_stage[m]["seconds"] for m in members if m in per_stage)
        if g:
            stages.append({"stage": group, "gflop": g, "seconds": s, "gflops_per_s": g / s})
            if torch:
                stages[-1]["torch_seconds"] = sum(per_stage[m]["torch_seconds"] for m in members if m in per_stage)
    total_g = sum(r["gflop"] for r in stages)
    total_s = sum(r["seconds"] for r in stages)
    result = {"model": str(path), "threads": threads, "runs": runs, "rounds": rounds, "backends": list(backends),
              "stages": stages, "total_gflop": total_g, "total_seconds": total_s,
              "total_gflops_per_s": total_g / total_s if total_s else 0.0, "kernels": kernels,
              "skipped_nodes": skipped}
    if torch:
        result["torch_total_seconds"] = sum(r["torch_seconds"] for r in stages)
    return result


def whole_graph(path: str | Path, threads: int) -> dict:
    """name -> () -> None: the whole file through the runtime's backends (onnxruntime; OpenVINO fp32 if installed)."""
    from dtd_runtime.backends.onnxruntime import OnnxBackend
    from dtd_runtime.backends.openvino import openvino_version

    from benchmarks.latency import reference_feeds

    nets = {"onnxruntime": OnnxBackend(path, threads=threads)}
    if openvino_version():
        from dtd_runtime.backends.openvino import OpenVinoBackend

        nets["openvino"] = OpenVinoBackend(path, threads=threads)
    w, h = nets["onnxruntime"].input_size
    feeds = reference_feeds(h, w)
    for net in nets.values():
        net.run_graph(feeds)  # warm
    return {name: (lambda n: lambda: n.run_graph(feeds))(net) for name, net in nets.items()}


def _time_whole(calls: dict, runs: int, into: dict) -> None:
    for _ in range(runs):
        for name, fn in calls.items():
            t0 = time.perf_counter()
            fn()
            into.setdefault(name, []).append(time.perf_counter() - t0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", help="fp32 ONNX export")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--rounds", type=int, default=3,
                   help="rounds over all kernels; each kernel is charged its best round (1: one pass)")
    p.add_argument("--gemm", type=int, default=2048, help="size n of the n^3 reference MatMul (0: skip)")
    p.add_argument("--torch", action="store_true",
                   help="also time each kernel as torch's ATen op (torch.compile calls the same), reported apart")
    p.add_argument("--json", help="output path (default benchmarks/results/ceiling_<machine>_fp32_<date>.json)")
    p.add_argument("--whole", type=int, default=3,
                   help="whole-graph runs per runtime before and again after the kernels (0: none); the "
                        "whole-graph p50 over both halves is reported against the ceiling of the same run")
    args = p.parse_args(argv)
    if args.runs < 1 or args.rounds < 1:
        p.error(f"--runs {args.runs} --rounds {args.rounds}: each must be at least 1")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from dtd_runtime.bench.latency import machine_info, machine_slug

    whole: dict[str, list[float]] = {}
    calls = whole_graph(args.model, args.threads) if args.whole else {}
    _time_whole(calls, args.whole, whole)
    result = ceiling(args.model, threads=args.threads, runs=args.runs, rounds=args.rounds, torch=args.torch)
    _time_whole(calls, args.whole, whole)
    if whole:
        total = result["total_seconds"]
        result["whole_graph"] = {name: {"times": t, "p50": float(np.median(t)),
                                        "ratio_to_ceiling": float(np.median(t)) / total if total else None}
                                 for name, t in whole.items()}
    if args.gemm:
        result["reference_gemm"] = {"n": args.gemm,
                                    "gflops_per_s": reference_gemm(args.gemm, args.threads, args.runs, timers())}
    result["machine"] = machine_info()
    result["command"] = "python -m benchmarks.profiling.ceiling " + " ".join(sys.argv[1:] if argv is None else argv)
    torch_col = " torch ms" if args.torch else ""
    print(f"{'stage':36s} {'GFLOP':>8s} {'best ms':>9s} {'GFLOP/s':>8s}{torch_col}")
    for r in result["stages"]:
        print(f"{r['stage']:36s} {r['gflop']:8.2f} {r['seconds'] * 1e3:9.1f} {r['gflops_per_s']:8.1f}"
              + (f" {r['torch_seconds'] * 1e3:8.1f}" if args.torch else ""))
    print(f"{'total (lower bound)':36s} {result['total_gflop']:8.2f} {result['total_seconds'] * 1e3:9.1f} "
          f"{result['total_gflops_per_s']:8.1f}" + (f" {result['torch_total_seconds'] * 1e3:8.1f}" if args.torch else ""))
    if args.torch:
        print(f"runtimes' kernel ceiling / torch's on the same kernels: "
              f"{result['total_seconds'] / result['torch_total_seconds']:.3f}")
    if "reference_gemm" in result:
        print(f"reference {args.gemm}^3 MatMul GFLOP/s: " + ", ".join(
            f"{k} {v:.0f}" for k, v in result["reference_gemm"]["gflops_per_s"].items()))
    for name, w in result.get("whole_graph", {}).items():
        if w["ratio_to_ceiling"] is None:
            continue
        print(f"whole graph on {name}: p50 {w['p50']:.3f} s = {w['ratio_to_ceiling']:.3f}x the kernel ceiling "
              f"({result['total_seconds']:.3f} s) of this run")
    out = Path(args.json) if args.json else RESULTS / f"ceiling_{machine_slug()}_fp32_{date.today()}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    log.info("wrote %s", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
