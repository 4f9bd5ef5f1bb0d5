"""What torch.compile's inductor fuses that onnxruntime (and OpenVINO) do not: time per op type, side by side.

    python -m benchmarks.profiling.fusion [--dino D.pth] [--checkpoint C.pt] [--size 192 320] [--onnx MODEL.onnx]
                                        [--threads 2] [--runs 3] [--openvino] [--json out.json]

The same network (``export.load_model(dino, checkpoint)``, the weights of benchmarks/latency.py's
torch rows) runs on the same random pair at ``--size``:

* onnxruntime on an ONNX file of it: ``--onnx`` (baked at ``--size``), else exported here at
  ``--size`` with the default fusions (the runtime's onnx-fp32 file). Its profiler
  (``SessionOptions.enable_profiling``) gives kernel time per node of the graph onnxruntime ran,
  after its own fusions, summed per op type.
* with ``--openvino``, OpenVINO's CPU plugin on the same file in f32: ``PERF_COUNT`` per node type.
* torch.compile (inductor, default mode, fp32: latency.py's torch-compile row) under
  ``torch.profiler``: self CPU time per op, each generated C++ kernel under its own name
  (``torch._inductor.config.cpp.enable_kernel_profile``). A generated kernel's name lists the ATen
  ops it fused (``cpp_fused_<ops, sorted, joined by _>_<n>``, inductor's default
  ``cpp.descriptive_names``; ``kernel_ops`` splits it); inductor's output code
  (``torch._inductor.utils.run_and_get_code``) lists the kernels it defined and its calls to library
  kernels (GEMMs, convolutions, attention).

Each generated kernel is put in one pattern (``kernel_pattern``): layer norm with the residual add,
layer norm alone, GELU with its bias add, softmax, the qkv split (q, k, v selected, permuted and
made contiguous for attention), a layout copy (only view / permute / clone / cat ...: a transpose
materialised), layout folded into compute (a kernel that reads or writes through a permute / slice
instead of copying), other elementwise. The last table lines up both runtimes by category (``ORT_CATEGORY``, ``torch_category``).
Times are means per run over ``--runs`` profiled runs after one warm-up; the compile (first call,
with whatever inductor cache there is) is timed apart and never profiled. torch.profiler adds its
own cost per op, and a shared machine moves every figure: read the shares, not the milliseconds,
and take the latency from benchmarks/latency.py.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import logging
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("fusion")

#: ATen ops that only move or reinterpret data
LAYOUT_ATEN = {"view", "reshape", "_unsafe_view", "permute", "transpose", "t", "clone", "expand", "select", "slice",
               "split", "split_with_sizes", "unbind", "squeeze", "unsqueeze", "cat", "constant_pad_nd", "as_strided",
               "alias", "contiguous", "flatten", "unflatten", "copy", "_to_copy", "index", "gather", "pixel_shuffle",
               "stack"}
#: onnxruntime / OpenVINO op type -> category of the side-by-side table (other op types: "elementwise / other")
ORT_CATEGORY = {
    **dict.fromkeys(["MatMul", "Gemm", "FusedMatMul", "MatMulInteger", "DynamicQuantizeMatMul", "FullyConnected",
                     "MatMulNBits"], "GEMM (linear, matmul)"),
    **dict.fromkeys(["MultiHeadAttention", "Attention", "ScaledDotProductAttention", "SDPA"], "attention (fused)"),
    **dict.fromkeys(["Conv", "FusedConv", "Convolution", "GroupConvolution", "ConvTranspose"], "convolution"),
    **dict.fromkeys(["LayerNormalization", "SkipLayerNormalization", "SimplifiedLayerNormalization",
                     "SkipSimplifiedLayerNormalization", "MVN"], "layer norm"),
    **dict.fromkeys(["Softmax", "SoftMax"], "softmax"),
    **dict.fromkeys(["Gelu", "BiasGelu", "FastGelu", "QuickGelu"], "GELU"),
    **dict.fromkeys(["Transpose", "Reshape", "Split", "Slice", "Concat", "Gather", "GatherElements", "Squeeze",
                     "Unsqueeze", "Expand", "Identity", "Flatten", "Tile", "Pad", "DepthToSpace", "SpaceToDepth",
                     "StridedSlice", "VariadicSplit", "Reorder", "Convert"], "layout (transpose, reshape, split ...)"),
}
#: kernel_pattern -> category of the side-by-side table
PATTERN_CATEGORY = {"layer norm + residual add": "layer norm", "layer norm": "layer norm", "GELU + bias add": "GELU",
                    "GELU": "GELU", "softmax": "softmax", "qkv split": "layout (transpose, reshape, split ...)",
                    "layout copy": "layout (transpose, reshape, split ...)",
                    "layout folded into compute": "elementwise / other", "other elementwise": "elementwise / other"}
ATTENTION_OPS = {"_scaled_dot_product_flash_attention_for_cpu", "scaled_dot_product_attention",
                 "_scaled_dot_product_attention_math", "_scaled_dot_product_flash_attention"}
GEMM_OPS = ("mm", "addmm", "bmm", "baddbmm", "linear", "matmul", "_linear_pointwise", "mkl_linear", "_mkl_linear")
CONV_OPS = ("convolution", "_convolution", "mkldnn_convolution", "conv2d", "_convolution_pointwise")


def kernel_pattern(aten: set[str]) -> str:
    """The fusion pattern of one generated kernel from the ATen ops it fused (names without ``aten.``)."""
    layout = aten & LAYOUT_ATEN
    compute = aten - LAYOUT_ATEN
    if "native_layer_norm" in compute or "layer_norm" in compute:
        return "layer norm + residual add" if "add" in compute else "layer norm"
    if "gelu" in compute:
        return "GELU + bias add" if "add" in compute else "GELU"
    if compute & {"_softmax", "softmax", "_safe_softmax"}:
        return "softmax"
    if layout & {"select", "split", "split_with_sizes", "unbind"} and layout & {"permute", "transpose"} and \
            not compute - ATTENTION_OPS - {"mul", "div"}:  # named after the attention that reads them
        return "qkv split"
    if not compute:
        return "layout copy"
    return "layout folded into compute" if layout else "other elementwise"


KERNEL_NAME_RE = re.compile(r"(?:graph_\d+_)?(cpp_fused_(\w*?)_\d+)")  # profiler events add graph_<n>_
KERNEL_DEF_RE = re.compile(r"^(cpp_fused_\w+) = async_compile\.cpp", re.M)
CALL_RE = re.compile(r"\b(extern_kernels\.\w+|torch\.ops\.\w+\.\w+)(?:\.\w+)?\(")


def kernel_name(name: str) -> str | None:
    """``cpp_fused_..._<n>`` of a generated kernel's name or profiler event (``graph_<g>_cpp_fused_...``), else None."""
    m = KERNEL_NAME_RE.fullmatch(name)
    return m.group(1) if m else None


