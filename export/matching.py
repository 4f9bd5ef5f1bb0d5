"""Matching along rows: global (1/8, all candidates to the left) and local (1/4, radius R).

Disparities here are in pixels of the grid they are computed on, positive,
left-referenced: a left position x matches the right position x - d.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

NEG = -1e9  # logit of an excluded candidate, as the authors' code


def global_match(feature0: torch.Tensor, feature1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Left/right features of shape (B, C, H, W) -> (disparity (B, 1, H, W), prob (B, H, W, W)).

    Softmax over the candidates x' <= x of the same row (x' > x excluded, so d >= 0),
    disparity = x - E[x'].
    """
    b, c, h, w = feature0.shape
    x_grid = torch.arange(w, dtype=feature0.dtype, device=feature0.device)  # [W]
    f0 = feature0.permute(0, 2, 3, 1)  # [B, H, W, C]
    f1 = feature1.permute(0, 2, 1, 3)  # [B, H, C, W]
    correlation = torch.matmul(f0, f1) / (c ** 0.5)  # [B, H, W, W]
    right_of_query = torch.ones(w, w, dtype=torch.bool, device=feature0.device).triu(diagonal=1)  # [W, W]
    correlation = correlation.masked_fill(right_of_query, NEG)
    prob = F.softmax(correlation, dim=-1)  # [B, H, W, W]
    correspondence = (x_grid.view(1, 1, 1, w) * prob).sum(-1)  # [B, H, W]
    disparity = x_grid.view(1, 1, w) - correspondence  # [B, H, W]
    return disparity.unsqueeze(1), prob


def local_match(feature0: torch.Tensor, feature1: torch.Tensor, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Features of shape (B, C, H, W) -> (residual (B, 1, H, W) in [-R, R], prob (B, H*W, 2R+1)).

    Candidates are the right features at x + o for o in [-R, R] of the same row; candidates
    outside the image get a logit of -1e9. The residual is x - E[x + o] (positive = further
    left in the right image, i.e. more disparity).
    """
    b, c, h, w = feature0.shape
    offsets = list(range(-radius, radius + 1))
    padded = F.pad(feature1, (radius, radius))  # [B, C, H, W + 2R], zeros outside
    candidates = torch.stack([padded[..., radius + o: radius + o + w] for o in offsets], dim=-1)  # [B, C, H, W, 2R+1]
    corr = (feature0.unsqueeze(-1) * candidates).sum(1) / (c ** 0.5)  # [B, H, W, 2R+1]
    x = torch.arange(w, dtype=feature0.dtype, device=feature0.device).view(w, 1)  # [W, 1]
    off = torch.tensor(offsets, dtype=feature0.dtype, device=feature0.device).view(1, -1)  # [1, 2R+1]
    coords = x + off  # [W, 2R+1] candidate x coordinates
    outside = (coords < 0) | (coords > w - 1)  # [W, 2R+1]
    corr = corr.masked_fill(outside, NEG)
    prob = F.softmax(corr, dim=-1)  # [B, H, W, 2R+1]
    correspondence = (prob * coords).sum(-1)  # [B, H, W]
    residual = x.view(1, 1, w) - correspondence  # [B, H, W]
    return residual.unsqueeze(1), prob.reshape(b, h * w, -1)


class GlobalMatching(nn.Module):
    """Module form of :func:`global_match` (no parameters), so profiles and exports name the stage."""

    def forward(self, feature0: torch.Tensor, feature1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return global_match(feature0, feature1)


class LocalMatching(nn.Module):
    """Module form of :func:`local_match` with a fixed radius (no parameters)."""

    def __init__(self, radius: int) -> None:
        super().__init__()
        self.radius = int(radius)

    def forward(self, feature0: torch.Tensor, feature1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return local_match(feature0, feature1, self.radius)
