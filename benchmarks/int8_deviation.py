"""int8 / bf16 vs fp32 disparity deviation of the exported DTD model on the real pairs in ../shared/data/stereo.

Exports (or takes) the fp32 model with the reference fixture weights at 192x320, quantizes it
(``--variants``: dynamic and static QDQ calibrated on every other case, encoder or all MatMuls) or
runs the same file on OpenVINO (``openvino:fp32``, ``openvino:bf16``; extra ``[openvino]``), and
measures fp32's own sensitivity (``noise:0.5``: inputs + uniform noise of +-0.5/255), runs each
on all real pairs (resized to 192x320) and reports the mean abs disparity difference (input
pixels) and the share of pixels off by more than 1 px, per case and overall, plus the median
onnxruntime time per pair (2 threads; times drift on shared machines, compare within one run).

Run from the repository root:

    python -m benchmarks.int8_deviation [--fp32 model.onnx] [--variants dynamic:encoder,static:all,openvino:bf16]
    python -m benchmarks.int8_deviation --fp32 standin.onnx --weights standin \
        --task-data HELD_BACK_DIR --task-data ../shared/data/stereo --variants dynamic:encoder,openvino:bf16

With ``--task-data`` (folders of cases with GT) each mode also gets its task error (EPE, bad-1,
bad-3 against GT, :func:`task_errors`) and its change against fp32, beside the deviation: with a
trained model (the stand-in) that is the accuracy that matters, not the deviation.

Results: benchmarks/results/int8_deviation_<machine>_<date>.json.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from dtd_runtime.bench import machine_slug

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DTD_SHARED", REPO.parent / "shared"))

log = logging.getLogger("benchmarks.int8_deviation")


def time_session(session, left, right, runs: int) -> float:
    """Median seconds of ``runs`` onnxruntime calls after one warm-up."""
    from dtd_runtime.bench import time_calls
    from export.onnx_export import run_session

    return time_calls(lambda: run_session(session, left, right), runs=runs, warmup=1).p50


class OpenVinoSession:
    """An OpenVinoBackend behind onnxruntime's ``run(output_names, feeds)`` (outputs in OUTPUT_NAMES order)."""

    def __init__(self, path: Path, threads: int, precision: str) -> None:
        from dtd_runtime.backends.openvino import OpenVinoBackend

        self.backend = OpenVinoBackend(path, threads=threads, precision=precision)

    def run(self, output_names, feeds):
        from dtd_runtime.contract import OUTPUT_NAMES

        assert list(output_names) == list(OUTPUT_NAMES)
        return self.backend.run_graph(feeds)


class NoisySession:
    """The fp32 session on inputs plus uniform noise of +-``amplitude``/255 (seeded per call order).

    The floor any approximation is judged against: how far fp32 itself moves when the images
    change by less than one 8-bit grey level.
    """

    def __init__(self, session, amplitude: float, seed: int = 0) -> None:
        self.session, self.amplitude, self.rng = session, amplitude / 255.0, np.random.default_rng(seed)

    def run(self, output_names, feeds):
        noisy = {k: (v + self.rng.uniform(-self.amplitude, self.amplitude, v.shape)).astype(np.float32)
                 for k, v in feeds.items()}
        return self.session.run(output_names, noisy)


def load_gt_cases(folder: Path, height: int, width: int) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """The cases of ``folder`` that have a disparity GT: (name, left, right (1, 3, height, width)
    as :func:`export.quantize.load_image` loads them, GT disparity px at the GT resolution)."""
    from dtd_runtime.datasets import discover, load_gt_maps
    from export.quantize import load_image

    out = []
    for case in discover(folder).cases:
        _, disparity = load_gt_maps(case)
        if disparity is not None:
            out.append((f"{folder.name}/{case.name}", load_image(case.left, height, width),
                        load_image(case.right, height, width), disparity))
    return out


