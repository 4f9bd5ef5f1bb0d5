"""Runtime levers on one exported model, interleaved in one process: onnxruntime session options
or OpenVINO compile properties, each variant timed once per round.

    python benchmarks/ort_levers.py MODEL.onnx [--openvino] [--threads 2] [--runs 4] [--json out.json]

onnxruntime (default): graph optimisation level basic / extended / all (the runtime's), a saved
optimised model loaded with optimisations off (what ``cache_dir`` does; session start), IO
binding with preallocated outputs, denormals as zero, no thread spinning.
``--openvino``: the runtime's configuration (LATENCY hint, 1 stream, INFERENCE_NUM_THREADS =
threads, f32; CPU pinning is the plugin's default) against pinning off, no performance hint
(the plugin's defaults), denormals flushed, and 2 streams of 1 thread. Every variant is built
first, then each round runs every variant once in a rotated order; compare within one run only.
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

from dtd_runtime.bench.latency import Timing

LEVELS = {"disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
          "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
          "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
          "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}


def _options(threads: int, level: str, save_to: str | None = None, **config: str) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = LEVELS[level]
    so.log_severity_level = 3
    if save_to:
        so.optimized_model_filepath = save_to
    for k, v in config.items():
        so.add_session_config_entry(k, v)
    return so


def _session(path: str, so: ort.SessionOptions) -> tuple[ort.InferenceSession, float]:
    t0 = time.perf_counter()
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    return sess, time.perf_counter() - t0


def ort_variants(model: str, threads: int, feeds: dict, tmp: str) -> tuple[dict, dict]:
    """name -> callable, name -> session start seconds."""
    calls, starts = {}, {}
    for level in ("basic", "extended", "all"):
        sess, starts[f"level={level}"] = _session(model, _options(threads, level))
        calls[f"level={level}"] = (lambda s: lambda: s.run(None, feeds))(sess)
    saved = str(Path(tmp) / "optimized.onnx")
    _session(model, _options(threads, "all", saved))
    sess, starts["saved optimised model (all), loaded with optimisations off"] = _session(saved, _options(threads, "disabled"))
    calls["saved optimised model (all), loaded with optimisations off"] = lambda: sess.run(None, feeds)
    sess_b, starts["level=all + IO binding, preallocated outputs"] = _session(model, _options(threads, "all"))
    binding = sess_b.io_binding()
    for name, value in feeds.items():
        binding.bind_cpu_input(name, value)
    outs = {o.name: np.empty([d if isinstance(d, int) else 1 for d in o.shape], np.float32) for o in sess_b.get_outputs()}
    for name, buf in outs.items():
        binding.bind_output(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)
    # the bound output buffers must outlive this function: the lambda holds them
    calls["level=all + IO binding, preallocated outputs"] = lambda _keep=(outs, feeds): sess_b.run_with_iobinding(binding)
    for name, cfg in (("level=all, denormals as zero", {"session.set_denormal_as_zero": "1"}),
                      ("level=all, no spinning", {"session.intra_op.allow_spinning": "0"})):
        s, starts[name] = _session(model, _options(threads, "all", **cfg))
        calls[name] = (lambda s: lambda: s.run(None, feeds))(s)
    return calls, starts


def ov_variants(model: str, threads: int, feeds: dict) -> tuple[dict, dict]:
    from dtd_runtime.backends.openvino import compile_config, import_openvino

    ov = import_openvino()
    core = ov.Core()
    base = compile_config("f32", threads)
    variants = {
        "runtime's config (LATENCY, 1 stream, threads, pinning default on)": base,
        "ENABLE_CPU_PINNING off": {**base, "ENABLE_CPU_PINNING": False},
        "no PERFORMANCE_HINT / NUM_STREAMS (plugin defaults), threads": {"INFERENCE_PRECISION_HINT": "f32",
                                                                         "INFERENCE_NUM_THREADS": threads},
        "CPU_DENORMALS_OPTIMIZATION on": {**base, "CPU_DENORMALS_OPTIMIZATION": True},
        "2 streams x 1 thread (one call at a time)": {**base, "NUM_STREAMS": 2},
    }
    calls, starts = {}, {}
    for name, cfg in variants.items():
        t0 = time.perf_counter()
        compiled = core.compile_model(model, "CPU", cfg)
        starts[name] = time.perf_counter() - t0
        req = compiled.create_infer_request()
        calls[name] = (lambda r: lambda: r.infer(feeds))(req)
    return calls, starts


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model")
    p.add_argument("--openvino", action="store_true", help="OpenVINO compile properties instead of ORT options")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--json")
    args = p.parse_args(argv)
    try:
        from benchmarks.latency import reference_feeds
    except ModuleNotFoundError:  # run as a script (python benchmarks/ort_levers.py): its folder is on sys.path
        from latency import reference_feeds

    shape = [d if isinstance(d, int) else 1 for d in
             ort.InferenceSession(args.model, providers=["CPUExecutionProvider"]).get_inputs()[0].shape]
    feeds = reference_feeds(shape[2], shape[3])
    with tempfile.TemporaryDirectory() as tmp:
        calls, starts = (ov_variants(args.model, args.threads, feeds) if args.openvino
                         else ort_variants(args.model, args.threads, feeds, tmp))
        names = list(calls)
        times: dict[str, list[float]] = {n: [] for n in names}
        for r in range(args.warmup + args.runs):
            for name in names[r % len(names):] + names[:r % len(names)]:
                t0 = time.perf_counter()
                calls[name]()
                if r >= args.warmup:
                    times[name].append(time.perf_counter() - t0)
    first = names[0]
    results = {n: {"session_start_s": starts.get(n), **Timing.of(times[n]).__dict__, "times": times[n]} for n in names}
    for n in names:
        results[n]["ratio_to_first"] = results[n]["p50"] / results[first]["p50"]
        print(f"{n:66s} start {results[n]['session_start_s']:.2f} s, p50 {results[n]['p50']:.3f} s, "
              f"p90 {results[n]['p90']:.3f} s, {results[n]['ratio_to_first']:.3f}x")
    if args.json:
        from dtd_runtime.bench.latency import machine_info

        Path(args.json).write_text(json.dumps({"model": args.model, "runtime": "openvino" if args.openvino else
                                               "onnxruntime", "threads": args.threads, "runs": args.runs,
                                               "machine": machine_info(),
                                               "command": "python benchmarks/ort_levers.py " +
                                               " ".join(sys.argv[1:] if argv is None else argv),
                                               "results": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
