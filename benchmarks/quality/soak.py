"""Soak: consecutive ``StereoDepth.predict`` calls, resident memory at start and end.

    python -m benchmarks.quality.soak [--calls 500] [--warmup 20] [--out benchmarks/results/soak_<machine>_<date>.json]

Backends: SGM, and a small ONNX model: a real random-weight DTD export from
``dtd_testing/onnx_tiny.py`` (exported in a subprocess, so this process never imports torch),
else the contract-obeying toy model of ``dtd_testing/onnx_models.py``. Per backend: ``--warmup``
untimed calls, then RSS (current, ``/proc/self/statm``, :func:`dtd_runtime.bench.current_rss_mb`)
is read at the start, every 50 calls, and at the end of ``--calls`` calls on a fixed synthetic pair
(plus a few varied frames, so the allocator sees different contents); then SGM again with every other
frame a bad one (NaN, size mismatch, too small) refused with a ``DTDError``. Passes when
``(end - start) / start <= 5 %`` for every backend; exit code 1 otherwise.
"""

from __future__ import annotations

import argparse
import datetime as dt
import gc
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dtd_runtime.bench.latency import current_rss_mb, machine_info, peak_rss_mb, synthetic_pair
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import DTDError
from dtd_runtime.stereo import StereoDepth

REPO = Path(__file__).resolve().parents[2]
ONNX_TINY = REPO / "dtd_testing" / "onnx_tiny.py"
MAX_GROWTH = 0.05

_EXPORT = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("onnx_tiny", sys.argv[1])
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
print(mod.export_tiny_model(sys.argv[2]))
"""


def small_model(folder: Path) -> tuple[Path, str]:
    """(model path, description): the tiny real DTD export if its helper exists, else the toy fixture model."""
    if ONNX_TINY.is_file():
        proc = subprocess.run([sys.executable, "-c", _EXPORT, str(ONNX_TINY), str(folder)], capture_output=True,
                              text=True, cwd=REPO, timeout=600)
        if proc.returncode == 0:
            return Path(proc.stdout.strip().splitlines()[-1]), "tiny random-weight DTD export (dtd_testing/onnx_tiny.py)"
        print(f"soak: tiny DTD export failed, using the fixture model ({proc.stderr.strip()[-300:]})", file=sys.stderr)
    from dtd_testing.onnx_models import write_model

    return write_model(folder / "absdiff.onnx", 48, 96, kind="absdiff"), "absdiff fixture (dtd_testing/onnx_models.py)"


def _predict(engine: StereoDepth, left: np.ndarray, right: np.ndarray):
    try:
        return engine.predict(left, right)
    except DTDError:  # a bad frame: refused, and the stack goes on
        return None


def soak(engine: StereoDepth, frames: list[tuple[np.ndarray, np.ndarray]], calls: int, warmup: int) -> dict:
    for i in range(warmup):
        _predict(engine, *frames[i % len(frames)])
    gc.collect()
    start = current_rss_mb()
    trace = [round(start, 2)]
    latencies = []
    for i in range(calls):
        t0 = time.perf_counter()
        result = _predict(engine, *frames[i % len(frames)])
        latencies.append(time.perf_counter() - t0)
        del result
        if (i + 1) % 50 == 0:
            trace.append(round(current_rss_mb(), 2))
    gc.collect()
    end = current_rss_mb()
    growth = (end - start) / start
    return {"calls": calls, "warmup_calls": warmup, "rss_start_mb": round(start, 2), "rss_end_mb": round(end, 2),
            "growth": round(growth, 5), "rss_every_50_calls_mb": trace, "mean_latency_ms": round(1e3 * float(np.mean(latencies)), 2),
            "passed": growth <= MAX_GROWTH}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--calls", type=int, default=500)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--out", type=Path, help="JSON path (default benchmarks/results/soak_<machine>_<date>.json)")
    args = p.parse_args(argv)
    machine = platform.node() or "machine"
    date = dt.date.today().isoformat()
    out = args.out or REPO / "benchmarks" / "results" / f"soak_{machine}_{date}.json"
    calib = StereoCalibration.from_focal_baseline(500.0, 0.1)
    frames = [synthetic_pair(320, 192, disparity=d, seed=s) for s, d in enumerate((6.0, 9.0, 12.0, 4.0))]
    report = {"command": f"python -m benchmarks.quality.soak --calls {args.calls} --warmup {args.warmup}",
              "date": date, "machine": machine, "machine_info": machine_info(), "image": "320x192 RGB uint8",
              "max_growth": MAX_GROWTH, "backends": {}}
    with tempfile.TemporaryDirectory() as tmp:
        model, description = small_model(Path(tmp))
        engines = {"sgm": (StereoDepth(backend="sgm", calibration=calib), "OpenCV SGBM, default SGMParams"),
                   "onnx": (StereoDepth(model=model, calibration=calib, threads=2), description)}
        nan = np.full((192, 320, 3), np.nan, np.float32)
        bad = [frames[0], (nan, nan), frames[1], (frames[2][0], frames[2][1][:-8]), frames[3], (frames[0][0][:16], frames[0][1][:16])]
        engines["sgm_bad_frames"] = (engines["sgm"][0], "SGM, every other frame refused (NaN, size mismatch, too small)")
        for name, (engine, what) in engines.items():
            result = soak(engine, bad if name == "sgm_bad_frames" else frames, args.calls, args.warmup)
            result["model"] = what
            if name == "onnx":
                result["network_input"] = "%dx%d" % engine.network.input_size
            report["backends"][name] = result
            print(f"{name:14s} {what}: RSS {result['rss_start_mb']:.1f} -> {result['rss_end_mb']:.1f} MiB "
                  f"({100 * result['growth']:+.2f} %) over {args.calls} calls, {result['mean_latency_ms']:.1f} ms/call")
    report["peak_rss_mb"] = round(peak_rss_mb(), 1)
    report["torch_imported"] = "torch" in sys.modules
    report["passed"] = all(r["passed"] for r in report["backends"].values())
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_name("." + out.name + ".tmp")
    tmp_out.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(tmp_out, out)
    print(f"{'passed' if report['passed'] else 'FAILED'} (growth <= {100 * MAX_GROWTH:.0f} %) -> {out}")
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
