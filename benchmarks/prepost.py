"""Pre- and post-processing cost of ``StereoDepth.predict`` around the network, at users' image sizes.

    python -m benchmarks.prepost [--sizes 1280x960,1242x375] [--runs 10] [--threads 2] [--json out.json]

The network is a 192x320 stand-in graph (disparity = mean |left - right|, a few microseconds), so
``predict`` time is the pipeline's own: pair checks, rectification (a raw rig's remap, rows
``rectify``), uint8 -> float RGB, resize to 320x192 (``preprocess``), the disparity resized back
with valid-normalised interpolation and scaled (``postprocess``), depth. uint8 RGB pairs, with a
calibration (depth computed); per size once as an already rectified pair (RobotCar, KITTI as
distributed) and once through a raw-rig rectification (identity intrinsics + small rotation).
Median of ``runs`` per stage, in ms.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="1280x960,1242x375")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json")
    args = p.parse_args(argv)
    import cv2

    from dtd_runtime.calibration import StereoCalibration
    from dtd_runtime.stereo import StereoDepth
    from dtd_testing.onnx_models import write_model

    cv2.setNumThreads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="dtd-prepost-"))
    model = write_model(tmp / "stub.onnx", 192, 320, kind="absdiff", scale=10.0)
    rng = np.random.default_rng(0)
    rows = []
    for size in args.sizes.split(","):
        w, h = map(int, size.split("x"))
        left, right = (rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in range(2))
        f = 0.9 * w
        K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
        rvec = np.array([0.002, -0.003, 0.001])
        raw = StereoCalibration.from_rig(K, np.zeros(5), K, np.zeros(5), cv2.Rodrigues(rvec)[0],
                                         np.array([-0.24, 0.0, 0.0]), (w, h))
        for label, calib in (("rectified pair", StereoCalibration.from_focal_baseline(f, 0.24)),
                             ("raw rig (remap)", raw)):
            engine = StereoDepth(model=model, calibration=calib, threads=args.threads)
            for _ in range(2):
                engine.predict(left, right)  # warm (maps built once)
            stages: dict[str, list[float]] = {}
            for _ in range(args.runs):
                for k, v in engine.predict(left, right).timings.items():
                    stages.setdefault(k, []).append(v)
            med = {k: float(np.median(v)) * 1e3 for k, v in stages.items()}
            med["around_network"] = med["total"] - med["inference"]
            rows.append({"size": size, "input": label, "ms": med})
            print(f"{size} {label:16s} " + ", ".join(f"{k} {v:.1f}" for k, v in med.items()) + " ms", file=sys.stderr)
    print("| size | input | rectify (ms) | preprocess (ms) | postprocess (ms) | depth (ms) | around the network (ms) |\n"
          "|---|---|---|---|---|---|---|")
    for r in rows:
        m = r["ms"]
        print(f"| {r['size']} | {r['input']} | {m['rectify']:.1f} | {m['preprocess']:.1f} | {m['postprocess']:.1f} | "
              f"{m['depth']:.1f} | {m['around_network']:.1f} |")
    if args.json:
        from dtd_runtime.bench.latency import machine_info

        Path(args.json).write_text(json.dumps({"machine": machine_info(), "threads": args.threads, "runs": args.runs,
                                               "rows": rows, "command": "python -m benchmarks.prepost " +
                                               " ".join(sys.argv[1:] if argv is None else argv)}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