def kernel_ops(name: str, vocabulary: set[str]) -> list[str]:
    """The ATen ops a generated kernel fused, from its name: its ops' names sorted and joined by ``_``
    (which names also contain), split here into names of ``vocabulary`` in that order; a name that
    does not split stays whole."""
    m = KERNEL_NAME_RE.fullmatch(name)
    body = m.group(2) if m else name

    @functools.cache
    def split(i: int, prev: str) -> tuple[str, ...] | None:
        if i >= len(body):
            return ()
        for j in range(len(body), i, -1):  # longest name first
            word = body[i:j]
            if word in vocabulary and word >= prev and (j == len(body) or body[j] == "_"):
                rest = split(j + 1, word)
                if rest is not None:
                    return (word, *rest)
        return None

    return list(split(0, "") or [body])


def aten_vocabulary() -> set[str]:
    """Every ATen op name the dispatcher knows, without namespace and overload (``native_layer_norm``)."""
    import torch

    return {n.split("::", 1)[1].split(".", 1)[0] for n in torch._C._dispatch_get_all_op_names() if n.startswith("aten::")}


def parse_output_code(codes: list[str]) -> tuple[list[str], collections.Counter]:
    """Inductor's output code -> (the kernels it generated, its library calls by callee)."""
    kernels: list[str] = []
    calls: collections.Counter = collections.Counter()
    for code in codes:
        kernels += KERNEL_DEF_RE.findall(code)
        calls.update(CALL_RE.findall(code[code.find("def call("):] if "def call(" in code else ""))
    return kernels, calls


