"""Projection head shared by both views and both scales: 1x1 conv, ReLU, 1x1 conv."""

from __future__ import annotations

from torch import nn

from export.config import DTDConfig


def projection_head(cfg: DTDConfig) -> nn.Sequential:
    """Module mapping features of shape (B, 384, h, w) to (B, 128, h, w).

    An ``nn.Sequential`` so its parameters are named ``0.*`` and ``2.*`` as in the
    authors' checkpoint (``model.projector.0.weight`` ...).
    """
    return nn.Sequential(
        nn.Conv2d(cfg.embed_dim, cfg.proj_hidden, 1),
        nn.ReLU(inplace=False),
        nn.Conv2d(cfg.proj_hidden, cfg.feature_dim, 1),
    )
