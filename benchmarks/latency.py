"""Side-by-side latency at 192x320 on N CPU threads, one run on one machine.

    python benchmarks/latency.py --model fp32.onnx [--int8 int8.onnx] [--dino W --checkpoint C]
                                 [--threads 2] [--runs 5] [--out benchmarks/results]

Each backend runs in its own subprocess (so peak RSS is its own): onnxruntime fp32, fp32 with
the encoder attention fused into com.microsoft.MultiHeadAttention and the GELUs into BiasGelu
(export/optimize.py, as the default export), that fused file on OpenVINO fp32 and bf16 (when the
``[openvino]`` extra is installed; bf16-encoder when the file names the encoder outputs), int8, int8 + the same fusions, the same weights in
torch eager fp32 and with bf16 autocast, and OpenCV SGBM. Input: the recorded Oxford night pair of ../shared/reference (or a synthetic pair).
Every time is reported with its ratio to onnxruntime fp32 measured in the same run, since
absolute times drift on shared machines; deviations are vs onnxruntime fp32 in input pixels.
Writes latency_<machine>_<backend>_<date>.json per backend and prints the markdown table
(``render_table``) that README.md shows.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import asdict
from datetime import date
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REFERENCE = HERE.parent.parent / "shared" / "reference"


def _pair(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    ref = REFERENCE / "dtd_reference.npz"
    if ref.is_file():
        z = np.load(ref)
        return z["input_left_0"], z["input_right_0"]
    rng = np.random.default_rng(0)
    return (rng.random((1, 3, height, width), dtype=np.float32), rng.random((1, 3, height, width), dtype=np.float32))


def worker(kind: str, path: str, threads: int, runs: int, warmup: int, pair_file: str, out_file: str,
           dino: str | None, checkpoint: str | None) -> None:
    """Runs in a fresh process: time one backend, save its disparity and timings."""
    import time

    from dtd_runtime.bench import peak_rss_mb

    z = np.load(pair_file)
    left, right = z["left"], z["right"]
    if kind.startswith("ort"):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        feeds = {"left": left, "right": right}
        fn = lambda: sess.run(["disparity"], feeds)[0]  # noqa: E731
    elif kind.startswith("ov"):  # the fused export on OpenVINO's CPU plugin, through the runtime's backend
        from dtd_runtime.backends.openvino import OpenVinoBackend

        net = OpenVinoBackend(path, threads=threads, precision=OV_PRECISION[kind])
        feeds = {"left": left, "right": right}
        fn = lambda: net.run_graph(feeds)[0]  # noqa: E731
    elif kind.startswith("torch"):
        import torch

        import export

        torch.set_num_threads(threads)
        model = export.load_model(dino, checkpoint).model
        lt, rt = torch.from_numpy(left), torch.from_numpy(right)

        def fn():
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=kind == "torch-bf16"):
                return model(lt, rt)["disparity"].float().numpy()
    else:  # OpenCV SGBM through the runtime, on the same 320x192 pair as uint8
        import cv2

        from dtd_runtime.stereo import StereoDepth

        cv2.setNumThreads(threads)
        engine = StereoDepth(backend="sgm")
        l8 = (left[0].transpose(1, 2, 0) * 255).round().astype(np.uint8)
        r8 = (right[0].transpose(1, 2, 0) * 255).round().astype(np.uint8)
        fn = lambda: engine.predict(l8, r8).disparity[None, None]  # noqa: E731
    for _ in range(warmup):
        out = fn()
    samples = []
    for _ in range(runs):
        t0 = time.perf_counter()
        out = fn()
        samples.append(time.perf_counter() - t0)
    np.save(out_file + ".npy", np.asarray(out, np.float32))
    Path(out_file + ".json").write_text(json.dumps({"times": samples, "peak_rss_mb": peak_rss_mb()}))


#: latency.py backend -> OpenVinoBackend precision
OV_PRECISION = {"ov-fp32": "fp32", "ov-bf16": "bf16", "ov-bf16-encoder": "bf16-encoder"}
ORDER = ["ort-fp32", "ort-fp32-mha", "ov-fp32", "ort-int8", "ort-int8-mha", "ov-bf16-encoder", "ov-bf16", "torch-fp32",
         "torch-bf16", "sgbm"]
LABELS = {"ort-fp32": "onnxruntime fp32 (plain graph)", "ort-fp32-mha": "onnxruntime fp32, fused attention + GELU",
          "ort-int8": "onnxruntime int8 (dynamic, encoder MatMuls)", "ort-int8-mha": "onnxruntime int8, fused attention + GELU",
          "ov-fp32": "OpenVINO fp32, same fused file", "ov-bf16": "OpenVINO bf16 (AMX), same fused file",
          "ov-bf16-encoder": "OpenVINO bf16 ViT + fp32 head, same fused file",
          "torch-fp32": "torch eager fp32", "torch-bf16": "torch eager bf16 autocast", "sgbm": "OpenCV SGBM (8-path)"}


def render_table(paths) -> str:
    """Markdown table from latency_*.json files of one run (README's latency table)."""
    rows = {}
    for p in paths:
        r = json.loads(Path(p).read_text())
        rows[r["backend"]] = r
    lines = ["| backend | p50 (s) | p90 (s) | ratio to ORT fp32 | mean / max diff vs ORT fp32 (px) | peak RSS (MB) |",
             "|---|---|---|---|---|---|"]
    for kind in sorted(rows, key=lambda k: ORDER.index(k) if k in ORDER else 99):
        r = rows[kind]
        dev = (f"{r['vs_ort_fp32_mean_px']:.2g} / {r['vs_ort_fp32_max_px']:.2g}" if "vs_ort_fp32_mean_px" in r
               else "n/a")
        lines.append(f"| {LABELS.get(kind, kind)} | {r['p50']:.3f} | {r['p90']:.3f} | {r['ratio_to_ort_fp32']:.2f} | "
                     f"{dev} | {r['peak_rss_mb']:.0f} |")
    if rows:
        any_row = next(iter(rows.values()))
        m = any_row["machine"]
        lines.append(f"\n{any_row['threads']} threads, input {any_row['input']}, {any_row['pair']}; {m['cpu']}, "
                     f"onnxruntime {m['onnxruntime']}, openvino {m.get('openvino')}, {m['date'][:10]}. Command: `{any_row['command']}`")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="fp32 ONNX export")
    p.add_argument("--int8", help="int8 ONNX export")
    p.add_argument("--dino", default=str(REFERENCE / "dino_vits8_random_fp16.pth"))
    p.add_argument("--checkpoint", default=str(REFERENCE / "dtd_head_random.pth"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--skip", default="", help="comma-separated backends to skip")
    p.add_argument("--out", default=str(HERE / "results"))
    p.add_argument("--worker", nargs=9, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        w = args.worker
        worker(w[0], w[1], int(w[2]), int(w[3]), int(w[4]), w[5], w[6], w[7] or None, w[8] or None)
        return 0

    import onnx

    from dtd_runtime.bench import Timing, machine_info, machine_slug
    from export.optimize import fuse_contrib_ops

    left, right = _pair(192, 320)
    tmp = Path(tempfile.mkdtemp(prefix="dtd-latency-"))
    pair_file = tmp / "pair.npz"
    np.savez(pair_file, left=left, right=right)
    models = {"ort-fp32": args.model}
    fused, n = fuse_contrib_ops(onnx.load(args.model))
    onnx.save(fused, tmp / "fp32_mha.onnx")
    models["ort-fp32-mha"] = str(tmp / "fp32_mha.onnx")
    if args.int8:
        models["ort-int8"] = args.int8
        fused8, _ = fuse_contrib_ops(onnx.load(args.int8))
        onnx.save(fused8, tmp / "int8_mha.onnx")
        models["ort-int8-mha"] = str(tmp / "int8_mha.onnx")
    from dtd_runtime.backends.openvino import openvino_version

    if openvino_version():  # optional extra [openvino]
        from dtd_runtime.contract import ENCODER_OUTPUTS

        models["ov-fp32"] = models["ov-bf16"] = models["ort-fp32-mha"]
        if set(ENCODER_OUTPUTS) <= {o for node in fused.graph.node for o in node.output}:
            models["ov-bf16-encoder"] = models["ort-fp32-mha"]
        else:
            print(f"{args.model} does not name {ENCODER_OUTPUTS} (exported before dtd-export named them): "
                  "no bf16-encoder row", file=sys.stderr)
    backends = list(models) + ["torch-fp32", "torch-bf16", "sgbm"]
    skip = set(filter(None, args.skip.split(",")))
    results = {}
    for kind in backends:
        if kind in skip:
            continue
        out = str(tmp / kind)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--model", args.model, "--worker", kind,
               models.get(kind, ""), str(args.threads), str(args.runs), str(args.warmup), str(pair_file), out,
               args.dino, args.checkpoint]
        print(f"running {kind} ...", file=sys.stderr, flush=True)
        subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
        info = json.loads(Path(out + ".json").read_text())
        results[kind] = {**asdict(Timing.of(info["times"])), "peak_rss_mb": info["peak_rss_mb"]}
        results[kind]["_disp"] = np.load(out + ".npy")
    base = results["ort-fp32"]
    ref_disp = base["_disp"]
    for kind, r in results.items():
        r["ratio_to_ort_fp32"] = r["p50"] / base["p50"]
        d = r.pop("_disp").reshape(ref_disp.shape)
        if kind != "sgbm":
            diff = np.abs(d - ref_disp)
            r["vs_ort_fp32_mean_px"] = float(diff.mean())
            r["vs_ort_fp32_max_px"] = float(diff.max())
            r["vs_ort_fp32_share_gt_1px"] = float((diff > 1).mean())
    common = {"machine": machine_info(), "threads": args.threads, "input": "1x3x192x320",
              "pair": "recorded oxford_night_00094 (dtd_reference.npz)"
              if (REFERENCE / "dtd_reference.npz").is_file() else "synthetic",
              "fused_ops": n, "baseline": "ort-fp32", "baseline_p50": base["p50"],
              "command": "python benchmarks/latency.py " + " ".join(sys.argv[1:])}
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    day = date.today().isoformat()
    for kind, r in results.items():  # one file per backend/precision, all from this one run
        path = out_dir / f"latency_{machine_slug()}_{kind}_{day}.json"
        path.write_text(json.dumps({**common, "backend": kind, **r}, indent=2) + "\n")
    print(render_table(sorted(out_dir.glob(f"latency_{machine_slug()}_*_{day}.json"))))
    print(f"wrote {len(results)} files to {out_dir}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
