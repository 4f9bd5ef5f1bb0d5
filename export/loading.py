"""Build the DTD network from local weight files: :func:`load_model` -> :class:`LoadedModel`.

The checkpoint is read and hashed once (:class:`export.checkpoints.Checkpoint`); the
:class:`LoadedModel` carries the network with what is known of its weights (the files used,
their sha256, and whether the head is trained, random or of unknown origin), which
``dtd-export`` writes into the ONNX metadata.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from typing import Any

from dtd_runtime.model.contract import WEIGHTS
from dtd_runtime.errors import UsageError
from export.checkpoints import Checkpoint, load_encoder_for_checkpoint, load_encoder_weights, load_head_weights
from export.config import DTDConfig
from export.model import DTDNet

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class LoadedModel:
    """A DTD network in eval mode with what is known of its weights.

    ``sources``: {file name: sha256} of the weight files used. ``weights``: the head's
    weights, "trained" only when the checkpoint says so (:attr:`Checkpoint.weights`),
    "random" when no checkpoint supplied them, "unknown" for a file that cannot tell
    (the authors' flat layout). ``provenance``: where the encoder and the head came from
    (``{"encoder": "dino_weights" | "checkpoint" | "random", "head": "checkpoint" | "random",
    "dino_weights": {"file", "sha256"}, "checkpoint": {"file", "sha256", "layout", "weights", "use"}}``,
    and ``"encoder_trained_blocks": {"blocks": [7, ..., 12], "from": "checkpoint"}`` when the
    checkpoint's config trains the last encoder blocks: those replace the DINO file's).
    """

    model: DTDNet
    config: DTDConfig
    sources: dict[str, str] = field(default_factory=dict)
    weights: str = "random"
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.weights not in WEIGHTS:
            raise UsageError(f"weights={self.weights!r}, expected one of {', '.join(map(repr, WEIGHTS))}")

    def with_architecture_from(self, checkpoint: Checkpoint) -> LoadedModel:
        """The same model, recording that ``checkpoint`` supplied only its architecture (no weights)."""
        sources = {**self.sources, checkpoint.path.name: checkpoint.sha256}
        provenance = {**self.provenance, "checkpoint": {**checkpoint.describe(), "use": "architecture"}}
        return LoadedModel(model=self.model, config=self.config, sources=sources, weights=self.weights,
                           provenance=provenance)


def _config_from(checkpoint: Checkpoint | None, config: DTDConfig | None) -> DTDConfig:
    if checkpoint is None or checkpoint.config is None:
        return config or DTDConfig()
    if config is not None and config != checkpoint.config:
        raise UsageError(f"config given differs from the one stored in {str(checkpoint.path)!r}; "
                         "omit config to use the checkpoint's")
    return checkpoint.config


def _load_encoder(model: DTDNet, dino_weights, checkpoint: Checkpoint | None, random_encoder: bool) -> dict[str, Any]:
    """Encoder weights into ``model``; returns the provenance entries for them."""
    extra = checkpoint.extra if checkpoint is not None else {}
    digest = None
    if "encoder_state" in extra or "encoder_sha256" in extra:  # trained encoder, or the DINO file it needs
        digest = load_encoder_for_checkpoint(model, dino_weights, extra, checkpoint.path)
        if "encoder_state" in extra:
            return {"encoder": "checkpoint"}
    elif dino_weights is not None:
        digest = load_encoder_weights(model.encoder, dino_weights)
    elif not random_encoder:
        raise UsageError("dino_weights is required (the official DINO checkpoint file); "
                         "pass random_encoder=True for an untrained encoder")
    if digest is None:
        return {"encoder": "random"}
    return {"encoder": "dino_weights", "dino_weights": {"file": os.path.basename(str(dino_weights)), "sha256": digest}}


def load_model(dino_weights: str | os.PathLike | None = None,
               checkpoint: str | os.PathLike | Checkpoint | None = None,
               config: DTDConfig | None = None, *, random_encoder: bool = False) -> LoadedModel:
    """Build the DTD network and load its weights from local files.

    Args:
        dino_weights: official ``dino_deitsmall8_pretrain.pth`` (or ``dinov2_vits14_pretrain.pth``
            with ``config=DTDConfig.dinov2_vits14()``). Required unless ``random_encoder``.
        checkpoint: the authors' DTD checkpoint (keys ``model.*``) or one of ours (weights +
            config; with the encoder's weights too when training changed or drew them, and then
            ``dino_weights`` must be omitted), as a path or an already read :class:`Checkpoint`.
            Without it the head is randomly initialised.
        config: architecture; taken from the checkpoint when it carries one (ours), else
            :class:`DTDConfig` defaults, which match the authors' test.py (no input normalisation).
        random_encoder: allow a randomly initialised encoder (tests, latency work).

    Returns a :class:`LoadedModel`; its ``model`` is in eval mode, its forward takes left/right
    RGB in [0, 1] of shape (B, 3, H, W) and returns ``disparity`` (B, 1, H, W) in input pixels
    (positive, left-referenced) and ``mask``; see :meth:`DTDNet.forward`.
    """
    if checkpoint is not None and not isinstance(checkpoint, Checkpoint):
        checkpoint = Checkpoint.read(checkpoint)
    config = _config_from(checkpoint, config)
    model = DTDNet(config)
    provenance = _load_encoder(model, dino_weights, checkpoint, random_encoder)
    weights = "random"
    if checkpoint is not None:
        load_head_weights(model, checkpoint.head_state, checkpoint.path)
        weights = checkpoint.weights
        provenance.update(head="checkpoint", checkpoint={**checkpoint.describe(), "use": "weights"})
        n = config.trainable_encoder_blocks if config.freeze_encoder else 0
        if n and provenance["encoder"] != "checkpoint":  # the checkpoint's blocks replaced the file's
            provenance["encoder_trained_blocks"] = {
                "blocks": list(range(config.depth - n + 1, config.depth + 1)),  # 1-based, as the paper counts
                "from": "checkpoint"}
    else:
        provenance["head"] = "random"
    model.eval()
    sources = {entry["file"]: entry["sha256"] for key in ("dino_weights", "checkpoint")
               if isinstance(entry := provenance.get(key), dict)}
    return LoadedModel(model=model, config=config, sources=sources, weights=weights, provenance=provenance)
