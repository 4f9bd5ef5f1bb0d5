"""Which form of the ViT attention runs fastest in the real graph, per runtime and precision, and what one block costs.

    python -m benchmarks.attention_forms MODEL.onnx [--runs 5] [--threads 2] [--forms mha matmul attention23]
        [--nncf mha=MODEL.nncf_int8.onnx --nncf matmul=MODEL_MM.nncf_int8.onnx] [--json OUT]

MODEL is a default dtd-export file: its 12 ViT attentions are ``com.microsoft.MultiHeadAttention``
nodes (``export.optimize.fuse_contrib_ops``). :func:`export.attention_forms.rewrite` turns each of
them, and nothing else, into another form that computes the same function:

- ``mha``: as exported, ``com.microsoft.MultiHeadAttention(q, k, v)``;
- ``matmul``: ``MatMul -> Mul(scale) -> Softmax -> MatMul`` with the Reshape/Transpose of q, k, v
  around it, the form of the authors' code (and of ``dtd-export --no-fuse-attention``);
- ``attention23``: the ONNX opset-23 ``Attention`` operator (the standard scaled-dot-product
  attention; torch's opset-18 export of ``scaled_dot_product_attention`` decomposes into the
  ``matmul`` form), the file's default opset raised to 23.

Each form's whole graph is first checked against ``mha`` on onnxruntime fp32 (max |disparity|
difference, px of the network input), then every (form, runtime) configuration is timed
interleaved: per round each configuration once, ``--runs`` rounds after a warm-up round, p50.
Runtimes: onnxruntime fp32 (the runtime's session options), OpenVINO with the ``f32`` and, where
the CPU has native bf16, the ``bf16`` precision hint. OpenVINO's compiled graphs are inspected for
what became of the attention: the whole graph's count of the runtime layer types that can carry it
(``ScaledDotProductAttention``, Snippets ``Subgraph``, ``MatMul``, ``Softmax``, ``FullyConnected``),
the same in every form when the plugin fuses all of them alike.

``--nncf FORM=FILE`` adds the static int8 file that ``benchmarks.nncf_int8 --attention FORM`` made of
MODEL, timed with the others on OpenVINO bf16 (whole graph): in the ``matmul`` form NNCF quantizes
the q.k^T product as well, which it cannot inside the fused node.

Per block: one attention alone with the real shapes (both views as a batch of 2, 6 heads of 64;
3,714 tokens in blocks 1-6, 961 in blocks 7-12) in each form and runtime, timed the same way with
``--block-runs`` rounds, with its GFLOP/s (the two products, 4 * B * heads * S^2 * d).
Inputs: uniform random images in [0, 1] (seed 0), random q, k, v (seed 1) for the blocks.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Callable

import numpy as np

from export.attention_forms import FORMS, rewrite

log = logging.getLogger("benchmarks.attention_forms")
LABELS = {"mha": "com.microsoft.MultiHeadAttention (as exported)", "matmul": "MatMul-Softmax-MatMul",
          "attention23": "ONNX Attention (opset 23)"}
#: ViT attention shapes of the default 192x320 export: (block label, tokens per view)
BLOCK_TOKENS = (("blocks 1-6", 3714), ("blocks 7-12", 961))
INT8_RUNTIME = "openvino bf16"  # an NNCF int8 file runs here: int8 MatMuls, bf16 for the rest
INT8_LABEL = "openvino int8 (NNCF) + bf16"


def block_model(tokens: int, *, batch: int = 2, heads: int = 6, head_dim: int = 64, form: str = "mha"):
    """One ViT attention alone: inputs q, k, v and output ``context``, all of shape (batch, tokens, heads * head_dim)."""
    from onnx import TensorProto, helper

    hidden = heads * head_dim
    io = [helper.make_tensor_value_info(name, TensorProto.FLOAT, [batch, tokens, hidden]) for name in "qkv"]
    node = helper.make_node("MultiHeadAttention", ["q", "k", "v"], ["context"], name="block_mha",
                            domain="com.microsoft", num_heads=heads, scale=head_dim ** -0.5)
    graph = helper.make_graph([node], "attention_block", io,
                              [helper.make_tensor_value_info("context", TensorProto.FLOAT, [batch, tokens, hidden])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18), helper.make_opsetid("com.microsoft", 1)])
    model.ir_version = 9
    return rewrite(model, form)


def block_flops(tokens: int, *, batch: int = 2, heads: int = 6, head_dim: int = 64) -> float:
    """FLOPs of one attention's two products: scores (B, h, S, S) and context (B, h, S, d), 2 per multiply-add."""
    return 2 * 2 * batch * heads * tokens * tokens * head_dim


