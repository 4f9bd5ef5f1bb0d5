"""``dtd-train``: self-supervised training of the DTD head (thin layer over :func:`export.train.train`).

    dtd-train --data DIR (--dino-weights PATH | --random-encoder) [options]
    dtd-train --robotcar ROOT --split FILE ...
    dtd-train --synthetic N ...                         rendered pairs with known disparity
    dtd-train --resume OUT/last.pth --data DIR ...      continue exactly where a run stopped
    dtd-train --arch vits8 --dino-weights FILE --cache-features DIR --data DIR   frozen encoder, cached features
    torchrun --nproc_per_node=4 -m export.train_cli --data DIR ...   one process per GPU

A new model's architecture comes from ``--arch``; with ``--checkpoint`` (one of ours) or
``--resume`` it comes from the checkpoint, and a contradicting ``--arch`` is a usage error.
Errors: one line on stderr, exit code from :mod:`dtd_runtime.errors`, traceback with ``--debug``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from typing import Sequence

from dtd_runtime.cli.common import ArgumentParser, run_cli
from dtd_runtime.errors import UsageError
from export.checkpoints import Checkpoint
from export.config import DTDConfig
from export.standin_losses import LossWeights
from export.train import TrainConfig, train

log = logging.getLogger("dtd-train")

ARCHS = {
    "vits8": DTDConfig,  # the paper's DINO ViT-S/8 at 192x320
    "dinov2": DTDConfig.dinov2_vits14,  # DINOv2 ViT-S/14 at 392x672
    "tiny": DTDConfig.tiny,  # small random-encoder architecture (smoke runs, tests)
}


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="dtd-train", description="Train the DTD head self-supervised on rectified stereo pairs.")
    data = p.add_argument_group("data (exactly one)")
    data.add_argument("--data", metavar="DIR", help="folder with left/*.png and right/*.png, matched by name")
    data.add_argument("--robotcar", metavar="ROOT", help="Oxford RobotCar root (stereo/left, stereo/right raw frames)")
    data.add_argument("--split", metavar="FILE", help="the authors' split file of RobotCar timestamps")
    data.add_argument("--undistort-models", metavar="DIR", help="RobotCar SDK camera models: undistort the frames")
    data.add_argument("--synthetic", type=int, metavar="N", help="N synthetic pairs with known disparity")
    data.add_argument("--val-data", metavar="DIR", help="validation folder of pairs (default: hold out --val-fraction)")
    data.add_argument("--val-fraction", type=float, default=TrainConfig.val_fraction,
                      help="fraction of the pairs held out for validation (default %(default)s)")
    model = p.add_argument_group("model")
    model.add_argument("--dino-weights", metavar="PATH", help="official DINO checkpoint for the frozen encoder")
    model.add_argument("--random-encoder", action="store_true", help="random (seeded) encoder instead of DINO weights")
    model.add_argument("--arch", choices=sorted(ARCHS), help="architecture of a new model (default vits8)")
    model.add_argument("--trainable-encoder-blocks", type=int, metavar="N",
                       help="train the encoder's last N blocks with the head (coarse branch; default 0: "
                            "the paper's frozen encoder); a new model's architecture, or the authors' checkpoint's")
    model.add_argument("--checkpoint", metavar="PATH", help="initial head weights (the authors' or ours)")
    model.add_argument("--resume", metavar="PATH", help="resume from a last.pth/best.pth of dtd-train")
    run = p.add_argument_group("training")
    run.add_argument("--epochs", type=int, default=TrainConfig.epochs)
    run.add_argument("--max-steps", type=int, help="stop after this many optimizer steps in all")
    run.add_argument("--batch-size", type=int, default=TrainConfig.batch_size, help="pairs per step and per process")
    run.add_argument("--lr", type=float, default=TrainConfig.lr, help="Adam learning rate (peak of a schedule)")
    run.add_argument("--lr-schedule", choices=("constant", "cosine"), default=TrainConfig.lr_schedule,
                     help="constant (authors) or cosine decay to 0 at the last step (needs --max-steps or --epochs)")
    run.add_argument("--warmup-steps", type=int, default=TrainConfig.warmup_steps, help="linear lr warm-up steps")
    add_loss_arguments(run)
    run.add_argument("--units", choices=("pixels", "reference"), default=TrainConfig.units,
                     help="pixels: output is disparity in pixels (exact warp); reference: the authors' units")
    run.add_argument("--out", metavar="DIR", default=TrainConfig.out_dir, help="checkpoints and log (default %(default)s)")
    run.add_argument("--workers", type=int, default=TrainConfig.num_workers, help="DataLoader workers")
    run.add_argument("--seed", type=int, default=TrainConfig.seed)
    run.add_argument("--val-every", type=int, default=0, help="validate every N steps (default: each epoch)")
    run.add_argument("--save-every", type=int, default=0, help="write last.pth every N steps (default: each epoch)")
    run.add_argument("--cache-features", metavar="DIR",
                     help="feature cache of the frozen encoder: each image encoded once, then a step costs only the head")
    run.add_argument("--cache-dtype", choices=("float16", "float32"), default=TrainConfig.cache_dtype,
                     help="dtype of the cached features (default %(default)s; float32 is bit-exact at batch size 1)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--debug", action="store_true", help="debug logging and tracebacks")
    return p


def add_loss_arguments(group) -> None:
    """Our loss terms' flags (:mod:`export.standin_losses`; the authors' weights have none), each
    with the :class:`LossWeights` field as its destination and that field's default. Also used by
    benchmarks/standin/train_standin.py. ``group``: a parser or an argument group."""
    d = LossWeights()
    group.add_argument("--distance-coarse", dest="distance_coarse_weight", type=float, default=d.distance_coarse_weight,
                       metavar="W",
                       help="weight of the distance regulariser on the coarse (1/8) features too (default 0: "
                            "the authors' loss, fine only); > 0 keeps the 1/8 mask open, which training the "
                            "random-encoder stand-in with the authors' loss closed (every coarse distance below zeta)")
    group.add_argument("--photo-pyramid", type=int, nargs="+", default=list(d.photo_pyramid), metavar="S",
                       help="add the photometric loss on images area-downsampled by each factor S (e.g. 2 4; "
                            "pixel units only; default none: the authors' loss): a wider basin for large disparities")
    group.add_argument("--photo-pyramid-weight", type=float, default=d.photo_pyramid_weight, metavar="W",
                       help="weight of the --photo-pyramid terms (default %(default)s)")
    group.add_argument("--match-photo-weight", type=float, default=d.match_photo_weight, metavar="W",
                       help="add the 1/8 global matching's expected block cost (every candidate column scored by "
                            "the L1 difference of its 8x8 block; default 0: the authors' loss)")
    group.add_argument("--match-temperature", type=float, default=d.match_temperature, metavar="T",
                       help="> 0: that term is the cross-entropy to the block costs' softmin at temperature T "
                            "instead of the expected cost (default 0)")
    group.add_argument("--supervised-weight", type=float, default=d.supervised_weight, metavar="W",
                       help="add the L1 error to the ground-truth disparity (pixel units; data with ground truth "
                            "only, e.g. --synthetic; 0 on batches without it). Not self-supervised: default 0, "
                            "the authors' loss")


def loss_weights(args: argparse.Namespace) -> LossWeights:
    """The :class:`LossWeights` of the flags of :func:`add_loss_arguments` (each flag's destination
    is its field); a field without a flag (the authors' weights) keeps its default."""
    names = [f.name for f in dataclasses.fields(LossWeights) if hasattr(args, f.name)]
    return LossWeights(**{name: getattr(args, name) for name in names})


def _model_config(args: argparse.Namespace) -> tuple[DTDConfig | None, DTDConfig, Checkpoint | None]:
    """(the new model's architecture or None when a checkpoint carries it, the architecture used,
    the ``--checkpoint`` file parsed once: the trainer starts from this object, not from the path)."""
    if args.resume and args.checkpoint:
        raise UsageError("--resume and --checkpoint exclude each other")
    source = args.resume or args.checkpoint
    ckpt = None
    if source:
        ckpt = Checkpoint.read(source)
        ckpt_cfg = ckpt.config
        if ckpt_cfg is not None:
            if args.arch is not None:
                arch_cfg = ARCHS[args.arch]()
                if arch_cfg.replace(disparity_units="pixels") != ckpt_cfg.replace(disparity_units="pixels", extra={}):
                    raise UsageError(f"--arch {args.arch} contradicts the architecture stored in {source!r}; "
                                     "omit --arch to use the checkpoint's")
            n = args.trainable_encoder_blocks
            if n is not None and n != ckpt_cfg.trainable_encoder_blocks:
                raise UsageError(f"--trainable-encoder-blocks {n} contradicts {source!r} "
                                 f"({ckpt_cfg.trainable_encoder_blocks}); omit it to use the checkpoint's")
            return None, ckpt_cfg, None if args.resume else ckpt
        if args.resume:
            raise UsageError(f"--resume needs a dtd-train checkpoint; {source!r} has no config (use --checkpoint)")
    cfg = ARCHS[args.arch or "vits8"]()
    if args.trainable_encoder_blocks is not None:
        cfg = cfg.replace(trainable_encoder_blocks=args.trainable_encoder_blocks)
    return cfg, cfg, ckpt


def _datasets(args: argparse.Namespace, cfg: DTDConfig):
    from export.data import FolderPairs, RobotCarStereo
    from export.synthetic import SyntheticStereo

    chosen = [name for name in ("data", "robotcar", "synthetic") if getattr(args, name) is not None]
    if len(chosen) != 1:
        raise UsageError("give exactly one of --data DIR, --robotcar ROOT --split FILE, --synthetic N")
    size = (cfg.input_height, cfg.input_width)
    if args.split and not args.robotcar:
        raise UsageError("--split goes with --robotcar")
    if args.data is not None:
        train_set = FolderPairs(args.data, size=size)
    elif args.robotcar is not None:
        if not args.split:
            raise UsageError("--robotcar needs --split FILE (the authors' split of timestamps)")
        train_set = RobotCarStereo(args.robotcar, args.split, size=size, undistort=bool(args.undistort_models),
                                   models_dir=args.undistort_models)
    else:
        if args.synthetic < 1:
            raise UsageError(f"--synthetic needs N >= 1, got {args.synthetic}")
        train_set = SyntheticStereo(args.synthetic, *size, seed=args.seed, max_disp=min(24.0, size[1] / 4))
    val_set = FolderPairs(args.val_data, size=size) if args.val_data else None
    return train_set, val_set


def run(args: argparse.Namespace) -> int:
    if args.dino_weights and args.random_encoder:
        raise UsageError("--dino-weights and --random-encoder exclude each other")
    if not args.resume and not args.dino_weights and not args.random_encoder:
        raise UsageError("give --dino-weights PATH (the official DINO file) or --random-encoder")
    train_cfg = TrainConfig(lr=args.lr, lr_schedule=args.lr_schedule, warmup_steps=args.warmup_steps, batch_size=args.batch_size, epochs=args.epochs, max_steps=args.max_steps,
                            loss=loss_weights(args), seed=args.seed, num_workers=args.workers, units=args.units, out_dir=args.out,
                            val_fraction=args.val_fraction, val_every=args.val_every, save_every=args.save_every,
                            progress=False if args.no_progress else None, cache_features=args.cache_features,
                            cache_dtype=args.cache_dtype)
    model_cfg, shape_cfg, init_ckpt = _model_config(args)
    train_set, val_set = _datasets(args, shape_cfg)
    result = train(model_cfg, train_cfg, train_set, val_set, dino_weights=args.dino_weights, resume=args.resume,
                   init_checkpoint=init_ckpt)
    if result.last_checkpoint is not None:
        best = f"{result.best_val_loss:.6g}" if result.best_val_loss is not None else "n/a"
        print(f"dtd-train: {result.step} steps; last {result.last_checkpoint}; best {result.best_checkpoint} "
              f"(loss {best}); log {result.log_path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("dtd-train", build_parser(), run, argv)


if __name__ == "__main__":
    sys.exit(main())
