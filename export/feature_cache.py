"""On-disk cache of frozen-encoder features, so a training step after the first epoch costs only the head.

With ``DTDConfig.freeze_encoder`` the encoder's output depends only on the image it sees, so the
tensors at the encoder/head boundary (:meth:`export.model.DTDNet.encode`; ``encoder_coarse`` /
``encoder_fine`` in the ONNX export) are computed once per image and read back memory-mapped.
With ``trainable_encoder_blocks`` = N > 0 (the last N blocks trained with the head) the cache
holds what the frozen part computes (:meth:`export.model.DTDNet.encode_frozen`): the fine
feature and the coarse-branch tokens entering the first trained block; the trained blocks run
every step.

Layout of a cache folder::

    manifest.json            format, dtype, and one record per encoder context (see below)
    <key>.coarse.npy         (C_enc, H/8, W/8) of one image, in the manifest's dtype
    <key>.fine.npy           (C_enc, H/4 + 1, W/4 + 1) (the encoder's zero-padded fine grid)
    <key>.coarse_in.npy      instead of coarse.npy with trained encoder blocks: (1 + H/8*W/8, C_enc),
                             the tokens (CLS first) entering the first trained block

``key`` = sha256 of (the frozen encoder weights' sha256, the input size H x W, the input normalisation,
the number of trained blocks when not 0, the image's float32 bytes), so a changed image, encoder or size is a different key, never a
stale hit. ``dtype`` is "float32" (bit-exact: the head sees the same numbers as without the
cache when the training batch is one pair, see below) or "float16" (half the disk and memory;
the features are rounded to fp16 before the head casts them back to fp32). One folder has one
dtype; opening it with another is a :class:`UsageError`.

Exactness: the cache computes one pair per encoder call (the two views of a pair in one batch,
as the model does). Training with ``batch_size=1`` then feeds the head bit-identical features;
with larger batches the encoder's batched matmuls may round differently from the one-pair
calls (relative differences of order 1e-7 in fp32).

Augmentations: the trainer applies none. Any dataset-side change of the images (crop, flip,
colour jitter) changes the content hash: the item then misses the cache and its batch runs the
encoder live (counted as a bypass in the log), so the cache is never wrong, only slower.
Random per-epoch augmentations therefore gain nothing from the cache.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch.utils.data import Dataset

from dtd_runtime.errors import InputError, OutputError, UsageError
from dtd_runtime.io.files import atomic_output, write_bytes_atomic

log = logging.getLogger(__name__)

FORMAT = "dtd-feature-cache/1"
DTYPES = ("float16", "float32")
MANIFEST = "manifest.json"


def encoder_sha256(encoder: torch.nn.Module) -> str:
    """sha256 over the encoder's frozen state (names, dtypes, shapes and fp32 values, in key order);
    the blocks trained with the head (``trainable_encoder_blocks``) are left out, so the key of an
    image stays the same while they train and across resumed runs."""
    digest = hashlib.sha256()
    trained = set(encoder.trained_block_keys()) if hasattr(encoder, "trained_block_keys") else set()
    for name, value in sorted(encoder.state_dict().items()):
        if name in trained:
            continue
        t = value.detach().cpu().contiguous()
        digest.update(f"{name}|{t.dtype}|{tuple(t.shape)}".encode())
        digest.update(t.float().numpy().tobytes())
    return digest.hexdigest()


class FeatureCache:
    """Features of one frozen encoder in ``root`` (created if missing), stored as ``dtype``.

    Args:
        root: the cache folder.
        model: the DTDNet whose :meth:`encode` fills the cache (its encoder must be frozen).
        dtype: "float16" or "float32" (stated in the manifest).
    """

    def __init__(self, root: str | os.PathLike, model: torch.nn.Module, dtype: str = "float16") -> None:
        if dtype not in DTYPES:
            raise UsageError(f"feature cache dtype={dtype!r}, expected one of {DTYPES}")
        if not model.config.freeze_encoder:
            raise UsageError("the feature cache needs a frozen encoder (DTDConfig.freeze_encoder=True): "
                             "a trained encoder's features change every step")
        self.root, self.model, self.dtype = Path(root), model, dtype
        cfg = model.config
        self.context = {"encoder_sha256": encoder_sha256(model.encoder), "encoder": cfg.encoder,
                        "input_size": [cfg.input_height, cfg.input_width], "normalization": cfg.normalization}
        self.trained_blocks = cfg.trainable_encoder_blocks
        if self.trained_blocks:  # another boundary (tokens), so another key; absent for 0 (older caches stay valid)
            self.context["trainable_encoder_blocks"] = self.trained_blocks
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"cannot create the feature cache folder {self.root}: {e}") from None
        self._write_manifest()
        self.hits = self.misses = 0

    def _write_manifest(self) -> None:
        path = self.root / MANIFEST
        manifest: dict[str, Any] = {"format": FORMAT, "dtype": self.dtype, "contexts": []}
        if path.is_file():
            try:
                manifest = json.loads(path.read_text())
            except (OSError, ValueError) as e:
                raise InputError(f"{path}: unreadable feature cache manifest ({e})") from None
            if manifest.get("format") != FORMAT:
                raise InputError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
            if manifest.get("dtype") != self.dtype:
                raise UsageError(f"the feature cache {self.root} holds {manifest.get('dtype')} features, "
                                 f"not {self.dtype}; use another folder")
        if self.context not in manifest["contexts"]:
            manifest["contexts"].append(self.context)
            manifest["layout"] = {"coarse": "<key>.coarse.npy (C, H/8, W/8)",
                                  "coarse_in": "<key>.coarse_in.npy (1 + H/8*W/8, C): tokens entering the first "
                                               "trained block (contexts with trainable_encoder_blocks)",
                                  "fine": "<key>.fine.npy (C, H/4+1, W/4+1)",
                                  "key": "sha256(encoder_sha256, HxW, normalization, float32 image bytes)"}
            write_bytes_atomic(path, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())

    def key(self, image: torch.Tensor) -> str:
        """Cache key of one (3, H, W) float image in [0, 1]."""
        digest = hashlib.sha256()
        c = self.context
        digest.update(f"{c['encoder_sha256']}|{c['input_size']}|{c['normalization']}|{tuple(image.shape)}".encode())
        if self.trained_blocks:
            digest.update(f"|trainable_encoder_blocks={self.trained_blocks}".encode())
        digest.update(image.detach().cpu().float().contiguous().numpy().tobytes())
        return digest.hexdigest()

    def _paths(self, key: str) -> tuple[Path, Path]:
        first = "coarse_in" if self.trained_blocks else "coarse"
        return self.root / f"{key}.{first}.npy", self.root / f"{key}.fine.npy"

    def get(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(coarse, fine) of one image as float32 tensors (copies of the memory-mapped files), or None;
        with trained encoder blocks (coarse_in, fine): see :meth:`DTDNet.encode_frozen`."""
        coarse_p, fine_p = self._paths(self.key(image))
        if not (coarse_p.is_file() and fine_p.is_file()):
            self.misses += 1
            return None
        self.hits += 1
        return tuple(torch.from_numpy(np.load(p, mmap_mode="r").astype(np.float32)) for p in (coarse_p, fine_p))

    def _store(self, key: str, coarse: torch.Tensor, fine: torch.Tensor) -> None:
        for path, value in zip(self._paths(key), (coarse, fine)):
            with atomic_output(path) as tmp:
                with open(tmp, "wb") as fh:
                    np.save(fh, value.detach().cpu().numpy().astype(self.dtype))

    @torch.no_grad()
    def fill(self, dataset: Dataset) -> dict[str, int]:
        """Compute and store the features of every pair of ``dataset`` not cached yet, one pair per
        encoder call. Returns counts: ``computed`` and ``cached`` pairs."""
        computed = cached = 0
        device = next(self.model.parameters()).device
        for i in range(len(dataset)):
            item = dataset[i]
            keys = [self.key(item[k]) for k in ("left", "right")]
            if all(p.is_file() for k in keys for p in self._paths(k)):
                cached += 1
                continue
            left, right = item["left"][None].to(device), item["right"][None].to(device)  # [1, 3, H, W]
            coarse, fine = self.model.encode_frozen(left, right)  # [2, C, h8, w8] (or [2, 1+h8*w8, C]), [2, C, h4, w4]
            for v, key in enumerate(keys):
                self._store(key, coarse[v], fine[v])
            computed += 1
        log.info("feature cache %s: %d pairs computed, %d already cached", self.root, computed, cached)
        return {"computed": computed, "cached": cached}


