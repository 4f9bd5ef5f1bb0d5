"""Wall-clock time of a DTD export's encoder and head, each compiled alone, per OpenVINO precision.

    python -m benchmarks.split_timing MODEL.onnx [--threads 2] [--runs 5] [--precisions f32 bf16] [--json OUT]

The file is cut at the tensors ``encoder_coarse`` / ``encoder_fine`` that dtd-export names
(:func:`dtd_runtime.backends.openvino.split_at_encoder`, what ``precision="bf16-encoder"`` runs):
the encoder (the ViT, both views) and the head (projection, mask, transformers, matching,
propagation, refinement, upsampling). Each part and the whole graph are compiled with each
inference precision hint (``f32``; ``bf16`` only where OpenVINO reports native bf16) and timed
interleaved: per round, every configuration once, ``--runs`` rounds after one warm-up round;
the p50 per configuration. Unlike OpenVINO's per-node counters (``benchmarks/profile/stages.py``), which
summed to 2.9x the whole graph's wall time on the AVX2 AMD EPYC (benchmarks/README.md), these are
wall-clock seconds of one ``infer`` call, so they add up: encoder + head against the whole graph
is in the output.
Inputs: uniform random images in [0, 1] (seed 0); the head gets the f32 encoder's features.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("benchmarks.split_timing")


def _inputs(model) -> dict[str, np.ndarray]:
    """``left`` / ``right`` of the graph's static input shape, uniform in [0, 1] (seed 0)."""
    rng = np.random.default_rng(0)
    feeds = {}
    for port in model.inputs:
        shape = [d.get_length() for d in port.get_partial_shape()]
        feeds[next(iter(port.get_names()))] = rng.random(shape, dtype=np.float32)  # [1, 3, H, W]
    return feeds


def time_parts(path: str | Path, *, threads: int = 2, runs: int = 5,
               precisions: tuple[str, ...] = ("f32", "bf16")) -> dict:
    """p50 seconds of ``encoder``, ``head`` and ``whole`` per precision hint, and their sums.

    Returns ``{"parts": {hint: {"encoder": s, "head": s, "whole": s, "encoder_plus_head": s}},
    "samples": {hint: {part: [s, ...]}}, "skipped": {hint: why}}``. A ``bf16`` hint on a CPU
    without native bf16 is skipped (OpenVINO would run it as f32).
    """
    from dtd_runtime.backends.openvino import (ENCODER_OUTPUTS, compile_config, import_openvino, native_bf16,
                                               split_at_encoder)
    from dtd_runtime.errors import UsageError

    if runs < 1:
        raise UsageError(f"runs must be >= 1, got {runs}")
    ov = import_openvino()
    core = ov.Core()
    skipped = {}
    hints = []
    for hint in precisions:
        if hint not in ("f32", "bf16"):
            raise UsageError(f"precision hint {hint!r}, expected 'f32' or 'bf16'")
        if hint == "bf16" and not native_bf16(core):
            skipped[hint] = "no native bf16 on this CPU: OpenVINO would compile it to f32"
            continue
        hints.append(hint)
    whole_model = core.read_model(str(path))
    feeds = _inputs(whole_model)
    encoder, head = split_at_encoder(ov, core, Path(path))
    requests = {}
    for hint in hints:
        cfg = compile_config(hint, threads)
        for part, model in (("encoder", encoder), ("head", head), ("whole", whole_model)):
            requests[(hint, part)] = core.compile_model(model, "CPU", cfg).create_infer_request()
    req = requests.get(("f32", "encoder"))  # the head's input features come from the f32 encoder
    if req is None:
        req = core.compile_model(encoder, "CPU", compile_config("f32", threads)).create_infer_request()
    req.infer(feeds)
    features = {name: np.array(req.get_tensor(name).data, copy=True) for name in ENCODER_OUTPUTS}
    part_feeds = {"encoder": feeds, "head": {**feeds, **features}, "whole": feeds}
    samples = {key: [] for key in requests}
    for round_ in range(runs + 1):  # round 0 warms up
        for (hint, part), request in requests.items():
            t0 = time.perf_counter()
            request.infer(part_feeds[part])
            dt = time.perf_counter() - t0
            if round_:
                samples[(hint, part)].append(dt)
        log.info("round %d of %d done", round_, runs)
    parts = {}
    for hint in hints:
        p50 = {part: statistics.median(samples[(hint, part)]) for part in ("encoder", "head", "whole")}
        p50["encoder_plus_head"] = p50["encoder"] + p50["head"]
        parts[hint] = p50
    return {"parts": parts, "samples": {h: {p: samples[(h, p)] for p in ("encoder", "head", "whole")} for h in hints},
            "skipped": skipped}


def render(result: dict) -> str:
    lines = ["| precision hint | encoder (s) | head (s) | encoder + head (s) | whole graph (s) |",
             "|---|---|---|---|---|"]
    for hint, p in result["parts"].items():
        lines.append(f"| {hint} | {p['encoder']:.3f} | {p['head']:.3f} | {p['encoder_plus_head']:.3f} | "
                     f"{p['whole']:.3f} |")
    for hint, why in result["skipped"].items():
        lines.append(f"| {hint} | not run: {why} | | | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", help="fp32 ONNX export of dtd-export (it names the encoder outputs)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=5, help="timed rounds after one warm-up round")
    p.add_argument("--precisions", nargs="+", default=["f32", "bf16"], help="OpenVINO inference precision hints")
    p.add_argument("--json", type=Path, help="output (default benchmarks/results/split_timing_<machine>_<date>.json)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    from benchmarks.results_file import write_record
    from dtd_runtime.bench.latency import machine_info

    result = time_parts(args.model, threads=args.threads, runs=args.runs, precisions=tuple(args.precisions))
    record = {"benchmark": "split_timing", "machine": machine_info(), "model": str(args.model),
              "threads": args.threads, "runs": args.runs, **result,
              "command": "python -m benchmarks.split_timing " + " ".join(sys.argv[1:] if argv is None else argv)}
    print(render(result))
    write_record(record, "split_timing", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
