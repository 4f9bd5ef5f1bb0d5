"""Every mode side by side at 192x320 (the model's size) on N CPU threads, interleaved in one run on one machine.

    python benchmarks/latency.py --model plain.onnx [--int8 plain.int8.onnx] [--ov-int8 dtd.nncf_int8.onnx]
                                 [--modes a,b] [--runs 5] [--label all] [--out benchmarks/results]

Each mode runs in its own process (so peak RSS is its own), all loaded at once and driven round
by round: every round times one call of every mode, in an order rotated each round, so drift
on a shared machine hits every mode alike. Modes: the straightforward export
(``dtd-export --no-fuse-attention``) on onnxruntime, the baseline of every ratio; the same graph
with the default export's rewrites (attention in com.microsoft.MultiHeadAttention, GELUs in
BiasGelu, constant-index lookups as row copies; export/optimize.py, export/optimize_lookup.py) on
onnxruntime and on OpenVINO fp32, and on onnxruntime without the lookup rewrites
(``onnx-fp32-no-lookup``: their effect) or with SkipLayerNormalization (``onnx-fp32-skipln``); OpenVINO bf16 and
bf16-encoder where the CPU has native bf16 (else listed as not run, with why); int8 (dynamic,
the dtd-export kind) plain and fused; a static int8 file on OpenVINO (``--ov-int8``; also with the
bf16 hint for its other ops, ``openvino-nncf-int8-bf16``, where the CPU has native bf16); the same
weights in torch eager fp32 (and bf16 autocast with native bf16) and through ``torch.compile``
(inductor, default mode, fp32; needs a C++ compiler, else listed as not run); OpenCV SGBM. The
network modes run through the runtime's backends (dtd_runtime.backends). Cold start: constructing
the backend to the first result, each process loading alone. For torch-compile the call(s) that
compile are timed apart (``compile_s``: tracing + inductor's codegen and C++ build from a fresh
cache, plus that call's run) and left out of its cold start (load + the first compiled call) and of
its timed rounds. Input: at the baseline model's size; the recorded Oxford night pair of
../shared/reference at 192x320 (else a synthetic pair); deviations are vs the baseline in input
pixels. With torch-compile in the run, each mode's time is also divided by torch.compile's in the
same round (``paired_vs_torch_compile``: median, min, max over the rounds).
Writes ``latency_<machine>_run-<label>_<date>.json`` and prints its markdown table
(``render_table``), which benchmarks/README.md shows.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import asdict
from datetime import date
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REFERENCE = HERE.parent.parent / "shared" / "reference"


def reference_feeds(height: int, width: int) -> dict[str, np.ndarray]:
    """{"left", "right"} of shape (1, 3, H, W): the recorded night pair of ../shared/reference at
    192x320 (its size), else a seeded random pair."""
    ref = REFERENCE / "dtd_reference.npz"
    if ref.is_file() and (height, width) == (192, 320):
        z = np.load(ref)
        return {"left": z["input_left_0"], "right": z["input_right_0"]}
    rng = np.random.default_rng(0)
    return {k: rng.random((1, 3, height, width), dtype=np.float32) for k in ("left", "right")}


class ModeUnavailable(RuntimeError):
    """A mode that cannot run on this machine (its worker reports it as not run, with this reason)."""


def compiler_missing() -> str | None:
    """Why torch.compile's inductor cannot build CPU kernels here (no C++ compiler), else None."""
    cxx = os.environ.get("CXX", "g++")  # what torch._inductor.config.cpp.cxx looks for
    if shutil.which(cxx):
        return None
    return (f"no C++ compiler {cxx!r} on PATH (inductor builds its CPU kernels with it; "
            "apt-get install g++, or set CXX)")


def compiled_first_call(fn, max_calls: int = 4):
    """Call a ``torch.compile``'d ``fn`` until a call compiles no new graph (dynamo recompiles when
    a guard fails): (seconds of the calls that compiled, each with its run; seconds of the first
    call that did not; its output). Raises :class:`ModeUnavailable` when compiling fails or never
    settles."""
    import time

    import torch
    from torch._dynamo.utils import counters

    compile_s = 0.0
    for _ in range(max_calls):
        graphs = counters["stats"]["unique_graphs"]
        t = time.perf_counter()
        try:
            out = fn()
        except torch._dynamo.exc.TorchDynamoException as e:
            cause = getattr(e, "inner_exception", None) or e  # what the backend (inductor) raised
            first = (str(cause).strip().splitlines() or [""])[0]
            raise ModeUnavailable(f"torch.compile failed: {type(cause).__name__}: {first}") from e
        dt = time.perf_counter() - t
        if counters["stats"]["unique_graphs"] == graphs:
            return compile_s, dt, out
        compile_s += dt
    raise ModeUnavailable(f"torch.compile still compiled new graphs on call {max_calls}")


