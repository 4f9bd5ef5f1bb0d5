"""Torch side of dtd-runtime: model, checkpoints, losses, training and ONNX export.

The public entry point is :func:`load_model`.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

from dtd_runtime.errors import UsageError
from export.config import DTDConfig
from export.model import DTDNet

__all__ = ["DTDConfig", "DTDNet", "LoadedModel", "load_model"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoadedModel:
    """A model with where its weights came from (file name -> sha256)."""

    model: DTDNet
    config: DTDConfig
    sources: dict[str, str] = field(default_factory=dict)
    trained: bool = False  # False when the head is randomly initialised


def load_model(dino_weights: str | os.PathLike | None = None, checkpoint: str | os.PathLike | None = None,
               config: DTDConfig | None = None, *, random_encoder: bool = False,
               details: bool = False) -> DTDNet | LoadedModel:
    """Build the DTD network and load its weights from local files.

    Args:
        dino_weights: official ``dino_deitsmall8_pretrain.pth`` (or ``dinov2_vits14_pretrain.pth``
            with ``config=DTDConfig.dinov2_vits14()``). Required unless ``random_encoder``.
        checkpoint: the authors' DTD checkpoint (keys ``model.*``) or one of ours (weights +
            config; with the encoder's weights too when training changed or drew them, and then
            ``dino_weights`` must be omitted). Without it the head is randomly initialised.
        config: architecture; taken from the checkpoint when it carries one (ours), else
            :class:`DTDConfig` defaults, which match the authors' test.py (no input normalisation).
        random_encoder: allow a randomly initialised encoder (tests, latency work).
        details: return a :class:`LoadedModel` with the sources' SHA-256 instead of the module.

    Returns the module in eval mode. Its forward takes left/right RGB in [0, 1] of shape
    (B, 3, H, W) and returns ``disparity`` (B, 1, H, W) in input pixels (positive,
    left-referenced) and ``mask``; see :meth:`DTDNet.forward`.
    """
    from export.checkpoints import (head_state_from, is_package_checkpoint, load_encoder_for_checkpoint,
                                    load_encoder_weights, load_head_weights, read_weights_file)

    sources: dict[str, str] = {}
    head_state = None
    extra: dict = {}
    if checkpoint is not None:
        obj, digest = read_weights_file(checkpoint)
        if is_package_checkpoint(obj) and isinstance(obj.get("extra"), dict):
            extra = obj["extra"]
        head_state, ckpt_config, layout = head_state_from(obj, checkpoint)
        sources[os.path.basename(str(checkpoint))] = digest
        if ckpt_config is not None:
            if config is not None and config != ckpt_config:
                raise UsageError(f"config given differs from the one stored in {str(checkpoint)!r}; "
                                 "omit config to use the checkpoint's")
            config = ckpt_config
        log.info("DTD checkpoint %s: %s layout", checkpoint, layout)
    config = config or DTDConfig()
    model = DTDNet(config)
    if "encoder_state" in extra or "encoder_sha256" in extra:  # trained encoder, or the DINO file it needs
        digest = load_encoder_for_checkpoint(model, dino_weights, extra, checkpoint)
        if digest is not None:
            sources[os.path.basename(str(dino_weights))] = digest
    elif dino_weights is not None:
        sources[os.path.basename(str(dino_weights))] = load_encoder_weights(model.encoder, dino_weights)
    elif not random_encoder:
        raise UsageError("dino_weights is required (the official DINO checkpoint file); "
                         "pass random_encoder=True for an untrained encoder")
    if head_state is not None:
        load_head_weights(model, head_state, checkpoint)
    model.eval()
    if details:
        return LoadedModel(model=model, config=config, sources=sources, trained=head_state is not None)
    return model

