"""Matching along rows: global (1/8, all candidates to the left) and local (1/4, radius R).

Disparities here are in pixels of the grid they are computed on, positive,
left-referenced: a left position x matches the right position x - d.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

NEG = -1e9  # logit of an excluded candidate, as the authors' code


def right_of_query(w: int, device: torch.device | None = None) -> torch.Tensor:
    """Candidates excluded from a row of W cells: (W, W) bool, True where candidate x' > query x
    (a match right of the query would be a negative disparity)."""
    return torch.ones(w, w, dtype=torch.bool, device=device).triu(diagonal=1)  # [W, W]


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
    correlation = correlation.masked_fill(right_of_query(w, feature0.device), NEG)  # [B, H, W, W]
    prob = F.softmax(correlation, dim=-1)  # [B, H, W, W]
    correspondence = (x_grid.view(1, 1, 1, w) * prob).sum(-1)  # [B, H, W]
    disparity = x_grid.view(1, 1, w) - correspondence  # [B, H, W]
    return disparity.unsqueeze(1), prob


def local_match(feature0: torch.Tensor, feature1: torch.Tensor, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Features of shape (B, C, H, W) -> (residual (B, 1, H, W) in [-R, R], prob (B, H*W, 2R+1)).

    Candidates are the right features at x + o for o in [-R, R] of the same row; candidates
    outside the image get a logit of -1e9. The residual is x - E[x + o] (positive = further
    left in the right image, i.e. more disparity).

    The op sequence is UniMatch's ``local_correlation_softmax_stereo`` (grid_sample with
    align_corners=True on normalised coordinates, matmul correlation, matmul expectation), so
    float32 results are bit-identical to the authors'; training gradients need that, because
    the photometric warp amplifies rounding differences.
    """
    b, c, h, w = feature0.shape
    dtype, device = feature0.dtype, feature0.device
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    base = torch.stack((xs, ys), dim=-1).to(dtype).reshape(1, h * w, 1, 2)  # [1, HW, 1, 2] (x, y) per position
    offsets = torch.arange(-radius, radius + 1, device=device).to(dtype)  # [2R+1]
    window = torch.stack((offsets, torch.zeros_like(offsets)), dim=-1)  # [2R+1, 2] horizontal window
    coords = base + window  # [1, HW, 2R+1, 2] candidate (x, y) in grid pixels
    valid = (coords[..., 0] >= 0) & (coords[..., 0] < w)  # [1, HW, 2R+1]; y is always inside
    half = torch.tensor([(w - 1) / 2.0, (h - 1) / 2.0], dtype=dtype, device=device)  # [2]
    grid = ((coords - half) / half).expand(b, -1, -1, -1)  # [B, HW, 2R+1, 2] in [-1, 1]
    window_feature = F.grid_sample(feature1, grid, padding_mode="zeros", align_corners=True)  # [B, C, HW, 2R+1]
    window_feature = window_feature.permute(0, 2, 1, 3)  # [B, HW, C, 2R+1]
    query = feature0.permute(0, 2, 3, 1).contiguous().view(b, h * w, 1, c)  # [B, HW, 1, C]
    corr = torch.matmul(query, window_feature).view(b, h * w, -1) / (c ** 0.5)  # [B, HW, 2R+1]
    corr = corr.masked_fill(~valid, NEG)
    prob = F.softmax(corr, dim=-1)  # [B, HW, 2R+1]
    correspondence = torch.matmul(prob.unsqueeze(-2), coords).squeeze(-2)  # [B, HW, 2] expected (x, y)
    x_match = correspondence[..., 0].reshape(b, 1, h, w)  # [B, 1, H, W]
    residual = base[..., 0].reshape(1, 1, h, w) - x_match  # [B, 1, H, W]
    return residual, prob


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
