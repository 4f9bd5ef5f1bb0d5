"""Train the stand-in DTD model: the full-size ViT-S/8 architecture, frozen encoder (or its last blocks trained), on CPU.

The stand-in is a measurement instrument, not a model for users: a trained head of the paper's
architecture (``DTDConfig()``, 192x320, pixel disparity units) that this machine can build
itself, so fast modes (bf16, int8, ...) can be judged by task error against ground truth instead
of by their deviation from a chaotic random-weight network.

Recipe: the frozen encoder (the DINO file given, e.g. the random-weight fixture in the official
layout, or ``--random-encoder``), the authors' self-supervised losses (photometric + smoothness +
distance regulariser, pixel units, exact warp), and the feature cache
(:mod:`export.feature_cache`): every training and held-back pair is encoded once, then a step
costs only the head. ``--trainable-encoder-blocks N`` trains the encoder's last N blocks (the
coarse branch, blocks 7-12 for N = 6) with the head: the cache then holds the tokens entering
the first trained block and those blocks run every step (``DTDConfig.trainable_encoder_blocks``).
``--proj-init-scale K`` starts from a fresh head whose projection output layer is
multiplied by K (:func:`scaled_projection_init`: with the random encoder the plain init leaves
the coarse transformer input dominated by the position encoding). ``--match-photo-weight W`` / ``--match-temperature T`` add dtd-train's term on
the 1/8 matching itself (:func:`export.standin_losses.match_teacher_loss`: every candidate column scored
by its 8x8 block difference). ``--supervised-weight W`` adds the L1 error to the synthetic pairs' ground
truth (:func:`export.standin_losses.supervised_disparity_loss`; the 192x320 stand-in). ``--lr-schedule cosine`` decays the lr to 0 over ``--steps``; without ``--steps`` the length is
planned from the measured cached step rate and re-planned after each segment from the rate
measured over it (load and pauses included), so the schedule ends near the wall budget. Training data: synthetic pairs (``SyntheticStereo`` seed 1, day and night
renderings alternating) plus the real pairs without ground truth of ``--real-pairs`` (unlabelled;
pairs with GT are never trained on). Held-back set: ``SyntheticStereo`` seed 1001 (day and
night), never trained on, written to ``--eval-dir`` in the layout ``dtd-eval`` reads; its EPE is
the curve (choose settings on another ``--eval-seed``, never on it). The wall budget
``--minutes`` covers caching and training.

    python -m benchmarks.standin.train_standin --dino-weights ../shared/reference/dino_vits8_random_fp16.pth \\
        --real-pairs ../shared/data/stereo --cache /tmp/standin-cache --eval-dir /tmp/standin-eval

Writes the head (with the trained encoder blocks, if any) as an fp16 package checkpoint
(``--checkpoint-out``, default ``models/standin/dtd_standin_head_fp16.pt``; ``extra["weights"] =
"standin"``, the DINO file's sha256, ``extra["encoder_trained_blocks"]``, the settings in
``extra["train"]`` with the loss weights as ``"loss"``, ``LossWeights.to_dict()``: checkpoints of before
hold them flat under old names, read by ``LossWeights.split_record``) and ``benchmarks/results/train_standin_<machine>_<date>.json`` (command, seed, data, the
curve of steps / minutes / held-back EPE, cached and uncached step rates).

Options of finished experiments were removed: ``--disp-offsets`` (training sets with shifted
disparities) and ``--previous-log`` / ``--previous-phase`` (a two-phase curve); the last commit
that had them is 0e6377a, and their runs' result files stay in ``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import math
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import ConcatDataset

from dtd_runtime.io.files import atomic_output, write_bytes_atomic
from export.checkpoints import PACKAGE_FORMAT, read_package_checkpoint, save_checkpoint
from export.config import DTDConfig
from export.data import CaseFolders
from export.feature_cache import CachedFeatures, FeatureCache
from export.synthetic import SyntheticStereo, write_cases
from export.train import TrainConfig, build_model, evaluate, train
from export.train_cli import add_loss_arguments, loss_weights

REPO = Path(__file__).resolve().parents[2]
TRAIN_SEED, EVAL_SEED = 1, 1001
#: the held-back set's rig: fx of the authors' K at 320 px and the RobotCar wide baseline
EVAL_FOCAL_PX, EVAL_BASELINE_M = 245.761, 0.239983
log = logging.getLogger("train_standin")
_VAL_S_PER_PAIR = 1.0  # about what one held-back pair's validation forward costs at 96x160 on a loaded core


def held_back_set(n: int, size: tuple[int, int] = (192, 320), max_disp: float = 24.0,
                  min_disp: float = 2.0, seed: int = EVAL_SEED) -> SyntheticStereo:
    """The fixed held-back synthetic set (day and night alternating), 8-bit like its PNGs.
    Another ``seed`` gives a validation set for choosing settings (never the held-back one)."""
    return SyntheticStereo(n, *size, seed=seed, lighting="mixed", quantize=True, cache=True,
                           max_disp=max_disp, min_disp=min_disp)


def _init_for(cfg: DTDConfig, path: Path | None, run_dir: Path, dino: Path | None = None) -> Path | None:
    """``path``'s head under ``cfg`` when the two differ only in the input size (the head's weights
    do not depend on it) or in training more encoder blocks than ``path`` did: a copy in
    ``run_dir`` with ``cfg`` as its config. Blocks that start training here start from the
    encoder file ``dino`` (``None``: the seeded random encoder), the weights ``path`` ran with."""
    if path is None:
        return None
    payload = read_package_checkpoint(path)
    old = DTDConfig.from_dict(payload["config"])
    if old == cfg:
        return path
    if old.replace(input_height=cfg.input_height, input_width=cfg.input_width,
                   trainable_encoder_blocks=cfg.trainable_encoder_blocks) != cfg:
        raise SystemExit(f"{path}: architecture differs from the stand-in's beyond the input size "
                         "and the trained encoder blocks")
    if old.trainable_encoder_blocks > cfg.trainable_encoder_blocks:
        raise SystemExit(f"{path} trained {old.trainable_encoder_blocks} encoder blocks; "
                         f"--trainable-encoder-blocks {cfg.trainable_encoder_blocks} would drop some")
    state = dict(payload["model"])
    if old.trainable_encoder_blocks < cfg.trainable_encoder_blocks:  # the newly trained blocks, as frozen
        fresh, _ = build_model(cfg, TrainConfig(units=cfg.disparity_units), dino)
        state.update({k: v for k, v in fresh.head_state_dict().items() if k not in state})
    out = run_dir / "init_resized.pth"
    run_dir.mkdir(parents=True, exist_ok=True)
    with atomic_output(out) as tmp:
        torch.save({"format": PACKAGE_FORMAT, "config": cfg.to_dict(), "model": state,
                    "step": payload["step"]}, tmp)
    return out


def scaled_projection_init(cfg: DTDConfig, dino: Path | None, scale: float, path: Path) -> Path:
    """A fresh head (seed 0, as ``train`` builds it) with the projection head's output layer
    (``projector.2``, weight and bias) multiplied by ``scale``, written to ``path`` as a step-0
    package checkpoint; returns ``path``.

    Why: the projected coarse features are added to the sine position encoding (mean norm 8 at
    128 channels) before the transformer. With the random encoder the plain init's projection is
    about 0.2 of that norm and training shrinks it further, so the 1/8 global matching sees
    mostly position and never proposes more than about one cell (8 px; models/README.md,
    stand-in). Scaled up, content dominates at the start; over a full run the trainer shrank it
    again (8 x 0.225 -> 0.229 of the position encoding's norm, 2026-12-20, models/README.md)."""
    if not (scale > 0 and math.isfinite(scale)):
        raise SystemExit(f"--proj-init-scale must be a finite number > 0, got {scale}")
    model, _ = build_model(cfg, TrainConfig(units=cfg.disparity_units), dino)
    with torch.no_grad():
        model.projector[2].weight.mul_(scale)
        model.projector[2].bias.mul_(scale)
    path.parent.mkdir(parents=True, exist_ok=True)  # the run folder, before the trainer makes it
    save_checkpoint(path, model, cfg, extra={"weights": "standin", "proj_init_scale": scale})
    return path


def training_set(n: int, size: tuple[int, int], min_disp: float, max_disp: float) -> SyntheticStereo:
    """The synthetic training pairs: ``n`` pairs (day and night alternating, seed ``TRAIN_SEED``),
    disparities in [min_disp, max_disp] px, 8-bit like the held-back PNGs."""
    return SyntheticStereo(n, *size, seed=TRAIN_SEED, lighting="mixed", quantize=True, cache=True,
                           max_disp=max_disp, min_disp=min_disp)


def write_head_fp16(path: Path, model, cfg: DTDConfig, step: int, extra: dict) -> None:
    """The trained head as an fp16 package checkpoint (no optimizer state), written atomically."""
    head = {k: v.detach().cpu().half() for k, v in model.head_state_dict().items()}
    payload = {"format": PACKAGE_FORMAT, "config": cfg.to_dict(), "model": head, "step": int(step), "extra": extra}
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as tmp:
        torch.save(payload, tmp)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    enc = p.add_mutually_exclusive_group(required=True)
    enc.add_argument("--dino-weights", type=Path, help="DINO ViT-S/8 file (official layout) for the frozen encoder")
    enc.add_argument("--random-encoder", action="store_true", help="seeded random encoder instead")
    p.add_argument("--real-pairs", type=Path, help="folder of cases; those without GT join the training set")
    p.add_argument("--cache", type=Path, required=True, help="feature cache folder")
    p.add_argument("--cache-dtype", choices=("float16", "float32"), default="float16")
    p.add_argument("--eval-dir", type=Path, required=True, help="held-back set folder (written if missing)")
    p.add_argument("--minutes", type=float, default=55.0, help="wall budget for caching + training")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--train-pairs", type=int, default=96, help="synthetic training pairs")
    p.add_argument("--train-size", type=int, nargs=2, default=(96, 160), metavar=("H", "W"),
                   help="training resolution (default %(default)s; the held-back set is at the model's 192x320)")
    p.add_argument("--model-size", type=int, nargs=2, default=(192, 320), metavar=("H", "W"),
                   help="the stand-in's input size (DTDConfig input_height/width, what dtd-export bakes)")
    p.add_argument("--eval-disp", type=float, nargs=2, default=(2.0, 24.0), metavar=("MIN", "MAX"),
                   help="disparity range of the held-back set, px (default %(default)s)")
    p.add_argument("--max-disp", type=float, default=20.0, help="largest synthetic training disparity, px")
    p.add_argument("--min-disp", type=float, default=1.0, help="smallest synthetic training disparity, px")
    p.add_argument("--eval-pairs", type=int, default=16, help="held-back pairs (day and night)")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--lr", type=float, default=2e-4, help="peak learning rate")
    p.add_argument("--lr-schedule", choices=("constant", "cosine"), default="constant")
    p.add_argument("--warmup-steps", type=int, default=0)
    add_loss_arguments(p)  # dtd-train's flags of our loss terms, its defaults (the authors' loss)
    p.add_argument("--steps", type=int, help="optimizer steps of this phase (the cosine schedule's length); "
                                             "the wall budget still stops the run. Default: as many as the "
                                             "cached step rate measured at the start fits into the budget")
    p.add_argument("--trainable-encoder-blocks", type=int, default=0, metavar="N",
                   help="train the encoder's last N blocks with the head (default 0: frozen encoder)")
    p.add_argument("--eval-seed", type=int, default=EVAL_SEED,
                   help="seed of the curve's synthetic set (default %(default)s, the held-back set; "
                        "another seed for a validation set when choosing settings)")
    p.add_argument("--val-every", type=int, default=100)
    p.add_argument("--uncached-steps", type=int, default=2, help="uncached steps timed for the rate comparison")
    p.add_argument("--rate-steps", type=int, default=3, help="cached steps timed for the rate comparison")
    p.add_argument("--segment-minutes", type=float, default=10.0, help="exact-resume segment length")
    p.add_argument("--init-checkpoint", type=Path,
                   help="start from this head (a dtd-train last.pth of an earlier phase) instead of a fresh one")
    p.add_argument("--proj-init-scale", type=float, default=1.0, metavar="K",
                   help="start from a fresh head whose projection output layer (projector.2, weight and bias) "
                        "is multiplied by K (default 1: the plain init); not with --init-checkpoint")
    p.add_argument("--run-dir", type=Path, help="trainer output (last.pth, log); default a temporary folder")
    p.add_argument("--checkpoint-out", type=Path, default=REPO / "models" / "standin" / "dtd_standin_head_fp16.pt")
    p.add_argument("--out", type=Path, help="JSON (default benchmarks/results/train_standin_<machine>_<date>.json)")
    return p


def _step_rate(cfg: DTDConfig, tcfg: TrainConfig, data, dino, steps: int) -> float:
    """Steps per second of ``steps`` training steps under ``tcfg`` (a scratch run, first step excluded)."""
    with tempfile.TemporaryDirectory() as tmp:
        run = TrainConfig(**{**tcfg.to_dict(), "out_dir": tmp, "max_steps": steps + 1, "time_limit_s": None,
                             "val_every": 0, "val_at_start": False, "val_fraction": 0.0, "log_every": 1})
        result = train(cfg, run, data, dino_weights=dino)
        recs = [json.loads(x) for x in Path(result.log_path).read_text().splitlines()]
    times = [r["elapsed_s"] for r in recs if r["kind"] == "train"]
    return steps / (times[-1] - times[0])


def _threads(requested: int) -> int:
    """``requested`` threads, or 1 while the machine is oversubscribed (load average above the
    core count): one thread then runs about twice as fast as two that wait on each other."""
    return 1 if os.getloadavg()[0] > (os.cpu_count() or 1) + 0.5 else requested


def _train_in_segments(cfg: DTDConfig, tcfg: TrainConfig, train_set, held_back, dino, seconds: float,
                       segment_s: float, requested: int, init=None, replan: bool = False) -> tuple[object, list[dict]]:
    """Train for ``seconds`` of wall time as exact-resume segments of ``segment_s`` (the thread
    count is chosen per segment by :func:`_threads`); returns (last TrainResult, segments).

    ``replan``: after each segment, set the run's length (``max_steps``, which the cosine schedule
    spans) to the steps done plus what the last segment's rate (pauses and load included) fits
    into the time left, so the schedule ends near the wall budget on a machine whose speed changes.
    """
    t_end = time.perf_counter() + seconds
    resume, result, segments = None, None, []
    while result is None or t_end - time.perf_counter() >= 30:  # at least one segment
        left = max(t_end - time.perf_counter(), 30.0)
        threads = _threads(requested)
        torch.set_num_threads(threads)
        run = TrainConfig(**{**tcfg.to_dict(), "time_limit_s": min(segment_s, left)})
        t0, step0 = time.perf_counter(), result.step if result is not None else 0
        result = train(None if resume else cfg, run, train_set, val_dataset=held_back, dino_weights=dino,
                       resume=resume, init_checkpoint=None if resume else init)
        resume = result.last_checkpoint
        seg = {"threads": threads, "requested": requested, "end_step": result.step, "max_steps": tcfg.max_steps,
               "seconds": round(time.perf_counter() - t0, 1), "load_avg": os.getloadavg()[0]}
        segments.append(seg)
        log.info("segment done: step %d, %d threads", result.step, threads)
        if tcfg.max_steps is not None and result.step >= tcfg.max_steps:
            break
        if replan and result.step > step0:
            rate = (result.step - step0) / (time.perf_counter() - t0)
            planned = result.step + max(1, int(rate * max(t_end - time.perf_counter(), 0.0)))
            tcfg = TrainConfig(**{**tcfg.to_dict(), "max_steps": planned})
            log.info("re-planned: %d steps in all (%.3f steps/s over the last segment)", planned, rate)
    return result, segments


def _curve(log_path: Path, t0: float, step0: int = 0) -> list[dict]:
    records = [json.loads(x) for x in Path(log_path).read_text().splitlines()]
    return [{"step": step0 + r["step"], "minutes": round((r["time"] - t0) / 60, 2), "epe_px": r["val_epe_px"],
             "val_total": r["val_total"], "phase": 0} for r in records if r["kind"] == "val"]


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    torch.set_num_threads(_threads(args.threads))
    t_start = time.perf_counter()
    cfg = DTDConfig(disparity_units="pixels", input_height=args.model_size[0], input_width=args.model_size[1],
                    trainable_encoder_blocks=args.trainable_encoder_blocks)
    dino = None if args.random_encoder else args.dino_weights
    held_back = held_back_set(args.eval_pairs, tuple(args.model_size), args.eval_disp[1], args.eval_disp[0],
                              args.eval_seed)
    if not (args.eval_dir / "manifest.json").is_file():
        names = write_cases(args.eval_dir, held_back, EVAL_FOCAL_PX, EVAL_BASELINE_M)
        write_bytes_atomic(args.eval_dir / "manifest.json", (json.dumps(
            {"set": "standin held-back" if args.eval_seed == EVAL_SEED else "standin validation",
             "seed": args.eval_seed, "cases": names}, indent=1) + "\n").encode())
    size = tuple(args.train_size)
    parts = [training_set(args.train_pairs, size, args.min_disp, args.max_disp)]
    real = CaseFolders(args.real_pairs, size=size) if args.real_pairs else None
    if real is not None:
        parts.append(real)
    train_set = ConcatDataset(parts)
    run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="standin-run-"))
    init_path = args.init_checkpoint
    if args.proj_init_scale != 1.0:
        if init_path is not None:
            raise SystemExit("--proj-init-scale starts a fresh head: give it without --init-checkpoint")
        init_path = scaled_projection_init(cfg, dino, args.proj_init_scale, run_dir / "init_scaled.pth")
    tcfg = TrainConfig(lr=args.lr, lr_schedule=args.lr_schedule, warmup_steps=args.warmup_steps,
                       loss=loss_weights(args), max_steps=args.steps, batch_size=args.batch_size, epochs=10_000, units="pixels", seed=0,
                       val_every=args.val_every, log_every=10, progress=False, cache_features=str(args.cache),
                       cache_dtype=args.cache_dtype, out_dir=str(run_dir))

    # fill the cache first (timed), so the trainer's own fill finds every pair
    model, digest = build_model(cfg, tcfg, dino)
    t0 = time.perf_counter()
    cache = FeatureCache(args.cache, model, args.cache_dtype)
    computed = sum(cache.fill(s)["computed"] for s in (train_set, held_back))
    cache_s = time.perf_counter() - t0
    del model
    rates = {"cached": _step_rate(cfg, tcfg, train_set, dino, args.rate_steps), "threads": torch.get_num_threads()}
    if args.uncached_steps:
        rates["uncached"] = _step_rate(cfg, TrainConfig(**{**tcfg.to_dict(), "cache_features": None}), train_set,
                                       dino, args.uncached_steps)

    left_s = args.minutes * 60 - (time.perf_counter() - t_start)
    log.info("cache: %d pairs computed in %.0f s; %.0f s left for training", computed, cache_s, left_s)
    planned = args.steps
    if planned is None:  # what the measured rate fits into the training time (validations included)
        planned = max(1, int(rates["cached"] * (left_s - 90)))
        n_val = planned // args.val_every + 1
        planned = max(1, int(rates["cached"] * (left_s - 90 - n_val * _VAL_S_PER_PAIR * len(held_back))))
        tcfg = TrainConfig(**{**tcfg.to_dict(), "max_steps": planned})
    log.info("planned steps: %d (%s)", planned, "given" if args.steps else "from the measured rate")
    t_train = time.time()
    result, segments = _train_in_segments(cfg, tcfg, train_set, held_back, dino, left_s - 90,
                                          args.segment_minutes * 60, args.threads,
                                          _init_for(cfg, init_path, run_dir, dino), replan=args.steps is None)
    step0 = int(read_package_checkpoint(init_path)["step"]) if init_path else 0
    curve = _curve(result.log_path, t_train, step0)

    n_blocks = cfg.trainable_encoder_blocks
    encoder_note = (f"{dino.name if dino else 'seeded random encoder'}" + (
        f" with blocks {cfg.depth - n_blocks + 1}-{cfg.depth} trained with the head (their weights are in this "
        "checkpoint and replace the file's)" if n_blocks else ", frozen"))
    extra = {"weights": "standin", "encoder_sha256": digest, "random_encoder": dino is None,
             "encoder": encoder_note,
             "encoder_trained_blocks": list(range(cfg.depth - n_blocks + 1, cfg.depth + 1)),
             "train": {"seed": tcfg.seed, "steps": step0 + result.step, "lr": tcfg.lr, "batch_size": tcfg.batch_size,
                       "lr_schedule": tcfg.lr_schedule, "warmup_steps": tcfg.warmup_steps,
                       "loss": tcfg.loss.to_dict(), "size": list(size),
                       "proj_init_scale": args.proj_init_scale,
                       "data": f"SyntheticStereo(seed {TRAIN_SEED}, {args.train_pairs}, day+night) + unlabelled real"},
             "note": "measurement stand-in (benchmarks/standin/train_standin.py), not a model for users"}
    write_head_fp16(args.checkpoint_out, result.model, result.config, step0 + result.step, extra)
    check, _ = build_model(None, TrainConfig(units="pixels"), dino, init_checkpoint=args.checkpoint_out)
    fp16_rec = evaluate(check, CachedFeatures(held_back, cache), tcfg)
    untrained, _ = build_model(cfg, tcfg, dino)  # the same architecture, fresh head (seed 0)
    epe_untrained = evaluate(untrained, CachedFeatures(held_back, cache), tcfg)["val_epe_px"]
    record = {
        "benchmark": "train_standin", "date": dt.date.today().isoformat(), "machine": platform.node(),
        "platform": platform.platform(), "cpu_count": os.cpu_count(), "torch_threads_requested": args.threads,
        "torch": torch.__version__, "command": "python -m benchmarks.standin.train_standin " + shlex.join(sys.argv[1:] if argv is None else argv),
        "model_config": result.config.to_dict(), "train_config": tcfg.to_dict(),
        "encoder": str(dino) if dino else "random (seeded)", "encoder_sha256": digest, "encoder_note": encoder_note,
        "data": {"train_synthetic": {"seed": TRAIN_SEED, "pairs": args.train_pairs, "lighting": "mixed",
                                     "size": list(size), "disp_range_px": [args.min_disp, args.max_disp]},
                 "train_real_unlabelled": [p[0] for p in real.pairs] if real is not None else [],
                 "held_back": {"seed": args.eval_seed, "pairs": args.eval_pairs, "lighting": "mixed", "dir": str(args.eval_dir),
                               "size": list(args.model_size), "disp_range_px": list(args.eval_disp)}},
        "cache": {"dtype": args.cache_dtype, "pairs_computed_in_run": computed, "seconds": round(cache_s, 1)},
        "steps_per_s": rates, "steps_planned": planned, "steps_planned_from": "given" if args.steps else "rate",
        "segments": segments, "init_checkpoint": str(args.init_checkpoint or ""),
        "proj_init_scale": args.proj_init_scale,
        "steps": step0 + result.step, "steps_this_phase": result.step, "wall_minutes_this_phase": round((time.perf_counter() - t_start) / 60, 2),
        "epe_untrained_px": epe_untrained, "epe_final_px": curve[-1]["epe_px"],
        "epe_fp16_checkpoint_px": fp16_rec["val_epe_px"], "ratio": fp16_rec["val_epe_px"] / epe_untrained,
        "passed": fp16_rec["val_epe_px"] <= 0.5 * epe_untrained, "checkpoint": str(args.checkpoint_out),
        "curve": curve,
    }
    out = args.out or REPO / "benchmarks" / "results" / f"train_standin_{platform.node()}_{record['date']}.json"
    write_bytes_atomic(out, (json.dumps(record, indent=1) + "\n").encode())
    for c in curve:
        print(f"{c['step']:>6} {c['minutes']:>7.2f} min  EPE {c['epe_px']:.3f} px")
    print(f"EPE untrained {epe_untrained:.3f} -> {fp16_rec['val_epe_px']:.3f} px (fp16 checkpoint); "
          f"{'PASS' if record['passed'] else 'FAIL'}; wrote {out} and {args.checkpoint_out}")
    return 0 if record["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