def _rows(pairs, runs: int) -> dict[str, dict[str, float]]:
    """(name, seconds) per call over ``runs`` runs -> {name: {"ms", "calls"}} per run."""
    ms, calls = collections.Counter(), collections.Counter()
    for name, s in pairs:
        ms[name] += s * 1e3 / runs
        calls[name] += 1 / runs
    return {k: {"ms": ms[k], "calls": calls[k]} for k in ms}


def profile_onnxruntime(path: str, feeds: dict[str, np.ndarray], threads: int, runs: int) -> dict[str, dict]:
    """{op type: {"ms", "calls"}} per run from onnxruntime's profiler (the graph after its optimisations)."""
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
        so.enable_profiling = True
        so.profile_file_prefix = str(Path(tmp) / "ort")
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        for _ in range(1 + runs):  # one warm-up
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    nodes = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    per_run = len(nodes) // (1 + runs)
    return _rows(((e["args"]["op_name"], e["dur"] * 1e-6) for e in nodes[per_run:]), runs)


def profile_openvino(path: str, feeds: dict[str, np.ndarray], threads: int, runs: int) -> dict[str, dict]:
    """{node type: {"ms", "calls"}} per run from OpenVINO's PERF_COUNT (f32, the graph after its fusions)."""
    import openvino as ov

    from dtd_runtime.backends.openvino import compile_config

    compiled = ov.Core().compile_model(path, "CPU", compile_config("f32", threads, PERF_COUNT=True))
    request = compiled.create_infer_request()
    request.infer(feeds)
    pairs = []
    for _ in range(runs):
        request.infer(feeds)
        pairs += [(i.node_type, i.real_time.total_seconds()) for i in request.profiling_info
                  if i.status == i.Status.EXECUTED]
    return _rows(pairs, runs)


def profile_compiled(model, left, right, threads: int, runs: int) -> dict:
    """torch.compile (inductor, default mode) of ``model``: compile seconds, graphs, the generated kernels
    with their ATen ops, library calls, and {profiler op name: {"ms", "calls"}} per run (self CPU time)."""
    import torch
    from torch._dynamo.utils import counters
    from torch._inductor import config as inductor_config
    from torch._inductor.utils import run_and_get_code

    torch.set_num_threads(threads)
    inductor_config.cpp.enable_kernel_profile = True  # every generated kernel a profiler event of its name
    compiled = torch.compile(model, backend="inductor")
    graphs, breaks = counters["stats"]["unique_graphs"], sum(counters["graph_break"].values())
    with torch.no_grad():
        t = time.perf_counter()
        _, codes = run_and_get_code(lambda: compiled(left, right))
        compile_s = time.perf_counter() - t
        compiled(left, right)  # warm-up; a recompile here would show as a second graph
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            for _ in range(runs):
                compiled(left, right)
    defined, calls = parse_output_code(codes)
    ops: dict[str, dict] = {}
    for e in prof.key_averages():
        if e.self_cpu_time_total > 0:
            row = ops.setdefault(kernel_name(e.key) or e.key, {"ms": 0.0, "calls": 0.0})
            row["ms"] += e.self_cpu_time_total / 1e3 / runs
            row["calls"] += e.count / runs
    vocabulary = aten_vocabulary()
    kernels = {k: kernel_ops(k, vocabulary) for k in sorted({*defined, *filter(kernel_name, ops)})}
    return {"compile_s": compile_s, "graphs": counters["stats"]["unique_graphs"] - graphs,
            "graph_breaks": sum(counters["graph_break"].values()) - breaks, "kernels": kernels,
            "library_calls": dict(calls), "ops": ops}


def torch_category(name: str, kernels: dict[str, list[str]]) -> str:
    """Category of one torch.profiler op name: generated kernels by their pattern, ATen ops by what they are."""
    if name in kernels:
        return PATTERN_CATEGORY[kernel_pattern(set(kernels[name]))]
    op = name.split("::")[-1].rstrip("_")  # aten::copy_ is a copy
    if op in GEMM_OPS:
        return "GEMM (linear, matmul)"
    if "scaled_dot_product" in op:
        return "attention (fused)"
    if op in CONV_OPS:
        return "convolution"
    if op in LAYOUT_ATEN:
        return "layout (transpose, reshape, split ...)"
    return "elementwise / other"


