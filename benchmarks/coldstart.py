"""Cold start: a fresh process constructing a network backend to its first result, with and without ``cache_dir``.

    python -m benchmarks.coldstart --mode ort-fp32=dtd.onnx --mode ov-fp32=dtd.onnx [--mode ov-int8=q.onnx]
                                   [--repeats 2] [--threads 2] [--json out.json]

Per mode, each start in its own process (nothing warm in memory but the OS file cache, which
a vehicle restarting its stack also has): ``none`` (no cache), ``first`` (an empty cache folder:
the start that writes the entry) and ``warm`` (the entry there). The order is none, first, warm,
then (none, warm) again per repeat, so drift hits both. Times: ``import_s`` (importing the
backend module), ``load_s`` (constructing the backend: file checks, runtime load/compile or cache
import), ``first_s`` (the first ``run_graph``), ``cold_start_s`` = load + first. Input: the
recorded night pair at the model's input size (192x320) or a random pair.
Mode prefixes: ``ort-`` onnxruntime (CPU), ``ov-`` OpenVINO fp32 (the file decides int8).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from datetime import date
from pathlib import Path

HERE = Path(__file__).resolve().parent


def start(mode: str, model: str, threads: int, cache_dir: str) -> dict:
    """In the child process: time one start of ``mode``."""
    import time

    from benchmarks.latency import reference_feeds

    t0 = time.perf_counter()
    if mode.startswith("ort"):
        from dtd_runtime.backends.onnxruntime import OnnxBackend as cls
    else:
        from dtd_runtime.backends.openvino import OpenVinoBackend as cls
    t1 = time.perf_counter()
    net = cls(model, threads=threads, cache_dir=cache_dir or None)
    t2 = time.perf_counter()
    w, h = net.input_size
    feeds = reference_feeds(h, w)  # before the clock stops: a user's pair is in memory too
    t_feeds = time.perf_counter() - t2
    net.run_graph(feeds)
    t3 = time.perf_counter()
    return {"import_s": t1 - t0, "load_s": t2 - t1, "first_s": t3 - t2 - t_feeds, "cold_start_s": t3 - t1 - t_feeds,
            "cache_hit": net.cache_hit}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mode", action="append", default=[], help="NAME=MODEL.onnx (NAME: ort-... or ov-...)")
    p.add_argument("--repeats", type=int, default=2, help="(none, warm) starts after the first three")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json")
    p.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        mode, model, threads, cache = args.child
        print(json.dumps(start(mode, model, int(threads), cache)))
        return 0
    from dtd_runtime.bench.latency import machine_info, machine_slug

    results = {}
    for spec in args.mode:
        mode, _, model = spec.partition("=")
        cache = Path(tempfile.mkdtemp(prefix="dtd-coldstart-"))
        runs = {"none": [], "first": [], "warm": []}
        plan = ["none", "first", "warm"] + ["none", "warm"] * (args.repeats - 1)
        for kind in plan:
            out = subprocess.run([sys.executable, "-m", "benchmarks.coldstart", "--child", mode, model,
                                  str(args.threads), "" if kind == "none" else str(cache)],
                                 check=True, capture_output=True, text=True, cwd=HERE.parent)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            runs[kind].append(r)
            print(f"{mode} {kind}: load {r['load_s']:.2f} s, first result {r['first_s']:.2f} s, "
                  f"cold start {r['cold_start_s']:.2f} s (hit {r['cache_hit']})", file=sys.stderr, flush=True)
        shutil.rmtree(cache, ignore_errors=True)
        results[mode] = {"model": model, "runs": runs,
                         **{f"{k}_cold_start_s": min(r["cold_start_s"] for r in v) for k, v in runs.items()},
                         **{f"{k}_load_s": min(r["load_s"] for r in v) for k, v in runs.items()}}
    record = {"machine": machine_info(), "threads": args.threads, "modes": results,
              "command": "python -m benchmarks.coldstart " + " ".join(sys.argv[1:] if argv is None else argv)}
    print("| mode | load, no cache (s) | load, warm cache (s) | cold start, no cache (s) | "
          "first start with an empty cache (s) | cold start, warm cache (s) |\n|---|---|---|---|---|---|")
    for mode, r in results.items():
        print(f"| {mode} | {r['none_load_s']:.2f} | {r['warm_load_s']:.2f} | {r['none_cold_start_s']:.2f} | "
              f"{r['first_cold_start_s']:.2f} | {r['warm_cold_start_s']:.2f} |")
    path = Path(args.json or HERE / "results" / f"coldstart_{machine_slug()}_{date.today().isoformat()}.json")
    path.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