def _runner(kind: str, path: str, threads: int, left: np.ndarray, right: np.ndarray, dino: str | None,
            checkpoint: str | None):
    """() -> disparity of shape (1, 1, H, W) for one mode, loaded (the load is part of the cold start)."""
    feeds = {"left": left, "right": right}
    if kind.startswith("onnx"):  # through the runtime's backend, as users run it
        from dtd_runtime.backends.onnxruntime import OnnxBackend

        net = OnnxBackend(path, threads=threads)
        return lambda: net.run_graph(feeds)[0]
    if kind.startswith("openvino"):
        from dtd_runtime.backends.openvino import OpenVinoBackend

        net = OpenVinoBackend(path, threads=threads, precision=OV_PRECISION.get(kind, "fp32"))
        return lambda: net.run_graph(feeds)[0]
    if kind.startswith("torch"):
        import torch

        import export

        torch.set_num_threads(threads)
        model = export.load_model(dino, checkpoint).model
        if kind == "torch-compile":  # lazy: the first call traces and compiles (compiled_first_call)
            model = torch.compile(model, backend="inductor")
        lt, rt = torch.from_numpy(left), torch.from_numpy(right)

        def fn():
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=kind == "torch-bf16"):
                return model(lt, rt)["disparity"].float().numpy()
        return fn
    import cv2  # OpenCV SGBM through the runtime, on the same 320x192 pair as uint8

    from dtd_runtime.stereo import StereoDepth

    cv2.setNumThreads(threads)
    engine = StereoDepth(backend="sgm")
    l8 = (left[0].transpose(1, 2, 0) * 255).round().astype(np.uint8)
    r8 = (right[0].transpose(1, 2, 0) * 255).round().astype(np.uint8)
    return lambda: engine.predict(l8, r8).disparity[None, None]


def serve(kind: str, path: str, threads: int, pair_file: str, dino: str | None, checkpoint: str | None) -> None:
    """Runs in a fresh process per mode: load, answer the coordinator's commands on stdin/stdout.

    Prints {"cold_start_s", "load_s"} once loaded (cold start: constructing the backend to the first
    result; torch-compile adds "compile_s", the calls that compiled, which its cold start leaves out),
    or {"not_run": why} and returns when the mode cannot run here (:class:`ModeUnavailable`); then
    per line: "run" -> {"t": seconds of one call}; "save FILE" -> the last disparity to FILE.npy
    and {"peak_rss_mb"}; "quit".
    """
    import time

    from dtd_runtime.bench.latency import peak_rss_mb

    z = np.load(pair_file)
    t0 = time.perf_counter()
    fn = _runner(kind, path, threads, z["left"], z["right"], dino, checkpoint)
    load_s = time.perf_counter() - t0
    reply = {"load_s": load_s}
    if kind == "torch-compile":
        try:
            reply["compile_s"], first_s, out = compiled_first_call(fn)
        except ModeUnavailable as e:
            print(json.dumps({"not_run": str(e)}), flush=True)
            return
    else:
        t1 = time.perf_counter()
        out = fn()
        first_s = time.perf_counter() - t1
    print(json.dumps({**reply, "cold_start_s": load_s + first_s}), flush=True)
    for line in sys.stdin:
        cmd, _, arg = line.strip().partition(" ")
        if cmd == "run":
            t = time.perf_counter()
            out = fn()
            print(json.dumps({"t": time.perf_counter() - t}), flush=True)
        elif cmd == "save":
            np.save(arg + ".npy", np.asarray(out, np.float32))
            print(json.dumps({"peak_rss_mb": peak_rss_mb()}), flush=True)
        else:
            return


class Worker:
    """One mode's process, driven line by line (so the modes' timed calls interleave)."""

    def __init__(self, cmd: list[str], threads: int, env: dict[str, str] | None = None) -> None:
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env={**os.environ, "OMP_NUM_THREADS": str(threads), **(env or {})})

    def ask(self, line: str | None = None) -> dict:
        if line is not None:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
        reply = self.proc.stdout.readline()
        if not reply:
            raise RuntimeError(f"worker {self.proc.args[-6]} exited with {self.proc.wait()}")
        return json.loads(reply)

    def close(self) -> None:
        try:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.close()
        except OSError:
            pass
        self.proc.wait(timeout=60)