def _table(title: str, rows: dict[str, dict], label: str = "op type", top: int = 25) -> None:
    total = sum(r["ms"] for r in rows.values()) or 1.0
    print(f"\n{title}\n{label:48s} {'calls/run':>9s} {'ms/run':>9s} {'share':>7s}")
    ranked = sorted(rows.items(), key=lambda kv: -kv[1]["ms"])
    for name, r in ranked[:top]:
        print(f"{name[:48]:48s} {r['calls']:9.0f} {r['ms']:9.2f} {r['ms'] / total:7.1%}")
    if len(ranked) > top:
        rest = ranked[top:]
        print(f"{f'({len(rest)} more)':48s} {sum(r['calls'] for _, r in rest):9.0f} "
              f"{sum(r['ms'] for _, r in rest):9.2f} {sum(r['ms'] for _, r in rest) / total:7.1%}")
    print(f"{'total':48s} {sum(r['calls'] for r in rows.values()):9.0f} {total:9.2f}")


def _by_category(rows: dict[str, dict], category) -> dict[str, dict]:
    out: dict[str, dict] = collections.defaultdict(lambda: {"ms": 0.0, "calls": 0.0})
    for name, r in rows.items():
        c = out[category(name)]
        c["ms"] += r["ms"]
        c["calls"] += r["calls"]
    return dict(out)


def report(ort_rows: dict, compiled: dict, ov_rows: dict | None) -> dict:
    """Print the tables; returns the side-by-side categories and the kernel patterns."""
    _table("onnxruntime: kernel time per op type (graph after its fusions)", ort_rows)
    if ov_rows is not None:
        _table("OpenVINO f32: PERF_COUNT per node type (graph after its fusions)", ov_rows, "node type")
    kernels = compiled["kernels"]
    collapsed: dict[str, dict] = {}
    for name, r in compiled["ops"].items():
        key = "inductor generated C++ kernels" if name in kernels else name
        collapsed.setdefault(key, {"ms": 0.0, "calls": 0.0})
        collapsed[key]["ms"] += r["ms"]
        collapsed[key]["calls"] += r["calls"]
    _table(f"torch.compile: self CPU time per op (compile {compiled['compile_s']:.1f} s, not profiled; "
           f"{compiled['graphs']} graph(s), {compiled['graph_breaks']} graph break(s))", collapsed, "op")

    patterns: dict[str, dict] = collections.defaultdict(lambda: {"kernels": 0, "calls": 0.0, "ms": 0.0})
    for name, atens in kernels.items():
        p, timed = patterns[kernel_pattern(set(atens))], compiled["ops"].get(name, {"ms": 0.0, "calls": 0.0})
        p["kernels"] += 1
        p["calls"] += timed["calls"]
        p["ms"] += timed["ms"]
    print(f"\ninductor's generated kernels by fusion pattern ({len(kernels)} kernels)\n"
          f"{'pattern':48s} {'kernels':>9s} {'calls/run':>9s} {'ms/run':>9s}")
    for name, p in sorted(patterns.items(), key=lambda kv: -kv[1]["ms"]):
        print(f"{name:48s} {p['kernels']:9d} {p['calls']:9.0f} {p['ms']:9.2f}")
    print("\nslowest generated kernels and the ATen ops each fused")
    ranked = sorted(kernels, key=lambda k: -compiled["ops"].get(k, {}).get("ms", 0.0))
    for name in ranked[:15]:
        print(f"  {compiled['ops'].get(name, {}).get('ms', 0.0):8.2f} ms  {name}: {', '.join(kernels[name])}")
    print("\nlibrary calls in inductor's graph (not generated): " +
          ", ".join(f"{k} x{n}" for k, n in sorted(compiled["library_calls"].items(), key=lambda kv: -kv[1])))

    side = {"onnxruntime": _by_category(ort_rows, lambda op: ORT_CATEGORY.get(op, "elementwise / other")),
            "torch.compile": _by_category(compiled["ops"], lambda name: torch_category(name, kernels))}
    if ov_rows is not None:
        side["openvino"] = _by_category(ov_rows, lambda op: ORT_CATEGORY.get(op, "elementwise / other"))
    cats = sorted({c for rows in side.values() for c in rows}, key=lambda c: -side["onnxruntime"].get(c, {}).get("ms", 0))
    head = "".join(f" {f'{k} n':>16s} {'ms':>8s}" for k in side)
    print(f"\nside by side per category (n: nodes / kernels or calls per run)\n{'category':40s}{head}")
    for c in cats:
        print(f"{c:40s}" + "".join(f" {side[k].get(c, {}).get('calls', 0):16.0f} {side[k].get(c, {}).get('ms', 0):8.2f}"
                                   for k in side))
    print(f"{'total':40s}" + "".join(f" {sum(r['calls'] for r in side[k].values()):16.0f} "
                                     f"{sum(r['ms'] for r in side[k].values()):8.2f}" for k in side))
    return {"categories": side, "patterns": dict(patterns)}


