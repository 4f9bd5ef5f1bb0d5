"""Self-supervised training of the DTD head: one process, or many under torchrun / DDP.

Per step: the model's training forward on a batch of rectified pairs, the authors' losses
(:mod:`export.losses`) plus those of our additions that ``TrainConfig.loss`` switches on
(:mod:`export.standin_losses`; none by default), backward, an Adam step on the trainable parameters (the head; the
encoder too only when ``DTDConfig.freeze_encoder`` is False). Checkpoints are package
checkpoints (:func:`export.checkpoints.save_checkpoint`): head weights, the model config (whose
``disparity_units`` says what the output means), the optimizer, the step, and in ``extra`` what an
exact resume needs (epoch, position in the epoch, RNG states, best validation loss, and the
encoder weights when they do not come from a file or are trained).

Distributed: when ``WORLD_SIZE`` > 1 in the environment (torchrun sets it, with ``RANK``,
``LOCAL_RANK``, ``MASTER_ADDR``, ``MASTER_PORT``), :func:`train` joins the process group
(nccl on CUDA, gloo on CPU) unless the caller already did, wraps the model in
DistributedDataParallel and shards every epoch with a DistributedSampler. ``batch_size`` is per
process. Only rank 0 validates and writes checkpoints and logs.

Disparity units (``TrainConfig.units``, recorded as ``DTDConfig.disparity_units``):
``"pixels"`` (default) trains the output to be the disparity in input pixels (positive,
left-referenced) with an exact warp; ``"reference"`` is the authors' convention (depth =
100 / disp with a unit baseline, warp shift ``fx * disp / 100`` with ``fx =
reference_focal_px`` at ``input_width``, half-pixel quirk kept).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, Subset
from torch.utils.data.distributed import DistributedSampler

from dtd_runtime.errors import OutputError, UsageError
from dtd_runtime.io.progress import progress_bar
from export.checkpoints import (Checkpoint, load_encoder_for_checkpoint, load_head_weights, read_package_checkpoint,
                                save_checkpoint)
from export.config import DTDConfig
from export.feature_cache import CachedFeatures, FeatureCache, batch_features
from export.losses import UNITS, reference_intrinsics
from export.model import DTDNet
from export.standin_losses import LossWeights, training_losses

log = logging.getLogger(__name__)

LR_SCHEDULES = ("constant", "cosine")
LAST = "last.pth"
BEST = "best.pth"
LOG_NAME = "train_log.jsonl"


@dataclass(frozen=True)
class TrainConfig:
    """Every training choice; defaults follow the authors' train.py where they have one."""

    lr: float = 1e-4  # Adam learning rate (authors: constant); the peak of a schedule
    lr_schedule: str = "constant"  # "constant" (authors) or "cosine": decays to 0 at the last step (see lr_at)
    warmup_steps: int = 0  # linear warm-up from lr / warmup_steps over the first steps (either schedule)
    batch_size: int = 8  # pairs per step and per process (paper: 8)
    epochs: int = 20  # passes over the training pairs
    max_steps: int | None = None  # stop after this many optimizer steps in all (None: epochs decide)
    time_limit_s: float | None = None  # also stop once this run has trained this long (wall clock)
    seed: int = 0  # head init, train/val split and the sampler's shuffling
    num_workers: int = 0  # DataLoader worker processes
    units: str = "pixels"  # "pixels" (exact warp, runtime units) or "reference" (authors)
    loss: LossWeights = LossWeights()  # every loss weight (export.standin_losses); the default is the authors' loss
    out_dir: str = "runs/dtd-train"  # last.pth, best.pth and the JSON-lines log go here
    val_fraction: float = 0.05  # held out of the training set when no val_dataset is given
    val_every: int = 0  # validate every this many steps; 0: at the end of each epoch
    val_at_start: bool = True  # also validate the initial model (step 0 of a fresh run)
    save_every: int = 0  # write last.pth every this many steps; 0: at each epoch end (and the end)
    log_every: int = 1  # one JSON line per this many steps
    deterministic: bool = False  # torch.use_deterministic_algorithms(True) for the run
    device: str | None = None  # None: cuda:LOCAL_RANK when CUDA is available, else cpu
    progress: bool | None = None  # progress bar on stderr; None: when stderr is a terminal
    cache_features: str | None = None  # folder of the frozen encoder's feature cache (export.feature_cache)
    cache_dtype: str = "float16"  # dtype of the cached features: "float16" or "float32" (bit-exact at batch 1)

    def __post_init__(self) -> None:
        if self.units not in UNITS:
            raise UsageError(f"units={self.units!r}, expected one of {UNITS}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UsageError(f"lr must be a positive number, got {self.lr}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise UsageError(f"lr_schedule={self.lr_schedule!r}, expected one of {LR_SCHEDULES}")
        for name in ("batch_size", "epochs", "log_every"):
            if getattr(self, name) < 1:
                raise UsageError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("num_workers", "val_every", "save_every", "warmup_steps"):
            if getattr(self, name) < 0:
                raise UsageError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.time_limit_s is not None and not self.time_limit_s > 0:
            raise UsageError(f"time_limit_s must be > 0 or None, got {self.time_limit_s}")
        if self.max_steps is not None and self.max_steps < 1:
            raise UsageError(f"max_steps must be >= 1 or None, got {self.max_steps}")
        if isinstance(self.loss, Mapping):  # to_dict's form, e.g. read back from JSON
            object.__setattr__(self, "loss", LossWeights.from_dict(self.loss))
        if not isinstance(self.loss, LossWeights):
            raise UsageError(f"loss must be a LossWeights or its to_dict(), got {self.loss!r}")
        self.loss.check_units(self.units)
        if not 0.0 <= self.val_fraction < 1.0:
            raise UsageError(f"val_fraction must lie in [0, 1), got {self.val_fraction}")
        if self.cache_dtype not in ("float16", "float32"):
            raise UsageError(f"cache_dtype={self.cache_dtype!r}, expected 'float16' or 'float32'")

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["loss"] = self.loss.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        """:meth:`to_dict`'s form, or that of a checkpoint's ``extra["train_config"]`` or a results
        file written before :class:`LossWeights`: its flat loss entries (``beta1``, ``beta_coarse``,
        ``photo_pyramid``, ...) are read into ``loss`` (:meth:`LossWeights.split_record`)."""
        loss, rest = LossWeights.split_record(d)
        unknown = sorted(set(rest) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise UsageError(f"unknown TrainConfig entries {unknown}")
        return cls(**rest, loss=loss)

    def lr_at(self, step: int, total_steps: int) -> float:
        """Learning rate of optimizer step ``step`` (0-based) of a run of ``total_steps`` steps.

        "constant": ``lr``. "cosine": ``lr * (1 + cos(pi * step / total_steps)) / 2``, from ``lr``
        at step 0 towards 0 at the end. Warm-up multiplies by ``(step + 1) / warmup_steps`` while
        ``step < warmup_steps``. A function of the step alone, so a resumed run continues the curve.
        """
        lr = self.lr
        if self.lr_schedule == "cosine":
            lr *= 0.5 * (1.0 + math.cos(math.pi * min(step, total_steps) / max(total_steps, 1)))
        if step < self.warmup_steps:
            lr *= (step + 1) / self.warmup_steps
        return lr


@dataclass(frozen=True)
class TrainResult:
    """What a run ends with. ``model`` is the trained network (unwrapped, in train mode)."""

    model: DTDNet
    config: DTDConfig
    step: int  # optimizer steps taken in all (resumed runs included)
    epoch: int  # completed epochs
    last_checkpoint: Path | None  # None on ranks other than 0
    best_checkpoint: Path | None
    best_val_loss: float | None
    last_train_loss: float | None  # total loss of the last step (mean over processes)
    log_path: Path | None


# ---------------------------------------------------------------------------------------------
# losses of one batch


def training_intrinsics(cfg: DTDConfig, height: int, width: int, batch: int = 1, *,
                        dtype=torch.float32, device=None) -> torch.Tensor:
    """K (B, 3, 3) for the reference-unit warp: the authors' RobotCar K at ``height`` x ``width``
    with fx = fy = ``cfg.reference_focal_px * width / cfg.input_width``.

    With the unit-baseline pose the warp shifts a pixel by ``fx * disp / 100`` =
    ``cfg.px_per_unit(width) * disp``, so the loss and the exported units agree for every
    config (at the default 192x320 this is the authors' training K exactly).
    """
    k = reference_intrinsics(height, width, batch, dtype=torch.float64)  # [B, 3, 3]
    fx = cfg.reference_focal_px * width / cfg.input_width
    k[:, 0, 0] = fx
    k[:, 1, 1] = fx
    return k.to(dtype=dtype, device=device)


def step_losses(model: torch.nn.Module, cfg: DTDConfig, left: torch.Tensor, right: torch.Tensor, *,
                units: str, weights: LossWeights = LossWeights(), K: torch.Tensor | None = None,
                pose: torch.Tensor | None = None,
                features: tuple[torch.Tensor, torch.Tensor] | None = None,
                gt: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[dict[str, torch.Tensor], dict]:
    """Training forward and every loss term for one batch.

    Args:
        model: a DTDNet (or DDP around one) in train mode.
        cfg: its config (reference units take fx from it, see :func:`training_intrinsics`).
        left, right: [0, 1] RGB of shape (B, 3, H, W).
        units: "pixels" or "reference" (the predictions are read in these units).
        weights: every loss weight (the default: the authors' loss).
        K, pose: reference units only; default ``training_intrinsics`` and the unit-baseline pose.
        features: the batch's cached encoder features (:func:`export.feature_cache.batch_features`),
            None to run the encoder.
        gt: (ground-truth disparity in pixels, valid mask), each (B, 1, H, W), for the supervised
            term (``weights.supervised_weight`` > 0, our addition); None: no ground truth.

    Returns (losses of :func:`export.standin_losses.training_losses`, the model's output dict).
    """
    out = model(left, right, features=features) if features is not None else model(left, right)
    if units == "reference" and K is None:
        b, _, h, w = left.shape
        K = training_intrinsics(cfg, h, w, b, dtype=left.dtype, device=left.device)
    losses = training_losses(out["preds"], left, right, out["nn_distance_fine"], units=units, K=K, pose=pose,
                             weights=weights, nn_distance_coarse=out["nn_distance_coarse"],
                             match_prob=out["global_match_prob"] if weights.match_photo_weight > 0 else None,
                             match_block=2 * cfg.patch_stride,  # a 1/8 cell: two strided patches
                             gt_disp=gt[0] if gt is not None else None, gt_valid=gt[1] if gt is not None else None)
    return losses, out


def batch_gt(batch: Mapping[str, torch.Tensor], device) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(``disp`` in pixels, ``valid``), each (B, 1, H, W), of a collated batch whose every item has
    ground truth; None otherwise (:func:`collate_pairs` drops them when one item lacks them)."""
    if "disp" not in batch:
        return None
    disp = batch["disp"].to(device)  # [B, 1, H, W] pixels, positive, left-referenced
    valid = batch["valid"].to(device) if "valid" in batch else torch.ones_like(disp, dtype=torch.bool)
    return disp, valid


def loss_record(losses: Mapping[str, torch.Tensor], prefix: str = "") -> dict[str, float]:
    """Flat floats for a log line: photo_0..3, smooth_0..3, distance, photo_sum, smooth_sum, total
    (and photo_pyramid_<prediction>_<factor index> when the pyramid terms are on)."""
    rec: dict[str, float] = {}
    for key, value in losses.items():
        v = value.detach().double().cpu()
        if v.dim() == 0:
            rec[prefix + key] = float(v)
        elif v.dim() == 1:
            rec.update({f"{prefix}{key}_{i}": float(x) for i, x in enumerate(v.tolist())})
        else:
            rec.update({f"{prefix}{key}_{i}_{j}": float(x) for i, row in enumerate(v.tolist())
                        for j, x in enumerate(row)})
    return rec


# ---------------------------------------------------------------------------------------------
# data


def collate_pairs(items: Sequence[Mapping[str, Any]]) -> dict[str, torch.Tensor]:
    """Stack ``left``/``right`` (B, 3, H, W) and, where every item has them, ``disp``/``valid`` (B, 1, H, W)
    and the cached features ``feat_coarse``/``feat_fine`` (B, 2, C, h, w)."""
    batch = {k: torch.stack([it[k] for it in items]) for k in ("left", "right")}  # [B, 3, H, W]
    for k in ("disp", "valid", "feat_coarse", "feat_fine"):
        if all(k in it for it in items):
            batch[k] = torch.stack([it[k] for it in items])  # [B, 1, H, W]
    return batch


class ResumableSampler(DistributedSampler):
    """DistributedSampler (also for one process) that can start ``start`` samples into an epoch.

    Epoch ``e`` is the permutation of ``torch.Generator().manual_seed(seed + e)``, padded to a
    multiple of the number of processes and dealt out by rank, so where a run stopped fixes
    exactly what comes next.
    """

    def __init__(self, dataset: Dataset, num_replicas: int, rank: int, seed: int, shuffle: bool = True) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self.start = 0

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())
        return iter(indices[self.start:])

    def __len__(self) -> int:
        return max(self.num_samples - self.start, 0)


def split_dataset(dataset: Dataset, val_fraction: float, seed: int) -> tuple[Dataset, Dataset | None]:
    """A seeded split into (train, val); no val when the fraction is 0 or the set has one pair."""
    n = len(dataset)
    if val_fraction <= 0 or n < 2:
        return dataset, None
    n_val = min(max(1, int(round(val_fraction * n))), n - 1)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed)).tolist()
    return Subset(dataset, sorted(perm[n_val:])), Subset(dataset, sorted(perm[:n_val]))


# ---------------------------------------------------------------------------------------------
# distributed set-up


@dataclass(frozen=True)
class _Dist:
    rank: int
    world: int
    device: torch.device
    owns_group: bool  # this call initialised the process group and destroys it


def _setup_distributed(device: str | None) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available()
    if device is not None:
        dev = torch.device(device)
    else:
        dev = torch.device(f"cuda:{local_rank}") if cuda else torch.device("cpu")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    owns = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
        owns = True
    if dist.is_initialized():
        return _Dist(dist.get_rank(), dist.get_world_size(), dev, owns)
    return _Dist(0, 1, dev, False)


# ---------------------------------------------------------------------------------------------
# model construction, checkpoint state


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
        "numpy_pos": int(np_state[2]),
        "python": list(random.getstate()[1]),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", state["numpy"].numpy().astype(np.uint32), state["numpy_pos"], 0, 0.0))
    random.setstate((3, tuple(state["python"]), None))
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def _same_architecture(a: DTDConfig, b: DTDConfig) -> bool:
    return a.replace(disparity_units="pixels", extra={}) == b.replace(disparity_units="pixels", extra={})


def build_model(model_cfg: DTDConfig | None, train_cfg: TrainConfig, dino_weights=None, init_checkpoint=None,
                resume_payload: Mapping[str, Any] | None = None, resume_path=None) -> tuple[DTDNet, str | None]:
    """The network to train, its head and encoder loaded; returns (model, DINO sha256 or None).

    The architecture comes from the resumed or initialising package checkpoint when there is one
    (``model_cfg`` must then be None or the same architecture), else from ``model_cfg``. The
    disparity units become ``train_cfg.units`` (a resumed run must keep its units).
    """
    head_state, extra, source = None, {}, None
    cfg = model_cfg
    if resume_payload is not None:
        ckpt_cfg = DTDConfig.from_dict(resume_payload["config"])
        if model_cfg is not None and not _same_architecture(model_cfg, ckpt_cfg):
            raise UsageError(f"the architecture given differs from the one in {str(resume_path)!r}; "
                             "a resumed run takes its architecture from the checkpoint")
        if ckpt_cfg.disparity_units != train_cfg.units:
            raise UsageError(f"{str(resume_path)!r} trains in {ckpt_cfg.disparity_units!r} units, "
                             f"not {train_cfg.units!r}; resume with the same units")
        cfg, head_state, extra, source = ckpt_cfg, resume_payload["model"], dict(resume_payload.get("extra", {})), resume_path
    elif init_checkpoint is not None:
        ckpt = init_checkpoint if isinstance(init_checkpoint, Checkpoint) else Checkpoint.read(init_checkpoint)
        head_state, ckpt_cfg, source = ckpt.head_state, ckpt.config, ckpt.path
        if ckpt_cfg is not None:
            if model_cfg is not None and not _same_architecture(model_cfg, ckpt_cfg):
                raise UsageError(f"the architecture given differs from the one in {str(source)!r}; "
                                 "the checkpoint's is used, so give none")
            cfg = ckpt_cfg
            extra = dict(ckpt.extra)
            extra.pop("encoder_sha256", None)  # a fine-tune may use any DINO file
        if cfg is not None and cfg.disparity_units != train_cfg.units:
            log.warning("%s was trained in %r units; fine-tuning in %r units rescales its output by %g",
                        source, cfg.disparity_units, train_cfg.units,
                        cfg.px_per_unit() / cfg.replace(disparity_units=train_cfg.units).px_per_unit())
    cfg = (cfg or DTDConfig()).replace(disparity_units=train_cfg.units)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(train_cfg.seed)
        model = DTDNet(cfg)
    digest = load_encoder_for_checkpoint(model, dino_weights, extra, source)
    if head_state is not None:
        load_head_weights(model, head_state, source)
    return model, digest


# ---------------------------------------------------------------------------------------------
# validation


@torch.no_grad()
def evaluate(model: DTDNet, dataset: Dataset, train_cfg: TrainConfig, device: torch.device | str = "cpu",
             batch_size: int | None = None) -> dict[str, float]:
    """Mean loss terms over ``dataset`` (``val_<term>``) and, where items carry ground truth
    ``disp`` (pixels) and ``valid``, ``val_epe_px``: mean |disparity - gt| in pixels over valid pixels.

    Runs the training forward (the model stays in train mode) without gradients.
    """
    loader = DataLoader(dataset, batch_size=batch_size or train_cfg.batch_size, shuffle=False,
                        num_workers=train_cfg.num_workers, collate_fn=collate_pairs)
    sums: dict[str, float] = {}
    n_pairs, err_sum, err_count = 0, 0.0, 0
    for batch in loader:
        left, right = batch["left"].to(device), batch["right"].to(device)
        truth = batch_gt(batch, device)  # (disp [B, 1, H, W] px, valid) or None
        losses, out = step_losses(model, model.config, left, right, units=train_cfg.units, weights=train_cfg.loss,
                                  features=batch_features(batch, device), gt=truth)
        b = left.shape[0]
        for k, v in loss_record(losses, "val_").items():
            sums[k] = sums.get(k, 0.0) + v * b
        n_pairs += b
        if truth is not None:
            gt, valid = truth
            err = (out["disparity"] - gt).abs()[valid]
            err_sum += float(err.double().sum())
            err_count += int(err.numel())
    rec = {k: v / n_pairs for k, v in sums.items()}
    if err_count:
        rec["val_epe_px"] = err_sum / err_count
    return rec


# ---------------------------------------------------------------------------------------------
# the loop


def _reduce_mean(values: torch.Tensor, world: int) -> torch.Tensor:
    if world > 1:
        values = values.clone()
        dist.all_reduce(values)
        values /= world
    return values


class _RunLog:
    """JSON-lines log on rank 0 (appended, flushed per line); a no-op elsewhere."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._fh = open(path, "a", encoding="utf-8") if path is not None else None

    def write(self, record: Mapping[str, Any]) -> None:
        if self._fh is not None:
            self._fh.write(json.dumps(record, sort_keys=True) + "\n")
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def train(model_cfg: DTDConfig | None, train_cfg: TrainConfig, dataset: Dataset, val_dataset: Dataset | None = None,
          dino_weights: str | os.PathLike | None = None, resume: str | os.PathLike | None = None, *,
          init_checkpoint: str | os.PathLike | Checkpoint | None = None) -> TrainResult:
    """Train the DTD head on ``dataset`` (items with ``left``/``right`` (3, H, W) in [0, 1]).

    Args:
        model_cfg: architecture of a new model; None to take it from ``resume``/``init_checkpoint``.
            Its ``disparity_units`` is replaced by ``train_cfg.units``.
        train_cfg: see :class:`TrainConfig`.
        dataset: training pairs at the model's input size.
        val_dataset: validation pairs; None holds out ``train_cfg.val_fraction`` of ``dataset``.
        dino_weights: the official DINO file for the encoder; None gives a seeded random encoder
            (tests, reduced-encoder runs), whose weights then go into every checkpoint.
        resume: a ``last.pth`` (or ``best.pth``) of this trainer: continues exactly where it stopped.
        init_checkpoint: initial head weights (the authors' checkpoint or one of ours): a path, or the
            :class:`~export.checkpoints.Checkpoint` already read from it (read once, as dtd-train does).

    Returns a :class:`TrainResult`. Writes ``last.pth``, ``best.pth`` (lowest validation total
    loss; lowest training total loss over the interval when there is no validation set) and
    ``train_log.jsonl`` into ``train_cfg.out_dir`` (rank 0 only).
    """
    if resume is not None and init_checkpoint is not None:
        raise UsageError("give either resume or init_checkpoint, not both")
    ctx = _setup_distributed(train_cfg.device)
    deterministic = torch.are_deterministic_algorithms_enabled()
    try:
        if train_cfg.deterministic:
            torch.use_deterministic_algorithms(True)
        return _train(model_cfg, train_cfg, dataset, val_dataset, dino_weights, resume, init_checkpoint, ctx)
    finally:
        torch.use_deterministic_algorithms(deterministic)
        if ctx.owns_group:
            dist.destroy_process_group()


def _with_feature_cache(model: DTDNet, train_cfg: TrainConfig, train_set: Dataset, val_set: Dataset | None,
                        ctx: _Dist) -> tuple[Dataset, Dataset | None]:
    """Fill the feature cache with every training and validation pair (rank 0; the others wait)
    and wrap both sets so their items carry the cached features."""
    cache = FeatureCache(train_cfg.cache_features, model, train_cfg.cache_dtype)
    if ctx.rank == 0:
        t0 = time.perf_counter()
        counts = [cache.fill(s) for s in (train_set, val_set) if s is not None]
        log.info("feature cache: %d pairs computed in %.1f s", sum(c["computed"] for c in counts),
                 time.perf_counter() - t0)
    if ctx.world > 1:
        dist.barrier()
    return CachedFeatures(train_set, cache), (CachedFeatures(val_set, cache) if val_set is not None else None)


@dataclass
class _State:
    """Where a run stands; everything the loop changes lives here (saved into checkpoints)."""

    step: int = 0  # optimizer steps taken in all
    epoch: int = 0  # completed epochs
    samples_in_epoch: int = 0  # samples of the current epoch consumed (this process)
    best: float | None = None  # lowest validation score so far
    saved_step: int = -1  # step of the last LAST checkpoint written
    val_step: int = -1  # step of the last validation
    interval: list[float] = field(default_factory=list)  # training losses since the last validation
    last_loss: float | None = None  # total loss of the last step (mean over processes)


def _resume_into(optimizer: torch.optim.Optimizer, payload: Mapping[str, Any], train_cfg: TrainConfig,
                 ctx: _Dist) -> _State:
    """Optimizer state, counters and RNG states of a resumed checkpoint (the lr is this run's:
    :meth:`TrainConfig.lr_at` sets it before every step)."""
    optimizer.load_state_dict(payload["optimizer"])
    for group in optimizer.param_groups:  # the lr of this run, not the stored one
        group["lr"] = train_cfg.lr
    extra = payload.get("extra", {})
    state = _State(step=int(payload["step"]), epoch=int(extra.get("epoch", 0)),
                   samples_in_epoch=int(extra.get("samples_in_epoch", 0)), best=extra.get("best_loss"))
    if int(extra.get("world_size", ctx.world)) != ctx.world:
        log.warning("resuming a %s-process run on %d processes: the data order is not the original one",
                    extra.get("world_size"), ctx.world)
    if "rng" in extra:
        _set_rng_state(extra["rng"])
    return state


def _step_record(losses: Mapping[str, torch.Tensor], world: int) -> dict[str, float]:
    """:func:`loss_record` of the loss terms averaged over the processes (one all-reduce)."""
    keys = list(losses)
    flat = torch.cat([losses[k].detach().reshape(-1) for k in keys])  # [n_terms], e.g. photo -> 4
    flat = _reduce_mean(flat, world)
    parts = flat.split([losses[k].numel() for k in keys])
    return loss_record({k: part.reshape(losses[k].shape) for k, part in zip(keys, parts)})


def _output_dir(train_cfg: TrainConfig, rank0: bool) -> Path:
    out_dir = Path(train_cfg.out_dir)
    if rank0:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"cannot create the output folder {out_dir}: {e}") from None
    return out_dir


class _Run:
    """One training run: the model, optimizer, data and log it works with, and its :class:`_State`.

    Built by :meth:`start`; :meth:`loop` trains until the step budget or the time limit; rank 0
    validates and saves. The trained result is read from ``model`` and ``state`` by the caller.
    """

    def __init__(self, model: DTDNet, digest: str | None, train_cfg: TrainConfig, ctx: _Dist,
                 optimizer: torch.optim.Optimizer, train_set: Dataset, val_set: Dataset | None,
                 payload: Mapping[str, Any] | None) -> None:
        self.model, self.cfg, self.train_cfg, self.ctx, self.optimizer = model, model.config, train_cfg, ctx, optimizer
        self.net: torch.nn.Module = model
        if ctx.world > 1:
            self.net = torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
        self.rank0 = ctx.rank == 0
        self.val_set = val_set
        self.sampler = ResumableSampler(train_set, ctx.world, ctx.rank, train_cfg.seed)
        total = train_cfg.epochs * math.ceil(self.sampler.num_samples / train_cfg.batch_size)
        self.total_steps = min(total, train_cfg.max_steps) if train_cfg.max_steps is not None else total
        self.state = _resume_into(optimizer, payload, train_cfg, ctx) if payload is not None else _State()
        self.out_dir = _output_dir(train_cfg, self.rank0)
        self.runlog = _RunLog(self.out_dir / LOG_NAME if self.rank0 else None)
        self.keep_encoder = digest is None or not self.cfg.freeze_encoder
        self.digest = digest
        self.loader_gen = torch.Generator()
        self.loader = DataLoader(train_set, batch_size=train_cfg.batch_size, sampler=self.sampler,
                                 collate_fn=collate_pairs, num_workers=train_cfg.num_workers,
                                 generator=self.loader_gen, pin_memory=ctx.device.type == "cuda")
        self.t_run = 0.0
        self.lr = train_cfg.lr  # of the last step

    @classmethod
    def start(cls, model_cfg, train_cfg: TrainConfig, dataset, val_dataset, dino_weights, resume, init_checkpoint,
              ctx: _Dist) -> "_Run":
        payload = read_package_checkpoint(resume) if resume is not None else None
        model, digest = build_model(model_cfg, train_cfg, dino_weights, init_checkpoint, payload, resume)
        model.to(ctx.device)
        model.train()
        params = model.trainable_parameters()
        if not params:
            raise UsageError("the model has no trainable parameters")
        optimizer = torch.optim.Adam(params, lr=train_cfg.lr, weight_decay=0.0)
        if val_dataset is None:
            train_set, val_set = split_dataset(dataset, train_cfg.val_fraction, train_cfg.seed)
        else:
            train_set, val_set = dataset, val_dataset
        if train_cfg.cache_features is not None:
            train_set, val_set = _with_feature_cache(model, train_cfg, train_set, val_set, ctx)
        return cls(model, digest, train_cfg, ctx, optimizer, train_set, val_set, payload)

    # --- checkpoints and validation (rank 0) ------------------------------------------------
    def save(self, name: str) -> Path:
        st = self.state
        extra = {"train_config": self.train_cfg.to_dict(), "epoch": st.epoch, "samples_in_epoch": st.samples_in_epoch,
                 "best_loss": st.best, "world_size": self.ctx.world, "rng": _rng_state()}
        if self.keep_encoder:
            extra["encoder_state"] = {k: v.detach().cpu() for k, v in self.model.encoder.state_dict().items()}
        else:
            extra["encoder_sha256"] = self.digest
        path = self.out_dir / name
        save_checkpoint(path, self.model, self.cfg, optimizer=self.optimizer, step=st.step, extra=extra)
        return path

    def save_last(self) -> None:
        self.save(LAST)
        self.state.saved_step = self.state.step

    def validate(self) -> None:
        """Log the validation losses (or the mean training loss of the interval); keep best.pth."""
        st = self.state
        if self.val_set is not None:
            rec = evaluate(self.model, self.val_set, self.train_cfg, self.ctx.device)
            score = rec["val_total"]
        elif st.interval:
            rec, score = {}, float(np.mean(st.interval))
        else:
            return
        st.interval = []
        st.val_step = st.step
        self.runlog.write({"kind": "val", "step": st.step, "epoch": st.epoch, "time": time.time(), **rec})
        if st.best is None or score < st.best:
            st.best = score
            self.save(BEST)
            log.info("step %d: best loss %.6g, saved %s", st.step, score, self.out_dir / BEST)

    # --- the loop -----------------------------------------------------------------------------
    def out_of_time(self) -> bool:
        if self.train_cfg.time_limit_s is None:
            return False
        late = torch.tensor([time.perf_counter() - self.t_run >= self.train_cfg.time_limit_s], device=self.ctx.device)
        return bool(_reduce_mean(late.float(), self.ctx.world) > 0)  # every process stops at the same step

    def train_step(self, batch: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """One optimizer step on ``batch``; returns the loss record (mean over processes)."""
        tc, dev = self.train_cfg, self.ctx.device
        left = batch["left"].to(dev, non_blocking=True)
        right = batch["right"].to(dev, non_blocking=True)
        self.optimizer.zero_grad(set_to_none=True)
        self.lr = tc.lr_at(self.state.step, self.total_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr
        losses, _ = step_losses(self.net, self.cfg, left, right, units=tc.units, weights=tc.loss,
                                features=batch_features(batch, dev), gt=batch_gt(batch, dev))
        losses["total"].backward()
        self.optimizer.step()
        self.state.step += 1
        self.state.samples_in_epoch += left.shape[0]
        return _step_record(losses, self.ctx.world)

    def after_step(self, rec: Mapping[str, float], pairs_per_s: float, bar) -> None:
        st, tc = self.state, self.train_cfg
        st.last_loss = rec["total"]
        st.interval.append(st.last_loss)
        if not self.rank0:
            return
        if st.step % tc.log_every == 0 or st.step == self.total_steps:
            self.runlog.write({"kind": "train", "step": st.step, "epoch": st.epoch, "lr": self.lr,
                               "pairs_per_s": pairs_per_s, "time": time.time(),
                               "elapsed_s": time.perf_counter() - self.t_run, **rec})
        bar.set_description_str(f"loss {rec['total']:.4f} (photo {rec['photo_sum']:.4f} dist {rec['distance']:.4f} "
                                f"smooth {rec['smooth_sum']:.4f}) {pairs_per_s:.1f} pairs/s")
        bar.update()
        if tc.val_every and st.step % tc.val_every == 0:
            self.validate()
        if tc.save_every and st.step % tc.save_every == 0:
            self.save_last()

    def epoch(self, bar) -> None:
        """Train from the current position to the end of the epoch (or the step/time budget)."""
        st, tc = self.state, self.train_cfg
        self.sampler.set_epoch(st.epoch)
        self.sampler.start = st.samples_in_epoch
        self.loader_gen.manual_seed(tc.seed + st.epoch)
        t0 = time.perf_counter()
        for batch in self.loader:
            rec = self.train_step(batch)
            t1 = time.perf_counter()
            pairs_per_s = batch["left"].shape[0] * self.ctx.world / max(t1 - t0, 1e-9)
            t0 = t1
            self.after_step(rec, pairs_per_s, bar)
            if st.step >= self.total_steps or self.out_of_time():
                break
        if st.samples_in_epoch >= self.sampler.num_samples:
            st.epoch += 1
            st.samples_in_epoch = 0
            if self.rank0:
                if not tc.val_every:
                    self.validate()
                if not tc.save_every:
                    self.save_last()

    def loop(self) -> None:
        """Train until the step budget or the time limit, then validate and save once more (rank 0)."""
        st = self.state
        if self.rank0 and st.step == 0 and self.train_cfg.val_at_start and self.val_set is not None:
            self.validate()
        bar = progress_bar(self.total_steps, "train", enabled=self.train_cfg.progress if self.rank0 else False)
        bar.update(min(st.step, self.total_steps))
        self.t_run = time.perf_counter()
        try:
            while st.step < self.total_steps and not self.out_of_time():
                self.epoch(bar)
            if self.rank0:
                if st.val_step != st.step:
                    self.validate()
                if st.saved_step != st.step:
                    self.save(LAST)
        finally:
            bar.close()
            self.runlog.close()


def _train(model_cfg, train_cfg: TrainConfig, dataset, val_dataset, dino_weights, resume, init_checkpoint,
           ctx: _Dist) -> TrainResult:
    run = _Run.start(model_cfg, train_cfg, dataset, val_dataset, dino_weights, resume, init_checkpoint, ctx)
    run.loop()
    if ctx.world > 1:
        dist.barrier()
    st = run.state
    return TrainResult(model=run.model, config=run.cfg, step=st.step, epoch=st.epoch,
                       last_checkpoint=run.out_dir / LAST if run.rank0 else None,
                       best_checkpoint=run.out_dir / BEST if run.rank0 else None,
                       best_val_loss=st.best, last_train_loss=st.last_loss, log_path=run.runlog.path)
