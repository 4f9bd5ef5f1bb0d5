"""StereoDepth inside your own loop: one engine, built once, then a pair at a time.

    python examples/embed.py --left-dir L/ --right-dir R/ --model dtd.onnx --calib calib.yml
    python examples/embed.py --synthetic 5            # no files: SGM on a synthetic shifted pair

Each pair gives disparity (px, 0 invalid) and, with a calibration, depth (m, 0 invalid). A bad
pair raises a dtd_runtime error naming the problem; the loop logs it and goes on.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from dtd_runtime import DTDError, StereoCalibration, StereoDepth
from dtd_runtime.io import read_image

log = logging.getLogger("embed")


def pairs_from_folders(left_dir: Path, right_dir: Path):
    """(name, read) for every image in ``left_dir`` with a namesake in ``right_dir``; ``read()`` -> (left, right)."""
    for left in sorted(p for p in left_dir.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".ppm")):
        right = right_dir / left.name
        if right.is_file():
            yield left.stem, lambda left=left, right=right: (read_image(left), read_image(right))


def synthetic_pairs(count: int, shift: int = 6):
    """A textured 320x192 pair per frame, the right image the left shifted by ``shift`` px (disparity ``shift``)."""
    rng = np.random.default_rng(0)
    for i in range(count):
        texture = rng.integers(0, 255, (192, 320 + shift), dtype=np.uint8)
        yield f"frame{i:03d}", lambda t=texture: (t[:, :-shift], t[:, shift:])  # right[x - shift] == left[x]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", help="exported DTD .onnx (default: OpenCV SGM)")
    p.add_argument("--calib", help="calibration file (depth in metres); default --focal/--baseline")
    p.add_argument("--focal", type=float, default=500.0, help="focal length px when there is no --calib")
    p.add_argument("--baseline", type=float, default=0.2, help="baseline m when there is no --calib")
    p.add_argument("--left-dir", type=Path)
    p.add_argument("--right-dir", type=Path)
    p.add_argument("--synthetic", type=int, default=0, metavar="N", help="N synthetic pairs instead of folders")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")

    calib = (StereoCalibration.from_file(args.calib) if args.calib
             else StereoCalibration.from_focal_baseline(args.focal, args.baseline))
    engine = (StereoDepth(model=args.model, calibration=calib) if args.model
              else StereoDepth(backend="sgm", calibration=calib))
    pairs = synthetic_pairs(args.synthetic) if args.synthetic else pairs_from_folders(args.left_dir, args.right_dir)
    done = 0
    for name, read in pairs:
        t0 = time.perf_counter()
        try:
            result = engine.predict(*read())
        except DTDError as exc:  # a bad pair: say why, keep going
            log.warning("%s: skipped: %s", name, exc)
            continue
        valid = result.depth[result.mask]
        log.info("%s: median depth %.2f m over %.0f%% of the pixels, %.0f ms", name,
                 float(np.median(valid)) if valid.size else float("nan"), 100 * result.mask.mean(),
                 1000 * (time.perf_counter() - t0))
        done += 1
    log.info("%d pairs", done)
    return 0 if done else 1


if __name__ == "__main__":
    raise SystemExit(main())