#: latency.py backend -> OpenVinoBackend precision
OV_PRECISION = {"openvino-fp32": "fp32", "openvino-nncf-int8": "fp32", "openvino-nncf-int8-bf16": "bf16", "openvino-bf16": "bf16",
                "openvino-bf16-encoder": "bf16-encoder"}
ORDER = ["onnx-fp32-plain", "onnx-fp32-no-lookup", "onnx-fp32", "onnx-fp32-skipln", "openvino-fp32", "onnx-int8-plain", "onnx-int8", "openvino-nncf-int8", "openvino-nncf-int8-bf16", "openvino-bf16-encoder",
         "openvino-bf16", "torch-fp32", "torch-compile", "torch-bf16", "sgbm"]
LABELS = {"onnx-fp32-plain": "onnxruntime fp32 (plain graph)", "onnx-fp32": "onnxruntime fp32, fused attention + GELU",
          "onnx-fp32-no-lookup": "onnxruntime fp32, fused attention + GELU, lookups left as exported",
          "onnx-fp32-skipln": "onnxruntime fp32, fused attention + GELU + SkipLayerNorm (residual adds)",
          "onnx-int8-plain": "onnxruntime int8 (dynamic, encoder MatMuls)", "onnx-int8": "onnxruntime int8, fused attention + GELU",
          "openvino-fp32": "OpenVINO fp32, same fused file", "openvino-bf16": "OpenVINO bf16 (AMX), same fused file",
          "openvino-bf16-encoder": "OpenVINO bf16 ViT + fp32 head, same fused file",
          "openvino-nncf-int8": "OpenVINO int8 (NNCF static QDQ of the fused file)",
          "openvino-nncf-int8-bf16": "OpenVINO int8 (NNCF) + bf16 for the rest",
          "torch-fp32": "torch eager fp32", "torch-compile": "torch.compile fp32 (inductor, default mode)",
          "torch-bf16": "torch eager bf16 autocast", "sgbm": "OpenCV SGBM (8-path)"}


def _dev(r: dict) -> str:
    return f"{r['vs_ort_fp32_mean_px']:.2g} / {r['vs_ort_fp32_max_px']:.2g}" if "vs_ort_fp32_mean_px" in r else "n/a"


#: mode names of files written before the modes had one name (those of dtd_runtime.bench.contract) -> today's
RENAMED = {"ort-fp32": "onnx-fp32-plain", "ort-fp32-mha": "onnx-fp32", "ort-int8": "onnx-int8-plain",
           "ort-int8-mha": "onnx-int8", "ov-fp32": "openvino-fp32", "ov-bf16": "openvino-bf16",
           "ov-bf16-encoder": "openvino-bf16-encoder", "ov-int8": "openvino-nncf-int8",
           "ov-int8-bf16": "openvino-nncf-int8-bf16"}


def mode_key(kind: str) -> str:
    """Today's name of a mode read from a results file of any age."""
    return RENAMED.get(kind, kind)


def _order(kind: str) -> float:
    kind = mode_key(kind)
    if kind not in ORDER and kind.startswith("onnx-int8-"):  # another int8 file's mode (--int8-name)
        return ORDER.index("onnx-int8") + 0.5
    return ORDER.index(kind) if kind in ORDER else 99


def _label(kind: str, r: dict) -> str:
    """A mode's row label. The fused files of a run whose rewrites found lookups (``fused_ops``) are
    labelled with them; a run from before the lookup rewrites keeps its old labels."""
    label = LABELS.get(mode_key(kind), kind)
    fused = r.get("fused_ops") if isinstance(r.get("fused_ops"), dict) else {}
    if fused.get("grid_sample", 0) + fused.get("gather", 0) and mode_key(kind) != "onnx-fp32-no-lookup":
        label = label.replace("fused attention + GELU", "fused attention + GELU + lookups")
    return label


