"""CPU convergence of the trainer: a small DTD trained from scratch on synthetic stereo.

A ``DTDConfig.tiny`` network (a reduced, random encoder in place of the pretrained ViT-S/8,
trained too: ``freeze_encoder=False``) is trained self-supervised with :func:`export.train.train`
(pixel units, exact warp) on rendered pairs with known disparity. The end-point error (mean
|disparity - gt| in pixels over the valid pixels) of held-back pairs, rendered from another
seed and never trained on, is measured before training and every ``--val-every`` steps; the run
stops after ``--minutes`` of training. Passes when the final EPE is at most half the initial one.

    python benchmarks/train_convergence.py [--minutes 10] [--threads 2]

Writes ``benchmarks/results/train_convergence_<machine>_<date>.json`` (the curve: step,
seconds, EPE) and prints the curve.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from dtd_runtime.io.files import write_bytes_atomic
from export.config import DTDConfig
from export.synthetic import SyntheticStereo
from export.train import TrainConfig, train

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0, help="training wall time (default %(default)s)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default %(default)s)")
    p.add_argument("--train-pairs", type=int, default=512)
    p.add_argument("--val-pairs", type=int, default=32)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--val-every", type=int, default=25)
    p.add_argument("--max-disp", type=float, default=16.0, help="largest disparity rendered, pixels")
    p.add_argument("--frozen-encoder", action="store_true", help="keep the random encoder frozen")
    p.add_argument("--out", type=Path, help="JSON path (default benchmarks/results/train_convergence_<machine>_<date>.json)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    cfg = DTDConfig.tiny(freeze_encoder=args.frozen_encoder)
    size = (cfg.input_height, cfg.input_width)
    t0 = time.perf_counter()
    train_set = SyntheticStereo(args.train_pairs, *size, seed=1, max_disp=args.max_disp, cache=True)
    val_set = SyntheticStereo(args.val_pairs, *size, seed=2, max_disp=args.max_disp, cache=True)
    with tempfile.TemporaryDirectory() as tmp:
        tcfg = TrainConfig(lr=args.lr, batch_size=args.batch_size, epochs=1000, units="pixels", seed=0,
                           out_dir=tmp, val_every=args.val_every, save_every=0, log_every=10,
                           time_limit_s=args.minutes * 60, progress=False)
        result = train(cfg, tcfg, train_set, val_set)
        records = [json.loads(line) for line in Path(result.log_path).read_text().splitlines()]
    wall = time.perf_counter() - t0
    start = next(r["time"] for r in records if r["kind"] == "val")
    curve = [{"step": r["step"], "seconds": round(r["time"] - start, 1), "epe_px": r["val_epe_px"],
              "val_total": r["val_total"]} for r in records if r["kind"] == "val"]
    epe0, epe1 = curve[0]["epe_px"], curve[-1]["epe_px"]
    best = min(c["epe_px"] for c in curve)
    machine = platform.node() or "machine"
    date = dt.date.today().isoformat()
    out = args.out or REPO / "benchmarks" / "results" / f"train_convergence_{machine}_{date}.json"
    record = {
        "benchmark": "train_convergence", "date": date, "machine": machine, "platform": platform.platform(),
        "cpu_count": os.cpu_count(), "torch_threads": args.threads, "torch": torch.__version__,
        "model_config": cfg.to_dict(), "train_config": tcfg.to_dict(),
        "train_pairs": args.train_pairs, "val_pairs": args.val_pairs, "max_disp_px": args.max_disp,
        "data": "SyntheticStereo seed 1 (train), seed 2 (held back)",
        "steps": result.step, "training_minutes": args.minutes, "wall_s_total": round(wall, 1),
        "epe_initial_px": epe0, "epe_final_px": epe1, "epe_best_px": best, "ratio_final": epe1 / epe0,
        "passed": epe1 <= 0.5 * epe0, "curve": curve,
    }
    write_bytes_atomic(out, (json.dumps(record, indent=1) + "\n").encode())
    print(f"{'step':>6} {'seconds':>8} {'EPE px':>8}")
    for c in curve:
        print(f"{c['step']:>6} {c['seconds']:>8.1f} {c['epe_px']:>8.3f}")
    print(f"EPE {epe0:.3f} -> {epe1:.3f} px ({epe1 / epe0:.2f} of initial) in {result.step} steps; "
          f"{'PASS' if record['passed'] else 'FAIL'} (needs <= 0.5); wrote {out}")
    return 0 if record["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
