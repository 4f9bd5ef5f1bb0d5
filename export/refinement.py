"""Refinement at 1/4: upsample the coarse disparity and warp the right features by it.

The local matching residual itself is :func:`export.matching.local_match`; the
model adds it (masked) to the upsampled disparity and propagates locally.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def upsample_disparity(disparity: torch.Tensor, factor: int) -> torch.Tensor:
    """Disparity (B, 1, h, w) in grid px -> (B, 1, f*h, f*w) in px of the finer grid (bilinear, align_corners, x f)."""
    return F.interpolate(disparity, scale_factor=factor, mode="bilinear", align_corners=True) * factor


def warp_by_disparity(feature: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """Right features (B, C, H, W) sampled at (x - d, y): aligned to the left view.

    ``disparity`` of shape (B, 1, H, W), positive, in pixels of this grid. Bilinear,
    zero outside, coordinates normalised with align_corners=True (UniMatch's flow_warp).
    """
    b, _, h, w = feature.shape
    xs = torch.arange(w, dtype=feature.dtype, device=feature.device).view(1, 1, w)  # [1, 1, W]
    ys = torch.arange(h, dtype=feature.dtype, device=feature.device).view(1, h, 1)  # [1, H, 1]
    x_src = xs - disparity[:, 0]  # [B, H, W]
    x_norm = 2 * x_src / (w - 1) - 1  # [B, H, W]
    y_norm = (2 * ys / (h - 1) - 1).expand_as(x_norm)  # [B, H, W]
    grid = torch.stack([x_norm, y_norm], dim=-1)  # [B, H, W, 2]
    return F.grid_sample(feature, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


class Refinement(nn.Module):
    """The parameter-free part of the 1/4 stage: x2 upsampling of the coarse disparity and the warp."""

    def forward(self, disparity: torch.Tensor, right_feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Coarse disparity (B, 1, h, w) + right fine features (B, C, 2h, 2w) -> (detached x2 disparity, warped)."""
        up = upsample_disparity(disparity, 2).detach()  # [B, 1, 2h, 2w] in fine px
        return up, warp_by_disparity(right_feature, up)
