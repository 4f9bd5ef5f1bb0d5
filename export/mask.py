"""Feature-distance mask: is a feature distinctive enough to be matched?

For every position, the L2-normalised feature's nearest neighbour among all
positions of the same image is the second-ranked cosine similarity (the first
is the position itself; the diagonal is not masked, as in the authors' code).
The mask is 1 where the distance to it exceeds zeta.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def nearest_neighbour_distance(features: torch.Tensor) -> torch.Tensor:
    """Features of shape (B, C, H, W) -> distances of shape (B, H*W), row-major.

    Exactly the authors' computation: top-2 of the cosine-similarity matrix,
    gather the second, Euclidean distance between the normalised vectors.
    """
    b, c, h, w = features.shape
    unit = F.normalize(features, dim=1)  # [B, C, H, W]
    # contiguous copies, as the authors: for B = 1 reshape would return a strided view, and
    # reductions and BLAS round strided operands differently (bit parity matters for training)
    flat = unit.permute(0, 2, 3, 1).contiguous().view(b, h * w, c)  # [B, HW, C]
    similarity = torch.bmm(flat, flat.transpose(1, 2).contiguous())  # [B, HW, HW]
    second = torch.topk(similarity, k=2, dim=-1, largest=True).indices[:, :, 1]  # [B, HW]
    neighbour = torch.gather(flat, 1, second.unsqueeze(-1).expand(-1, -1, c))  # [B, HW, C]
    return torch.linalg.vector_norm(flat - neighbour, dim=-1)  # [B, HW]


def feature_distance_mask(features: torch.Tensor, zeta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Features of shape (B, C, H, W) -> (mask (B, 1, H, W) float {0, 1}, distance (B, H*W))."""
    b, _, h, w = features.shape
    distance = nearest_neighbour_distance(features)  # [B, HW]
    mask = (distance > zeta).to(features.dtype).reshape(b, 1, h, w)  # [B, 1, H, W]
    return mask, distance


class FeatureDistanceMask(nn.Module):
    """Module form of :func:`feature_distance_mask` (no parameters; zeta fixed at build time)."""

    def __init__(self, zeta: float) -> None:
        super().__init__()
        self.zeta = float(zeta)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features (B, C, H, W) -> (mask (B, 1, H, W), distance (B, H*W))."""
        return feature_distance_mask(features, self.zeta)
