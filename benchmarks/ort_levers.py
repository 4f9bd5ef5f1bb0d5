"""onnxruntime session levers on one exported model: graph optimisation level, a saved optimised
model (session start-up), and IO binding with preallocated outputs.

    python benchmarks/ort_levers.py MODEL.onnx [--threads 2] [--runs 5] [--json out.json]

All variants run the same graph on the recorded pair (or random inputs) in one process, one after
another; compare them within one run only.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from dtd_runtime.bench import time_calls

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "dtd_reference.npz"
LEVELS = {"basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
          "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
          "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}


def _options(threads: int, level: str, save_to: str | None = None) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = LEVELS[level]
    if save_to:
        so.optimized_model_filepath = save_to
    return so


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--json")
    args = p.parse_args(argv)
    shape = [d if isinstance(d, int) else 1 for d in
             ort.InferenceSession(args.model, providers=["CPUExecutionProvider"]).get_inputs()[0].shape]
    if REFERENCE.is_file() and tuple(shape) == (1, 3, 192, 320):
        z = np.load(REFERENCE)
        feeds = {"left": z["input_left_0"], "right": z["input_right_0"]}
    else:
        rng = np.random.default_rng(0)
        feeds = {k: rng.random(shape, dtype=np.float32) for k in ("left", "right")}
    results = {}
    for level in LEVELS:
        t0 = time.perf_counter()
        sess = ort.InferenceSession(args.model, _options(args.threads, level), providers=["CPUExecutionProvider"])
        start = time.perf_counter() - t0
        t = time_calls(lambda: sess.run(None, feeds), runs=args.runs, warmup=1)
        results[f"level={level}"] = {"session_start_s": start, "p50_s": t.p50}
    with tempfile.TemporaryDirectory() as tmp:
        saved = str(Path(tmp) / "optimized.onnx")
        ort.InferenceSession(args.model, _options(args.threads, "extended", saved), providers=["CPUExecutionProvider"])
        t0 = time.perf_counter()
        sess = ort.InferenceSession(saved, _options(args.threads, "basic"), providers=["CPUExecutionProvider"])
        start = time.perf_counter() - t0
        t = time_calls(lambda: sess.run(None, feeds), runs=args.runs, warmup=1)
        results["saved optimised model (extended), loaded at level=basic"] = {"session_start_s": start, "p50_s": t.p50}
    sess = ort.InferenceSession(args.model, _options(args.threads, "all"), providers=["CPUExecutionProvider"])
    binding = sess.io_binding()
    for name, value in feeds.items():
        binding.bind_cpu_input(name, value)
    outs = {o.name: np.empty([d if isinstance(d, int) else 1 for d in o.shape], np.float32) for o in sess.get_outputs()}
    for name, buf in outs.items():
        binding.bind_output(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)
    t = time_calls(lambda: sess.run_with_iobinding(binding), runs=args.runs, warmup=1)
    results["level=all + IO binding, preallocated outputs"] = {"p50_s": t.p50}
    for k, v in results.items():
        start = f"start {v['session_start_s']:.2f} s, " if "session_start_s" in v else ""
        print(f"{k:60s} {start}p50 {v['p50_s']:.3f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"model": args.model, "threads": args.threads, "runs": args.runs,
                                               "results": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
