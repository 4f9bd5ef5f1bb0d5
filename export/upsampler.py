"""Convex upsampling (RAFT style) from the fine grid to the input resolution."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from export.config import DTDConfig


def convex_upsampler(cfg: DTDConfig) -> nn.Sequential:
    """Conv3x3 (2 + C -> 256), ReLU, Conv1x1 (256 -> 9 * f * f); names match ``model.upsampler.*``."""
    f = cfg.upsample_factor
    return nn.Sequential(
        nn.Conv2d(2 + cfg.feature_dim, 256, 3, 1, 1),
        nn.ReLU(inplace=False),
        nn.Conv2d(256, f * f * 9, 1, 1, 0),
    )


def convex_upsample(upsampler: nn.Module, disparity: torch.Tensor, feature: torch.Tensor, factor: int) -> torch.Tensor:
    """Disparity (B, 1, h, w) in fine px + features (B, C, h, w) -> (B, 1, f*h, f*w) in input px.

    The authors pass the disparity as the 2-channel flow (-d, 0), upsample it with
    values times f, and negate channel 0 back; the same arithmetic is kept here.
    """
    b, _, h, w = disparity.shape
    flow = torch.cat((-disparity, torch.zeros_like(disparity)), dim=1)  # [B, 2, h, w]
    logits = upsampler(torch.cat((flow, feature), dim=1))  # [B, 9*f*f, h, w]
    weights = torch.softmax(logits.view(b, 9, factor, factor, h, w), dim=1)  # [B, 9, f, f, h, w]
    # channel 1 of the flow is zero and stays zero: only channel 0 is upsampled
    neigh = F.unfold(factor * flow[:, :1], [3, 3], padding=1).view(b, 9, 1, 1, h, w)  # [B, 9, 1, 1, h, w]
    up = torch.sum(weights * neigh, dim=1)  # [B, f, f, h, w]
    up = up.permute(0, 3, 1, 4, 2).reshape(b, 1, factor * h, factor * w)  # [B, 1, f*h, f*w]
    return -up