def task_errors(session, cases) -> dict:
    """EPE (px), bad-1 and bad-3 (%) of ``session`` against the GT of ``cases``, at the GT resolution
    (prediction resized bilinearly and scaled to its width), over each case's GT pixels with
    disparity > 0, the same pixels for every session; ``mean`` averages the cases alike."""
    from dtd_runtime.metrics import disparity_at, score_disparity
    from export.onnx_export import run_session

    per_case = {}
    for name, left, right, gt in cases:
        disparity = run_session(session, left, right)["disparity"][0, 0]  # [h, w] px at the network width
        scores = score_disparity(gt, disparity_at(disparity, gt.shape), name=name)
        if scores is not None:
            per_case[name] = {"epe_px": float(scores[0]), "bad1_pct": float(scores[1]), "bad3_pct": float(scores[2])}
    mean = {k: float(np.mean([c[k] for c in per_case.values()])) for k in ("epe_px", "bad1_pct", "bad3_pct")}
    return {"mean": mean, "per_case": per_case}


def _task_rows(result: dict, sessions: dict, task_sets: dict) -> None:
    """Per task set: every session's task errors and their change against fp32."""
    for set_name, cases in task_sets.items():
        base = task_errors(sessions["fp32"], cases)
        result["models"]["fp32"].setdefault("task", {})[set_name] = base
        for key, sess in sessions.items():
            if key == "fp32":
                continue
            rec = task_errors(sess, cases)
            rec["change_vs_fp32"] = {"epe_px": rec["mean"]["epe_px"] - base["mean"]["epe_px"],
                                     "epe_relative": rec["mean"]["epe_px"] / base["mean"]["epe_px"] - 1.0,
                                     "bad3_points": rec["mean"]["bad3_pct"] - base["mean"]["bad3_pct"]}
            result["models"][key].setdefault("task", {})[set_name] = rec
            print(f"{key} on {set_name}: EPE {rec['mean']['epe_px']:.3f} px (fp32 {base['mean']['epe_px']:.3f}), "
                  f"bad-3 {rec['mean']['bad3_pct']:.2f}% (fp32 {base['mean']['bad3_pct']:.2f}%)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fp32", type=Path, help="exported fp32 model (default: export the fixture weights)")
    parser.add_argument("--variants", default="dynamic:encoder,dynamic:all,static:encoder",
                        help="comma-separated mode:scope list (mode dynamic|static, scope encoder|all; "
                             "or openvino:fp32|bf16, or noise:A for fp32 on inputs + uniform noise of +-A/255)")
    parser.add_argument("--stereo", type=Path, default=SHARED / "data" / "stereo")
    parser.add_argument("--reference", type=Path, default=SHARED / "reference")
    parser.add_argument("--timing-runs", type=int, default=3, help="timed runs per model (0: skip timing)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, help="JSON path (default benchmarks/results/...)")
    parser.add_argument("--keep", type=Path, help="folder to keep the models in (default: temporary)")
    parser.add_argument("--task-data", type=Path, action="append", default=[],
                        help="folder of cases with GT (repeatable): task error (EPE, bad-3) of every mode and "
                             "its change against fp32, e.g. the stand-in's held-back set and ../shared/data/stereo")
    parser.add_argument("--size", type=int, nargs=2, default=(192, 320), metavar=("H", "W"),
                        help="network input size (the --fp32 model's; default %(default)s)")
    parser.add_argument("--weights", default="reference fixtures (random, ../shared/reference)",
                        help="what --fp32 holds, for the record (e.g. 'standin')")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(name)s: %(message)s")
    for name in ("export", "benchmarks"):
        logging.getLogger(name).setLevel(logging.INFO)

    import onnxruntime
    import torch

    import export
    from dtd_runtime import __version__
    from export.config import DTDConfig
    from export.onnx_export import export_onnx, ort_session
    from export.quantize import load_pairs, measure_deviation, quantize_int8

    torch.set_num_threads(args.threads)
    work_ctx = tempfile.TemporaryDirectory(prefix="dtd-int8-")
    work = args.keep or Path(work_ctx.name)
    work.mkdir(parents=True, exist_ok=True)
    result: dict = {"machine": machine_slug(), "cpu_count": os.cpu_count(), "threads": args.threads,
                    "onnxruntime": onnxruntime.__version__, "torch": torch.__version__, "package": __version__,
                    "date": datetime.now(timezone.utc).replace(microsecond=0).isoformat(),
                    "input": f"{args.size[0]}x{args.size[1]}", "weights": args.weights}
    fp32 = args.fp32
    if fp32 is None:
        loaded = export.load_model(args.reference / "dino_vits8_random_fp16.pth",
                                   args.reference / "dtd_head_random.pth", config=DTDConfig())
        fp32 = work / "dtd_fp32.onnx"
        rep = export_onnx(loaded, fp32, height=args.size[0], width=args.size[1])
        result["fp32_export"] = {"seconds": rep.seconds, "size_bytes": rep.size_bytes, "opset": rep.opset}
    pairs = load_pairs(args.stereo, *args.size)
    names = [n for n, _, _ in pairs]
    calibration = [p for i, p in enumerate(pairs) if i % 2 == 1]
    held_out = {n for i, n in enumerate(names) if i % 2 == 0}
    result["cases"] = names
    variants = [tuple(v.split(":")) for v in args.variants.split(",")]
    sessions = {"fp32": ort_session(fp32, args.threads)}
    result["models"] = {"fp32": {"size_bytes": fp32.stat().st_size}}
    for mode, scope in variants:
        if mode in ("openvino", "noise"):
            key = f"{mode}_{scope}"
            sessions[key] = (OpenVinoSession(fp32, args.threads, scope) if mode == "openvino"
                             else NoisySession(sessions["fp32"], float(scope)))
            dev = measure_deviation(sessions["fp32"], sessions[key], pairs, data=str(args.stereo))
            dev["held_out_mean_abs_px"] = float(np.mean([dev["per_case"][n]["mean_abs_px"] for n in held_out]))
            result["models"][key] = {"size_bytes": fp32.stat().st_size, "deviation": dev}
            print(f"{key}: mean abs diff {dev['mean_abs_px']:.4f} px, share > 1 px {100 * dev['share_gt_1px']:.3f}%, "
                  f"max {dev['max_abs_px']:.3f} px over {dev['pairs']} pairs")
            continue
        key = f"int8_{mode}_{scope}"
        path = work / f"dtd_{key}.onnx"
        rep = quantize_int8(fp32, path, eval_pairs=pairs, calibration_images=calibration if mode == "static" else None,
                            calibration_limit=None, scope=scope)
        dev = rep.deviation
        dev["held_out_mean_abs_px"] = float(np.mean([dev["per_case"][n]["mean_abs_px"] for n in held_out]))
        result["models"][key] = {"size_bytes": rep.size_bytes, "quantize_seconds": rep.seconds,
                                            "deviation": dev}
        sessions[key] = ort_session(path, args.threads)
        print(f"{key}: mean abs diff {dev['mean_abs_px']:.4f} px, share > 1 px {100 * dev['share_gt_1px']:.3f}%, "
              f"max {dev['max_abs_px']:.3f} px over {dev['pairs']} pairs")
    _task_rows(result, sessions, {str(d): load_gt_cases(d, *args.size) for d in args.task_data})
    if args.timing_runs > 0:
        _, left, right = pairs[0]
        # interleave the models so drift on a shared machine hits them alike
        times: dict[str, list[float]] = {k: [] for k in sessions if not k.startswith("noise_")}
        for _ in range(args.timing_runs):
            for key in times:
                sess = sessions[key]
                times[key].append(time_session(sess, left, right, 1))
        for key, ts in times.items():
            result["models"][key]["seconds_per_pair_median"] = statistics.median(ts)
            result["models"][key]["seconds_per_pair_all"] = ts
            print(f"{key}: {statistics.median(ts):.2f} s per pair (median of {len(ts)}, {args.threads} threads)")
    # a check of measure_deviation itself: fp32 against itself is exactly 0
    assert measure_deviation(sessions["fp32"], sessions["fp32"], pairs[:1])["mean_abs_px"] == 0.0
    out = args.out or REPO / "benchmarks" / "results" / (
        f"int8_deviation_{result['machine']}_{datetime.now(timezone.utc):%Y-%m-%d}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    from dtd_runtime.io import write_bytes_atomic

    write_bytes_atomic(out, (json.dumps(result, indent=2, sort_keys=True) + "\n").encode())
    print(f"wrote {out}")
    work_ctx.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
