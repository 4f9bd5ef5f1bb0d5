#!/usr/bin/env bash
# dtd-eval --backend sgm over the cases of ../shared/data/stereo that have GT and calibration
# (GT disparity -> depth with each case's fx, baseline, doffs from its manifest.json).
# Two conventions for SGM's invalid pixels: scored as max depth (the authors' convention for a
# disparity of 0) and filled along rows (KITTI devkit style). Results land in benchmarks/results/.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA="${DTD_SHARED:-../shared}/data/stereo"
OUT=benchmarks/results
dtd-eval --backend sgm --data "$DATA" --json "$OUT/eval_sgm.json" --csv "$OUT/eval_sgm.csv" --plot "$OUT/eval_sgm.png"
dtd-eval --backend sgm --data "$DATA" --fill-invalid --json "$OUT/eval_sgm_filled.json" --plot "$OUT/eval_sgm_filled.png"