def _onnx_size(path: str) -> tuple[int, int]:
    import onnx

    dims = onnx.load(path, load_external_data=False).graph.input[0].type.tensor_type.shape.dim
    return dims[2].dim_value, dims[3].dim_value


def main(argv=None) -> int:
    from benchmarks.latency import REFERENCE, compiler_missing

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dino", default=str(REFERENCE / "dino_vits8_random_fp16.pth"))
    p.add_argument("--checkpoint", default=str(REFERENCE / "dtd_head_random.pth"))
    p.add_argument("--size", nargs=2, type=int, default=[192, 320], metavar=("H", "W"), help="input height, width")
    p.add_argument("--onnx", help="ONNX file of the same weights baked at --size (default: exported here)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=3, help="profiled runs (after one warm-up)")
    p.add_argument("--openvino", action="store_true", help="also OpenVINO f32 (extra [openvino])")
    p.add_argument("--json", help="write the tables' figures here")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="fusion: %(message)s")
    height, width = args.size
    if args.onnx and _onnx_size(args.onnx) != (height, width):
        p.error(f"--onnx {args.onnx} is baked at {_onnx_size(args.onnx)}, not --size {height} {width}")
    if why := compiler_missing():
        p.error(f"torch.compile cannot build kernels here: {why}")

    import torch

    import export

    loaded = export.load_model(args.dino, args.checkpoint)
    rng = np.random.default_rng(0)
    feeds = {k: rng.random((1, 3, height, width), dtype=np.float32) for k in ("left", "right")}
    with tempfile.TemporaryDirectory() as tmp:
        path = args.onnx
        if not path:
            from export.onnx_export import export_onnx

            path = str(Path(tmp) / "model.onnx")
            log.info("exporting the network at %dx%d to %s", height, width, path)
            export_onnx(loaded, path, height=height, width=width)
        log.info("onnxruntime: profiling %d runs", args.runs)
        ort_rows = profile_onnxruntime(path, feeds, args.threads, args.runs)
        ov_rows = None
        if args.openvino:
            log.info("OpenVINO: profiling %d runs", args.runs)
            ov_rows = profile_openvino(path, feeds, args.threads, args.runs)
    log.info("torch.compile: compiling (minutes), then profiling %d runs", args.runs)
    compiled = profile_compiled(loaded.model, torch.from_numpy(feeds["left"]), torch.from_numpy(feeds["right"]),
                                args.threads, args.runs)
    summary = report(ort_rows, compiled, ov_rows)
    if args.json:
        from dtd_runtime.bench.latency import machine_info

        Path(args.json).write_text(json.dumps({
            "size": [height, width], "threads": args.threads, "runs": args.runs, "onnx": args.onnx or "exported here",
            "torch": torch.__version__, "machine": machine_info(), "onnxruntime_ops": ort_rows, "openvino_ops": ov_rows,
            "torch_compile": compiled, **summary,
            "command": "python -m benchmarks.profiling.fusion " + " ".join(sys.argv[1:] if argv is None else argv)},
            indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
