"""SGM baseline disparity accuracy on the real pairs with GT in ../shared/data/stereo.

    python benchmarks/sgm_accuracy.py [--data DIR] [--num-disparities N] [--out FILE]

For each case of ``index.json`` with GT: the pair is read with
:func:`dtd_runtime.io.image.read_image`, the GT decoded per its manifest's
``ground_truth.format`` with :func:`dtd_runtime.io.gt.read_gt` (0 = invalid),
and ``StereoDepth(backend="sgm")`` (default :class:`~dtd_runtime.sgm.SGMParams`)
predicts disparity. Scored on pixels valid in both GT and prediction:
EPE (mean |d - d_gt|, px) and bad-3 (share with error > 3 px); ``coverage``
is the share of GT pixels that got a prediction. Results go to
``benchmarks/results/sgm_accuracy_<machine>_<date>.json``; a markdown table
is printed.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from dtd_runtime import __version__
from dtd_runtime.io.gt import read_gt
from dtd_runtime.io.image import read_image
from dtd_runtime.sgm import SGMParams
from dtd_runtime.stereo import StereoDepth

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path(os.environ.get("DTD_SHARED", REPO.parent / "shared")) / "data" / "stereo"


def score(pred: np.ndarray, mask: np.ndarray, gt: np.ndarray) -> dict:
    """EPE, bad-3 and coverage of a disparity map against GT (0 = invalid)."""
    gt_valid = gt > 0
    both = gt_valid & mask
    err = np.abs(pred - gt)[both]
    return {"epe_px": float(err.mean()) if err.size else float("nan"),
            "bad3": float((err > 3).mean()) if err.size else float("nan"),
            "coverage": float(both.sum() / max(gt_valid.sum(), 1)),
            "gt_pixels": int(gt_valid.sum()), "scored_pixels": int(both.sum())}


def run_case(folder: Path, engine: StereoDepth) -> dict:
    manifest = json.loads((folder / "manifest.json").read_text())
    files = manifest["files"]
    left = read_image(folder / files["left"]["file"])
    right = read_image(folder / files["right"]["file"])
    gt = read_gt(folder / files["gt"]["file"], manifest["ground_truth"]["format"]).values
    t0 = time.perf_counter()
    result = engine.predict(left, right)
    seconds = time.perf_counter() - t0
    if gt.shape != result.disparity.shape:
        raise SystemExit(f"{folder.name}: GT {gt.shape} vs image {result.disparity.shape}")
    lighting = str(manifest.get("lighting", "")).split(";")[0].split(",")[0]
    return {"case": folder.name, "lighting": lighting, "size": list(left.shape[1::-1]),
            "gt_format": manifest["ground_truth"]["format"], "seconds": round(seconds, 3),
            **score(result.disparity, result.mask, gt)}


def markdown(rows: list[dict]) -> str:
    lines = ["| case | lighting | size | EPE (px) | > 3 px | coverage | time (s) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['lighting']} | {r['size'][0]}x{r['size'][1]} | {r['epe_px']:.2f} | "
                     f"{r['bad3'] * 100:.1f}% | {r['coverage'] * 100:.0f}% | {r['seconds']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--num-disparities", type=int, default=SGMParams.num_disparities)
    p.add_argument("--out", type=Path, help="JSON path (default benchmarks/results/sgm_accuracy_<machine>_<date>.json)")
    args = p.parse_args(argv)
    index = json.loads((args.data / "index.json").read_text())
    params = SGMParams(num_disparities=args.num_disparities)
    engine = StereoDepth(backend="sgm", sgm_params=params)
    rows = [run_case(args.data / c["case"], engine) for c in index["cases"] if c.get("gt")]
    machine = platform.node() or "machine"
    date = dt.date.today().isoformat()
    out = args.out or REPO / "benchmarks" / "results" / f"sgm_accuracy_{machine}_{date}.json"
    record = {"what": "SGM (OpenCV StereoSGBM, 8-path MODE_HH) disparity accuracy vs GT, pixels valid in both",
              "command": "python benchmarks/sgm_accuracy.py" + (" " + " ".join(argv) if argv else ""),
              "date": date, "machine": machine, "platform": platform.platform(), "cpu_count": os.cpu_count(),
              "dtd_runtime": __version__, "sgm_params": params.__dict__, "cases": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    from dtd_runtime.io.files import write_bytes_atomic

    write_bytes_atomic(out, (json.dumps(record, indent=1) + "\n").encode())
    print(markdown(rows))
    print(f"\nwritten {out.relative_to(REPO) if out.is_relative_to(REPO) else out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