def _paired_line(r: dict) -> str:
    """Each mode's time over torch.compile's in the same round: median (min-max) over the rounds."""
    rows = [(k, m["paired_vs_torch_compile"]) for k, m in sorted(r["modes"].items(), key=lambda km: _order(km[0]))
            if "paired_vs_torch_compile" in m and k != "torch-compile"]
    if not rows:
        return ""
    return ("\nTime over torch.compile's in the same round, median (min-max) of the rounds: " + "; ".join(
        f"{_label(k, r)} {p['median']:.2f} ({p['min']:.2f}-{p['max']:.2f})" for k, p in rows) + ".")


def _render_run(r: dict) -> str:
    """One interleaved run (a ``latency_<machine>_run-<label>_<date>.json``)."""
    lines = ["| mode | p50 (s) | p90 (s) | min (s) | ratio to the plain export on ORT (p50) | cold start (s) | "
             "peak RSS (MB) | mean / max diff vs ORT fp32 (px) |", "|---|---|---|---|---|---|---|---|"]
    for kind in sorted(r["modes"], key=_order):
        m = r["modes"][kind]
        lines.append(f"| {_label(kind, r)} | {m['p50']:.3f} | {m['p90']:.3f} | {m['min']:.3f} | "
                     f"{m['ratio_to_ort_fp32']:.2f} | {m['cold_start_s']:.1f} | {m['peak_rss_mb']:.0f} | {_dev(m)} |")
    for kind, why in sorted(r.get("not_run", {}).items(), key=lambda kv: _order(kv[0])):
        lines.append(f"| {LABELS.get(mode_key(kind), kind)} | not run | | | | | | {why} |")
    compiled = [(k, m["compile_s"]) for k, m in sorted(r["modes"].items(), key=lambda km: _order(km[0]))
                if "compile_s" in m]
    if compiled:
        lines.append("\nCompile time, not in p50 or cold start: " + "; ".join(
            f"{LABELS.get(mode_key(k), k)} {s:.1f} s" for k, s in compiled) +
            " (the first call(s), which trace and compile from a fresh inductor cache, each with its run; "
            "cold start is load + the first compiled call).")
    if paired := _paired_line(r):
        lines.append(paired)
    mach = r["machine"]
    lines.append(f"\nRun {r['label']!r}: {r['threads']} threads, input {r['input']}, {r['pair']}, p50/p90 of "
                 f"{r['runs']} interleaved rounds (mode order rotated each round); {mach['cpu']}, onnxruntime "
                 f"{mach['onnxruntime']}, openvino {mach.get('openvino')}, {mach['date'][:10]}. "
                 f"Command: `{r['command']}`")
    return "\n".join(lines)


def render_table(paths) -> str:
    """Markdown from latency_*.json files: one table per interleaved run file, and one table of the
    older per-backend files of one run (README's latency tables)."""
    runs, rows = [], {}
    for p in sorted(paths):
        r = json.loads(Path(p).read_text())
        if "modes" in r:
            runs.append(r)
        else:
            rows[r["backend"]] = r
    parts = [_render_run(r) for r in runs]
    if rows:
        lines = ["| backend | p50 (s) | p90 (s) | ratio to ORT fp32 | mean / max diff vs ORT fp32 (px) | peak RSS (MB) |",
                 "|---|---|---|---|---|---|"]
        for kind in sorted(rows, key=_order):
            r = rows[kind]
            lines.append(f"| {LABELS.get(mode_key(kind), kind)} | {r['p50']:.3f} | {r['p90']:.3f} | "
                         f"{r['ratio_to_ort_fp32']:.2f} | {_dev(r)} | {r['peak_rss_mb']:.0f} |")
        any_row = next(iter(rows.values()))
        m = any_row["machine"]
        lines.append(f"\n{any_row['threads']} threads, input {any_row['input']}, {any_row['pair']}; {m['cpu']}, "
                     f"onnxruntime {m['onnxruntime']}, openvino {m.get('openvino')}, {m['date'][:10]}. Command: `{any_row['command']}`")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