class CachedFeatures(Dataset):
    """``dataset`` with each item's cached encoder features added, where both views are cached:
    ``feat_coarse`` float32 (2, C, H/8, W/8) (with trained encoder blocks: the tokens entering the
    first, (2, 1 + H/8*W/8, C)) and ``feat_fine`` (2, C, H/4+1, W/4+1), left view first.
    Items that miss carry no feature keys (their batch runs the encoder)."""

    def __init__(self, dataset: Dataset, cache: FeatureCache) -> None:
        self.dataset, self.cache = dataset, cache

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict:
        item = dict(self.dataset[index])
        views = [self.cache.get(item[k]) for k in ("left", "right")]
        if all(v is not None for v in views):
            item["feat_coarse"] = torch.stack([v[0] for v in views])  # [2, C, h8, w8]
            item["feat_fine"] = torch.stack([v[1] for v in views])  # [2, C, h4, w4]
        return item


def batch_features(batch: Mapping[str, torch.Tensor], device) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The :meth:`DTDNet.encode_frozen` layout of a collated batch's cached features: (coarse (2B, C, h8, w8)
    or the coarse-branch tokens (2B, 1 + h8*w8, C), fine (2B, C, h4, w4)), the B left views first;
    None when the batch has none."""
    if "feat_coarse" not in batch:
        return None
    out = []
    for k in ("feat_coarse", "feat_fine"):
        f = batch[k].to(device)  # [B, 2, C, h, w] (tokens: [B, 2, N, C])
        out.append(torch.cat((f[:, 0], f[:, 1]), dim=0))  # [2B, C, h, w] (tokens: [2B, N, C]), left views first
    return out[0], out[1]
