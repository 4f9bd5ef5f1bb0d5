"""int8 / bf16 vs fp32 disparity deviation of the exported DTD model on the real pairs in ../shared/data/stereo.

Exports (or takes) the fp32 model with the reference fixture weights at 192x320, quantizes it
(``--variants``: dynamic and static QDQ calibrated on every other case, encoder or all MatMuls, or
those of the encoder's late blocks or MLPs; dynamic with the options of :func:`parse_variant`) or
runs the same file on OpenVINO (``openvino:fp32``, ``openvino:bf16``; extra ``[openvino]``), and
measures fp32's own sensitivity (``noise:0.5``: inputs + uniform noise of +-0.5/255), runs each
on all real pairs (resized to 192x320) and reports the mean abs disparity difference (input
pixels) and the share of pixels off by more than 1 px, per case and overall, plus the median
onnxruntime time per pair (2 threads; times drift on shared machines, compare within one run).

Run from the repository root:

    python -m benchmarks.standin.int8_deviation [--fp32 model.onnx] [--variants dynamic:encoder,static:all,openvino:bf16]
    python -m benchmarks.standin.int8_deviation --fp32 standin.onnx --weights standin \
        --task-data HELD_BACK_DIR --task-data ../shared/data/stereo --variants dynamic:encoder,openvino:bf16
    python -m benchmarks.standin.int8_deviation --fp32 standin.onnx --nncf standin.nncf_int8.onnx --variants nncf:openvino ...
    python -m benchmarks.standin.int8_deviation --fp32 standin.onnx --weights standin --task-data HELD_BACK_DIR \
        --variants dynamic:encoder,dynamic:encoder+rr,dynamic:encoder+rr+pc,dynamic:encoder+u8,dynamic:encoder-late+rr,dynamic:mlp+rr

With ``--task-data`` (folders of cases with GT) each mode also gets its task error (EPE, bad-1,
bad-3 against GT, :func:`task_errors`) and its change against fp32, beside the deviation: with a
trained model (the stand-in) that is the accuracy that matters, not the deviation. Each case is fed
to the network as ``StereoDepth.predict`` feeds it and scored as ``dtd-eval`` scores it, so the
figures are what the runtime gives (a test holds them equal to :func:`dtd_runtime.evaluation.evaluate`).

Results: benchmarks/results/int8_deviation_<machine>_<date>.json.

The package's fast-mode contract table (:mod:`dtd_runtime.fast`, ``dtd_runtime/fast/fast_contract.json``,
measured on the stand-in) is written from such results and from latency files (speed order per CPU
class) with :mod:`dtd_runtime.bench.contract`, which ``dtd-bench --contract`` uses for your model:

    python -m benchmarks.standin.int8_deviation ... --task-data ... --write-contract dtd_runtime/fast/fast_contract.json \
        --contract-from OLDER.json --latency "amx=benchmarks/results/latency_intel-*_2026-12-14.json"
    python -m benchmarks.standin.int8_deviation --contract-only --contract-from A.json [--contract-from B.json] \
        --latency CLASS=GLOB --write-contract OUT.json

A mode's figures come from the first results file that has it (this run's first); ``--latency``
orders the modes of one CPU class by their p50 in those files (one run of benchmarks/latency.py);
classes without a measurement get an order marked "assumed" (:func:`assumed_orders`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import tempfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from dtd_runtime.bench.contract import (build_contract, contract_markdown, file_quantization, latency_files,
                                        write_contract as write_table)
from dtd_runtime.bench.latency import machine_slug
from dtd_runtime.errors import UsageError

REPO = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("DTD_SHARED", REPO.parent / "shared"))

log = logging.getLogger("benchmarks.standin.int8_deviation")


def time_session(session, left, right, runs: int) -> float:
    """Median seconds of ``runs`` onnxruntime calls after one warm-up."""
    from dtd_runtime.bench.latency import time_calls
    from export.onnx_export import run_session

    return time_calls(lambda: run_session(session, left, right), runs=runs, warmup=1).p50


#: +TAG of a dynamic variant -> the export.quantize.DynamicOptions field it sets, in mode-name order
OPTION_TAGS = {"rr": ("reduce_range", True), "pc": ("per_channel", True), "u8": ("weight_type", "u8")}
#: scope -> its part of the mode name of a dynamic variant with options or a scope added with them
SCOPE_TAGS = {"encoder": "", "encoder-late": "-late", "mlp": "-mlp", "all": "-dynamic-all"}


@dataclass(frozen=True)
class Int8Variant:
    """One ``--variants`` entry quantized with export.quantize: ``key`` names it in the results (and,
    through :func:`dtd_runtime.bench.contract.mode_name`, in the contract table)."""

    mode: str  # "dynamic" or "static"
    scope: str  # one of export.quantize.SCOPES
    options: dict  # export.quantize.DynamicOptions keyword arguments ({} for the defaults)
    key: str


def parse_variant(mode: str, spec: str) -> Int8Variant:
    """``dynamic:SCOPE[+rr][+pc][+u8]`` or ``static:SCOPE`` (SCOPE encoder|all|encoder-late|mlp; rr:
    7-bit weights, pc: per-channel weight scales, u8: u8u8) -> the variant; UsageError naming a bad part.

    The variants that existed before the options keep their results keys (``int8_dynamic_encoder``,
    the contract's ``onnx-int8``; ``int8_dynamic_all``, ``int8_static_<scope>``); the others are keyed by
    their mode name, ``onnx-int8`` + the scope's tag + ``-TAG`` per option in the order rr, pc, u8:
    ``dynamic:encoder+rr+pc`` is ``onnx-int8-rr-pc``, ``dynamic:mlp+rr`` is ``onnx-int8-mlp-rr``."""
    scope, *tags = spec.split("+")
    if mode not in ("dynamic", "static"):
        raise UsageError(f"variant {mode}:{spec}: mode {mode!r}, expected dynamic, static, openvino, nncf or noise")
    if scope not in SCOPE_TAGS:
        raise UsageError(f"variant {mode}:{spec}: scope {scope!r}, expected one of {', '.join(SCOPE_TAGS)}")
    bad = [t for t in tags if t not in OPTION_TAGS or tags.count(t) > 1]
    if bad:
        raise UsageError(f"variant {mode}:{spec}: option {bad[0]!r} unknown or repeated, expected "
                         f"+{', +'.join(OPTION_TAGS)} once each")
    if tags and mode != "dynamic":
        raise UsageError(f"variant {mode}:{spec}: +{tags[0]} is an option of dynamic int8 only")
    tags = [t for t in OPTION_TAGS if t in tags]
    if mode == "static" or (not tags and scope in ("encoder", "all")):
        key = f"int8_{mode}_{scope}"
    else:
        key = "onnx-int8" + SCOPE_TAGS[scope] + "".join(f"-{t}" for t in tags)
    return Int8Variant(mode=mode, scope=scope, options=dict(OPTION_TAGS[t] for t in tags), key=key)


class OpenVinoSession:
    """An OpenVinoBackend behind onnxruntime's ``run(output_names, feeds)`` (outputs in OUTPUT_NAMES order)."""

    def __init__(self, path: Path, threads: int, precision: str) -> None:
        from dtd_runtime.backends.openvino import OpenVinoBackend

        self.backend = OpenVinoBackend(path, threads=threads, precision=precision)

    def run(self, output_names, feeds):
        from dtd_runtime.model.contract import OUTPUT_NAMES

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


def load_gt_cases(folder: Path, height: int, width: int) -> list[tuple]:
    """The cases of ``folder`` that have a disparity GT, fed to the network as
    :meth:`dtd_runtime.stereo.StereoDepth.predict` feeds it inside :func:`dtd_runtime.evaluation.evaluate`
    (the case's crop, float RGB, the runtime's resize): (name, left, right (1, 3, height, width),
    GT disparity px at the GT resolution, (w, h) of the image). So the contract's task figures are
    what ``dtd-eval`` and the mode table measure for the same mode."""
    from dtd_runtime.backends.base import network_feeds
    from dtd_runtime.evaluation.datasets import discover, load_gt_maps
    from dtd_runtime.evaluation.evaluate import read_pair
    from dtd_runtime.io.image import pair_float_rgb
    from dtd_runtime.stereo import network_input

    out = []
    for case in discover(folder).cases:
        _, disparity = load_gt_maps(case)
        if disparity is None:
            continue
        left, right = read_pair(case)  # [h, w, 3] RGB as stored
        left_f, right_f = pair_float_rgb(left, right)  # [h, w, 3] float RGB
        feeds = network_feeds(network_input(left_f, (width, height)), network_input(right_f, (width, height)))
        out.append((f"{folder.name}/{case.name}", feeds["left"], feeds["right"], disparity,
                    (left.shape[1], left.shape[0])))
    return out


def task_errors(session, cases) -> dict:
    """EPE (px), bad-1 and bad-3 (%) of ``session`` against the GT of ``cases`` (:func:`load_gt_cases`),
    its disparity taken to the image as StereoDepth.predict does and then to the GT resolution as
    :func:`dtd_runtime.evaluation.evaluate` does, over each case's GT pixels with disparity > 0, the
    same pixels for every session; ``mean`` averages the cases alike."""
    from dtd_runtime.backends.base import network_outputs
    from dtd_runtime.evaluation.metrics import disparity_at, score_disparity
    from dtd_runtime.stereo import image_disparity
    from export.onnx_export import run_session

    per_case = {}
    for name, left, right, gt, size in cases:
        out = run_session(session, left, right)
        disp_n, valid_n, _ = network_outputs(Path(name), out["disparity"], out["mask"], *left.shape[2:])  # [h, w] px
        disparity, _ = image_disparity(disp_n, valid_n, size)  # [H, W] px of the image width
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


# ---------------------------------------------------------------- the fast mode's contract table
#: the note of the package's table (dtd_runtime/fast/fast_contract.json), measured on the stand-in
STANDIN_NOTE = ("Figures: the stand-in model (a measuring instrument, not a model for users). Measure your own model "
                "with dtd-bench --contract OUT.json --model M.onnx --data HELD_BACK and pass the file "
                "(StereoDepth(fast_contract=...), --fast-contract).")


def nncf_quantization(path: Path) -> dict:
    """What the fast mode requires of a ``.nncf_int8.onnx`` file (:func:`dtd_runtime.bench.contract.file_quantization`)."""
    return file_quantization(path)


def write_contract(out: Path, results: list[tuple[str, dict]], latency_args: list[str]) -> dict:
    """Build the stand-in's table from results and latency files, check it parses, write it, print it."""
    table = build_contract(results, latency_files(latency_args), note=STANDIN_NOTE)
    write_table(out, table)
    for name, m in table["modes"].items():
        print(f"contract {name}: {'passes' if m['passes'] else 'FAILS'} ({m['verdict']}; {m['measurement']})")
    for cls, o in table["speed_order"].items():
        print(f"speed order {cls} ({o['basis']}): {' > '.join(o['order'])}")
    print(f"wrote {out}")
    print(contract_markdown(table))
    return table


def _rel(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fp32", type=Path, help="exported fp32 model (default: export the fixture weights)")
    parser.add_argument("--variants", default="dynamic:encoder,dynamic:all,static:encoder",
                        help="comma-separated mode:scope list (mode dynamic|static, scope encoder|all|encoder-late|"
                             "mlp, dynamic with options +rr (7-bit weights), +pc (per-channel), +u8 (u8u8), e.g. "
                             "dynamic:encoder+rr+pc; or openvino:fp32|bf16, or noise:A for fp32 on inputs + uniform "
                             "noise of +-A/255)")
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
    parser.add_argument("--nncf", type=Path, metavar="INT8.onnx",
                        help="NNCF int8 file (dtd-export --quantize nncf-int8) for the variants nncf:openvino, nncf:openvino-bf16 (int8 + bf16 hint) / nncf:onnx")
    parser.add_argument("--write-contract", type=Path, metavar="OUT.json",
                        help="also write the fast mode's contract table (dtd_runtime/fast_contract.json's format)")
    parser.add_argument("--contract-from", type=Path, action="append", default=[], metavar="RESULTS.json",
                        help="earlier results for the contract's modes this run lacks (repeatable; earlier wins)")
    parser.add_argument("--latency", action="append", default=[], metavar="CLASS=GLOB",
                        help="benchmarks/latency.py files of one run on a CPU of that class (amx, avx2, ...): "
                             "the class's speed order")
    parser.add_argument("--contract-only", action="store_true",
                        help="measure nothing: write the contract from --contract-from and --latency")
    args = parser.parse_args(argv)
    if args.contract_only:
        if not args.write_contract or not args.contract_from:
            parser.error("--contract-only needs --write-contract OUT and --contract-from RESULTS")
        write_contract(args.write_contract, [(_rel(f), json.loads(f.read_text())) for f in args.contract_from],
                       args.latency)
        return 0
    variants = [tuple(v.split(":", 1)) if ":" in v else (v, "") for v in args.variants.split(",")]
    try:
        int8_variants = {v: parse_variant(*v) for v in variants if v[0] not in ("nncf", "openvino", "noise")}
    except UsageError as exc:
        parser.error(str(exc))
    keys = [v.key for v in int8_variants.values()]
    if len(set(keys)) != len(keys):
        parser.error(f"--variants {args.variants!r} names one int8 variant twice ({', '.join(keys)})")
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(name)s: %(message)s")
    for name in ("export", "benchmarks"):
        logging.getLogger(name).setLevel(logging.INFO)

    import onnxruntime
    import torch

    import export
    from dtd_runtime import __version__
    from export.config import DTDConfig
    from export.onnx_export import export_onnx, ort_session
    from export.quantize import DynamicOptions, load_pairs, measure_deviation, quantize_int8

    torch.set_num_threads(args.threads)
    work_ctx = tempfile.TemporaryDirectory(prefix="dtd-int8-")
    work = args.keep or Path(work_ctx.name)
    work.mkdir(parents=True, exist_ok=True)
    result: dict = {"machine": machine_slug(), "cpu_count": os.cpu_count(), "threads": args.threads,
                    "onnxruntime": onnxruntime.__version__, "torch": torch.__version__, "package": __version__,
                    "date": datetime.now(timezone.utc).replace(microsecond=0).isoformat(),
                    "input": f"{args.size[0]}x{args.size[1]}", "weights": args.weights,
                    "command": "python -m benchmarks.standin.int8_deviation " + " ".join(sys.argv[1:] if argv is None else argv)}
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
    sessions = {"fp32": ort_session(fp32, args.threads)}
    result["models"] = {"fp32": {"size_bytes": fp32.stat().st_size}}
    for mode, scope in variants:
        if mode == "nncf":  # a given NNCF int8 file (export.nncf_quantize) on onnxruntime or OpenVINO
            if args.nncf is None or scope not in ("openvino", "openvino-bf16", "onnx"):
                parser.error("variant nncf:openvino|openvino-bf16|onnx needs --nncf FILE")
            key = f"nncf_{scope}"
            sessions[key] = (ort_session(args.nncf, args.threads) if scope == "onnx" else
                             OpenVinoSession(args.nncf, args.threads, "bf16" if scope == "openvino-bf16" else "fp32"))
            dev = measure_deviation(sessions["fp32"], sessions[key], pairs, data=str(args.stereo))
            dev["held_out_mean_abs_px"] = float(np.mean([dev["per_case"][n]["mean_abs_px"] for n in held_out]))
            result["models"][key] = {"size_bytes": args.nncf.stat().st_size, "deviation": dev, "file": str(args.nncf),
                                     "quantization": nncf_quantization(args.nncf)}
            print(f"{key}: mean abs diff {dev['mean_abs_px']:.4f} px, share > 1 px {100 * dev['share_gt_1px']:.3f}%, "
                  f"max {dev['max_abs_px']:.3f} px over {dev['pairs']} pairs")
            continue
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
        variant = int8_variants[(mode, scope)]
        key = variant.key
        path = work / f"dtd_{key}.onnx"
        rep = quantize_int8(fp32, path, eval_pairs=pairs, calibration_images=calibration if mode == "static" else None,
                            calibration_limit=None, scope=variant.scope, options=DynamicOptions(**variant.options))
        dev = rep.deviation
        dev["held_out_mean_abs_px"] = float(np.mean([dev["per_case"][n]["mean_abs_px"] for n in held_out]))
        result["models"][key] = {"size_bytes": rep.size_bytes, "quantize_seconds": rep.seconds,
                                 "deviation": dev, "quantization": file_quantization(path)}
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
    from dtd_runtime.io.files import write_bytes_atomic

    write_bytes_atomic(out, (json.dumps(result, indent=2, sort_keys=True) + "\n").encode())
    print(f"wrote {out}")
    if args.write_contract:
        write_contract(args.write_contract, [(_rel(out), result)] + [(_rel(f), json.loads(f.read_text()))
                                                                     for f in args.contract_from], args.latency)
    work_ctx.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
