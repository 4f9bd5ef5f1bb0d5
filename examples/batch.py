"""A folder of stereo pairs to depth maps on disk, with the library instead of dtd-infer.

    python examples/batch.py L/ R/ out/ --model dtd.onnx --calib calib.yml
    python examples/batch.py L/ R/ out/ --focal 721.5 --baseline 0.54        # OpenCV SGM, no model

Writes ``<name>_depth.npy`` (float32 metres, 0 invalid) and ``<name>_disparity.png`` (uint16,
px x 256, 0 invalid: the KITTI convention) per pair, each file atomically, and a summary line.
``dtd-eval --pred out/ --data DIR`` scores the depth files.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from dtd_runtime import DTDError, StereoCalibration, StereoDepth
from dtd_runtime.io import read_image, write_bytes_atomic
from dtd_runtime.io.outputs import encode_disparity_png16, encode_npy

log = logging.getLogger("batch")


def run(left_dir: Path, right_dir: Path, out: Path, engine: StereoDepth) -> tuple[int, list[str]]:
    """(pairs written, names skipped with the reason) for every left image with a namesake on the right."""
    out.mkdir(parents=True, exist_ok=True)
    done, skipped = 0, []
    for left in sorted(left_dir.iterdir()):
        right = right_dir / left.name
        if not right.is_file():
            skipped.append(f"{left.name}: no right image")
            continue
        try:
            result = engine.predict(read_image(left), read_image(right))
        except DTDError as exc:
            skipped.append(f"{left.name}: {exc}")
            continue
        write_bytes_atomic(out / f"{left.stem}_depth.npy", encode_npy(result.depth))
        write_bytes_atomic(out / f"{left.stem}_disparity.png", encode_disparity_png16(result.disparity, result.mask))
        done += 1
    return done, skipped


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("left_dir", type=Path)
    p.add_argument("right_dir", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--model", help="exported DTD .onnx (default: OpenCV SGM)")
    p.add_argument("--calib", help="calibration file")
    p.add_argument("--focal", type=float, help="focal length px (without --calib)")
    p.add_argument("--baseline", type=float, help="baseline m (without --calib)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    if args.calib:
        calib = StereoCalibration.from_file(args.calib)
    elif args.focal and args.baseline:
        calib = StereoCalibration.from_focal_baseline(args.focal, args.baseline)
    else:
        p.error("give --calib FILE or --focal and --baseline (depth needs them)")
    engine = StereoDepth(model=args.model, calibration=calib) if args.model else StereoDepth(backend="sgm",
                                                                                           calibration=calib)
    done, skipped = run(args.left_dir, args.right_dir, args.out, engine)
    for line in skipped:
        log.warning("skipped %s", line)
    log.info("%d pairs -> %s, %d skipped", done, args.out, len(skipped))
    return 0 if done else 1


if __name__ == "__main__":
    raise SystemExit(main())