def _models(args, tmp: Path) -> tuple[dict[str, str], dict[str, str], int]:
    """mode -> model file for the modes this machine can run; mode -> why not for the others; fused op count."""
    import onnx

    from export.optimize import fuse_contrib_ops, fuse_encoder_attention, fuse_gelu, fuse_skip_layernorm

    models, not_run = {"onnx-fp32-plain": args.model}, {}
    fused, n = fuse_contrib_ops(onnx.load(args.model))
    onnx.save(fused, tmp / "fp32_mha.onnx")
    models["onnx-fp32"] = str(tmp / "fp32_mha.onnx")
    no_lookup, _ = fuse_gelu(fuse_encoder_attention(onnx.load(args.model))[0])  # the default less the lookups
    onnx.save(no_lookup, tmp / "fp32_no_lookup.onnx")
    models["onnx-fp32-no-lookup"] = str(tmp / "fp32_no_lookup.onnx")
    skipln, _ = fuse_skip_layernorm(fuse_contrib_ops(onnx.load(args.model))[0])  # not in the default export
    onnx.save(skipln, tmp / "fp32_skipln.onnx")
    models["onnx-fp32-skipln"] = str(tmp / "fp32_skipln.onnx")
    if args.int8:
        models[f"{args.int8_name}-plain"] = args.int8
        fused8, _ = fuse_contrib_ops(onnx.load(args.int8))
        onnx.save(fused8, tmp / "int8_mha.onnx")
        models[args.int8_name] = str(tmp / "int8_mha.onnx")
    from dtd_runtime.backends.openvino import import_openvino, native_bf16, openvino_version

    if openvino_version():  # optional extra [openvino]
        from dtd_runtime.model.contract import ENCODER_OUTPUTS

        models["openvino-fp32"] = models["onnx-fp32"]
        if args.ov_int8:
            models["openvino-nncf-int8"] = args.ov_int8
        core = import_openvino().Core()
        if not native_bf16(core):
            caps = list(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
            why = (f"no native bf16 on this CPU (OpenVINO capabilities {caps}): the bf16 hint compiles to f32, "
                   "the runtime refuses the mode")
            not_run.update({"openvino-bf16": why, "openvino-bf16-encoder": why} | ({"openvino-nncf-int8-bf16": why} if args.ov_int8 else {}))
        else:
            models["openvino-bf16"] = models["onnx-fp32"]
            if args.ov_int8:
                models["openvino-nncf-int8-bf16"] = args.ov_int8
            if set(ENCODER_OUTPUTS) <= {o for node in fused.graph.node for o in node.output}:
                models["openvino-bf16-encoder"] = models["onnx-fp32"]
            else:
                not_run["openvino-bf16-encoder"] = f"{args.model} does not name {ENCODER_OUTPUTS}"
            models["torch-bf16"] = ""
    else:
        not_run["openvino-fp32"] = "openvino not installed"
    if "torch-bf16" not in models:
        not_run["torch-bf16"] = "no native bf16 on this CPU (autocast would emulate it)"
    models.update({"torch-fp32": "", "sgbm": ""})
    if why := compiler_missing():
        not_run["torch-compile"] = why
    else:
        models["torch-compile"] = ""
    return models, not_run, n


def paired_ratio(times, reference) -> dict[str, float]:
    """Round r's time over the reference's in round r: median, min and max over the rounds."""
    per_round = np.asarray(times, float) / np.asarray(reference, float)
    return {"median": float(np.median(per_round)), "min": float(per_round.min()), "max": float(per_round.max())}


def model_size(path: str) -> tuple[int, int]:
    """(H, W) of the model's first input, which the exports bake in."""
    import onnx

    dims = onnx.load(path, load_external_data=False).graph.input[0].type.tensor_type.shape.dim
    return dims[2].dim_value, dims[3].dim_value


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="fp32 ONNX export, dtd-export --no-fuse-attention (the baseline)")
    p.add_argument("--int8", help="int8 ONNX export of the same (dtd-export --no-fuse-attention --quantize int8)")
    p.add_argument("--int8-name", default="onnx-int8", metavar="MODE",
                   help="the fast contract's name of the --int8 file's mode (default onnx-int8; e.g. onnx-int8-rr for "
                        "dtd-export --int8-reduce-range), so that the CPU class's speed order can name it")
    p.add_argument("--ov-int8", help="static int8 file for OpenVINO (dtd-export --quantize nncf-int8)")
    p.add_argument("--dino", default=str(REFERENCE / "dino_vits8_random_fp16.pth"))
    p.add_argument("--checkpoint", default=str(REFERENCE / "dtd_head_random.pth"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=5, help="timed rounds (every mode once per round)")
    p.add_argument("--warmup", type=int, default=1, help="untimed rounds after the first (cold-start) call")
    p.add_argument("--modes", default="", help="comma-separated modes to run (default: all this machine runs); "
                                               "the baseline onnx-fp32-plain always runs")
    p.add_argument("--skip", default="", help="comma-separated modes to skip")
    p.add_argument("--label", default="all", help="run name in the result file name")
    p.add_argument("--out", default=str(HERE / "results"))
    p.add_argument("--serve", nargs=6, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.serve:
        w = args.serve
        serve(w[0], w[1], int(w[2]), w[3], w[4] or None, w[5] or None)
        return 0

    from dtd_runtime.bench.latency import Timing, machine_info, machine_slug

    height, width = model_size(args.model)
    feeds = reference_feeds(height, width)
    left, right = feeds["left"], feeds["right"]
    tmp = Path(tempfile.mkdtemp(prefix="dtd-latency-"))
    pair_file = tmp / "pair.npz"
    np.savez(pair_file, left=left, right=right)
    models, not_run, n = _models(args, tmp)
    wanted = set(filter(None, args.modes.split(","))) or set(models)
    skip = set(filter(None, args.skip.split(",")))
    kinds = [k for k in models if k == "onnx-fp32-plain" or (k in wanted and k not in skip)]
    workers, info = {}, {}
    try:
        for kind in kinds:  # one at a time, so each cold start has the machine to itself
            print(f"loading {kind} ...", file=sys.stderr, flush=True)
            workers[kind] = Worker([sys.executable, str(Path(__file__).resolve()), "--model", args.model, "--serve",
                                    kind, models[kind], str(args.threads), str(pair_file), args.dino, args.checkpoint],
                                   args.threads, {"TORCHINDUCTOR_CACHE_DIR": str(tmp / "inductor")})  # a cold compile
            reply = workers[kind].ask()
            if "not_run" in reply:  # torch-compile when compiling fails
                not_run[kind] = reply["not_run"]
                workers.pop(kind).close()
                continue
            info[kind] = {**reply, "times": []}
        kinds = [k for k in kinds if k in workers]
        for r in range(args.warmup + args.runs):
            order = kinds[r % len(kinds):] + kinds[:r % len(kinds)]  # rotate: no mode always runs first
            for kind in order:
                t = workers[kind].ask("run")["t"]
                if r >= args.warmup:
                    info[kind]["times"].append(t)
            print(f"round {r + 1}: " + ", ".join(f"{k} {info[k]['times'][-1]:.2f}" if r >= args.warmup else k
                                                  for k in kinds), file=sys.stderr, flush=True)
        results = {}
        for kind in kinds:
            rss = workers[kind].ask(f"save {tmp / kind}")["peak_rss_mb"]
            results[kind] = {**asdict(Timing.of(info[kind]["times"])), "times": info[kind]["times"],
                             "peak_rss_mb": rss, "cold_start_s": info[kind]["cold_start_s"],
                             "load_s": info[kind]["load_s"], "_disp": np.load(tmp / f"{kind}.npy")}
            if "compile_s" in info[kind]:
                results[kind]["compile_s"] = info[kind]["compile_s"]
    finally:
        for w in workers.values():
            w.close()
    base = results["onnx-fp32-plain"]
    ref_disp = base["_disp"]
    for kind, r in results.items():
        r["ratio_to_ort_fp32"] = r["p50"] / base["p50"]
        if "torch-compile" in results:  # round by round: a slow stretch of the machine hits both alike
            r["paired_vs_torch_compile"] = paired_ratio(r["times"], results["torch-compile"]["times"])
        d = r.pop("_disp").reshape(ref_disp.shape)
        if kind != "sgbm":
            diff = np.abs(d - ref_disp)
            r["vs_ort_fp32_mean_px"] = float(diff.mean())
            r["vs_ort_fp32_max_px"] = float(diff.max())
            r["vs_ort_fp32_share_gt_1px"] = float((diff > 1).mean())
    record = {"machine": machine_info(), "label": args.label, "threads": args.threads, "input": f"1x3x{height}x{width}",
              "pair": "recorded oxford_night_00094 (dtd_reference.npz)"
              if (REFERENCE / "dtd_reference.npz").is_file() and (height, width) == (192, 320) else "synthetic",
              "runs": args.runs, "warmup": args.warmup, "fused_ops": n, "baseline": "onnx-fp32-plain",
              "baseline_p50": base["p50"], "command": "python benchmarks/latency.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "modes": results, "not_run": not_run}
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"latency_{machine_slug()}_run-{args.label}_{date.today().isoformat()}.json"
    path.write_text(json.dumps(record, indent=2) + "\n")
    print(_render_run(record))
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