def _ort_session(model_bytes: bytes, threads: int):
    """An onnxruntime session with the runtime's options (dtd_runtime.backends.onnxruntime)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    return ort.InferenceSession(model_bytes, sess_options=opts, providers=["CPUExecutionProvider"])


def _runtimes(threads: int) -> tuple[dict[str, Callable], dict[str, str]]:
    """runtime label -> build(model_bytes) -> (call(feeds) -> outputs, compiled attention layer types); skipped."""
    from dtd_runtime.backends.openvino import compile_config, import_openvino, native_bf16, openvino_version

    def ort_build(data: bytes):
        session = _ort_session(data, threads)
        return (lambda feeds: session.run(None, feeds)), {}

    runtimes, skipped = {"onnxruntime fp32": ort_build}, {}
    if not openvino_version():
        skipped["openvino"] = "openvino not installed"
        return runtimes, skipped
    ov = import_openvino()
    core = ov.Core()

    def ov_build(hint: str):
        def build(data: bytes):
            compiled = core.compile_model(core.read_model(data, b""), "CPU", compile_config(hint, threads))
            request = compiled.create_infer_request()

            def call(feeds):
                request.infer(feeds)
                return [np.array(request.get_output_tensor(i).data, copy=True) for i in range(len(compiled.outputs))]
            return call, attention_layers(compiled)
        return build

    runtimes["openvino f32"] = ov_build("f32")
    if native_bf16(core):
        runtimes["openvino bf16"] = ov_build("bf16")
    else:
        skipped["openvino bf16"] = "no native bf16 on this CPU: OpenVINO would compile it to f32"
    return runtimes, skipped


def attention_layers(compiled) -> dict[str, int]:
    """Counts of the runtime layer types in an OpenVINO compiled model that can carry attention (whole graph)."""
    kinds = Counter(op.get_rt_info()["layerType"].astype(str) for op in compiled.get_runtime_model().get_ops())
    return {k: kinds[k] for k in ("ScaledDotProductAttention", "Subgraph", "Softmax", "MatMul", "FullyConnected")
            if kinds.get(k)}


def _interleaved(calls: dict, feeds: dict, runs: int) -> dict:
    """p50 seconds per key of ``calls`` (key -> call(feeds)), every call once per round, round 0 a warm-up."""
    samples = {key: [] for key in calls}
    for round_ in range(runs + 1):
        for key, call in calls.items():
            t0 = time.perf_counter()
            call(feeds[key])
            dt = time.perf_counter() - t0
            if round_:
                samples[key].append(dt)
    return {key: {"p50": statistics.median(s), "min": min(s), "samples": s} for key, s in samples.items()}


def _image_feeds(model) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    dims = lambda vi: [d.dim_value for d in vi.type.tensor_type.shape.dim]  # noqa: E731
    return {vi.name: rng.random(dims(vi), dtype=np.float32) for vi in model.graph.input}  # [1, 3, H, W]


def measure(path: str | Path, *, threads: int = 2, runs: int = 5, block_runs: int = 20,
            forms: tuple[str, ...] = FORMS, nncf: dict[str, str | Path] | None = None) -> dict:
    """Parity and p50 of every (form, runtime), whole graph and per block; see the module docstring.

    ``nncf`` maps a form to a static int8 file that ``benchmarks.nncf_int8 --attention FORM`` made
    of ``path``: it is timed as well, whole graph only, on OpenVINO with the bf16 hint (int8 for
    its quantized MatMuls, bf16 for the rest), in the same rounds.
    """
    import onnx

    from dtd_runtime.errors import UsageError

    if runs < 1 or block_runs < 1:
        raise UsageError(f"runs and block runs must be >= 1, got {runs} and {block_runs}")
    unknown = [f for f in forms if f not in FORMS]
    if unknown:
        raise UsageError(f"attention forms {unknown}, expected some of {FORMS}")
    base = onnx.load(str(path))
    feeds = _image_feeds(base)
    output_names = [o.name for o in base.graph.output]
    runtimes, skipped = _runtimes(threads)
    nncf = dict(nncf or {})
    if nncf and INT8_RUNTIME not in runtimes:
        raise UsageError(f"int8 files {sorted(nncf)} need OpenVINO with native bf16: {skipped}")
    calls, layers, outputs = {}, {}, {}
    for form in forms:
        data = rewrite(base, form).SerializeToString()
        for label, build in runtimes.items():
            call, kinds = build(data)
            calls[(form, label)] = call
            if kinds:
                layers[f"{form} / {label}"] = kinds
        outputs[form] = dict(zip(output_names, calls[(form, "onnxruntime fp32")](feeds)))
        log.info("built %s", form)
    quantized = {}
    for form, file in nncf.items():
        from export.quantize import quantized_ops

        call, kinds = runtimes[INT8_RUNTIME](Path(file).read_bytes())
        calls[(form, INT8_LABEL)] = call
        layers[f"{form} / {INT8_LABEL}"] = kinds
        quantized[form] = {"file": str(file), **quantized_ops(onnx.load(str(file), load_external_data=False))}
    reference = outputs.get("mha") or outputs[forms[0]]
    parity = {form: float(np.max(np.abs(out["disparity"] - reference["disparity"]))) for form, out in outputs.items()}
    whole = _interleaved(calls, {key: feeds for key in calls}, runs)
    log.info("whole graphs timed")
    rng = np.random.default_rng(1)
    blocks = {}
    for block, tokens in BLOCK_TOKENS:
        qkv = {name: rng.standard_normal((2, tokens, 384), dtype=np.float32) for name in "qkv"}
        block_calls = {}
        for form in forms:
            data = block_model(tokens, form=form).SerializeToString()
            for label, build in runtimes.items():
                block_calls[(form, label)] = build(data)[0]
        timed = _interleaved(block_calls, {key: qkv for key in block_calls}, block_runs)
        gflop = block_flops(tokens) / 1e9
        blocks[block] = {"tokens": tokens, "gflop": gflop,
                         "p50": {f"{f} / {r}": t["p50"] for (f, r), t in timed.items()},
                         "gflops": {f"{f} / {r}": gflop / t["p50"] for (f, r), t in timed.items()}}
        log.info("%s timed", block)
    return {"forms": list(forms), "runtimes": list(runtimes), "skipped": skipped, "parity_px": parity, "int8": quantized,
            "whole": {f"{f} / {r}": t for (f, r), t in whole.items()},
            "openvino_layers": layers, "blocks": blocks}


def render(result: dict) -> str:
    """Markdown: the whole graph per form and runtime, then one attention per block kind."""
    runtimes = result["runtimes"]
    int8 = result.get("int8", {})
    columns = runtimes + ([INT8_LABEL] if int8 else [])
    base = "mha" if "mha" in result["forms"] else result["forms"][0]
    lines = ["| attention form | max diff vs " + base + " (px) | " + " | ".join(f"{r} (s)" for r in columns) + " |",
             "|---|---|" + "---|" * len(columns)]
    for form in result["forms"]:
        cells = []
        for r in columns:
            p50 = result["whole"].get(f"{form} / {r}", {}).get("p50")
            ref = result["whole"].get(f"{base} / {r}", {}).get("p50")
            cells.append("not run" if p50 is None else f"{p50:.3f}" + (f" ({p50 / ref:.2f}x)" if ref else ""))
        lines.append(f"| {LABELS[form]} | {result['parity_px'][form]:.1e} | " + " | ".join(cells) + " |")
    for form, q in int8.items():
        lines.append(f"\n{INT8_LABEL}, {form} form: {q['file']}, {q['matmul_quantized']} of {q['matmul']} MatMuls "
                     f"quantized, {q['activation_products_quantized']} of them attention products (q.k^T)")
    lines += ["", "| one attention | attention form | " + " | ".join(f"{r} (ms, GFLOP/s)" for r in runtimes) + " |",
              "|---|---|" + "---|" * len(runtimes)]
    for block, b in result["blocks"].items():
        for form in result["forms"]:
            cells = [f"{b['p50'][f'{form} / {r}'] * 1e3:.1f} ({b['gflops'][f'{form} / {r}']:.0f})" for r in runtimes]
            lines.append(f"| {block} ({b['tokens']} tokens, {b['gflop']:.1f} GFLOP) | {LABELS[form]} | "
                         + " | ".join(cells) + " |")
    for r, why in result["skipped"].items():
        lines.append(f"\n{r}: not run ({why})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", help="default (fused) dtd-export file")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=5, help="timed rounds of the whole graphs after one warm-up round")
    p.add_argument("--block-runs", type=int, default=20, help="timed rounds of the single attentions")
    p.add_argument("--forms", nargs="+", default=list(FORMS), choices=FORMS)
    p.add_argument("--nncf", action="append", default=[], metavar="FORM=FILE",
                   help="also time FILE, made by benchmarks.nncf_int8 --attention FORM of MODEL, on OpenVINO bf16")
    p.add_argument("--json", type=Path, help="output (default benchmarks/results/attention_forms_<machine>_<date>.json)")
    args = p.parse_args(argv)
    nncf = {}
    for item in args.nncf:
        form, sep, file = item.partition("=")
        if not sep or form not in FORMS or not file:
            p.error(f"--nncf {item!r}: expected FORM=FILE with FORM one of {FORMS}")
        nncf[form] = file
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    from benchmarks.results_file import write_record
    from dtd_runtime.bench.latency import machine_info

    result = measure(args.model, threads=args.threads, runs=args.runs, block_runs=args.block_runs,
                     forms=tuple(args.forms), nncf=nncf)
    record = {"benchmark": "attention_forms", "machine": machine_info(), "model": str(args.model),
              "threads": args.threads, "runs": args.runs, "block_runs": args.block_runs, **result,
              "command": "python -m benchmarks.attention_forms " + " ".join(sys.argv[1:] if argv is None else argv)}
    print(render(result))
    write_record(record, "attention_forms", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
