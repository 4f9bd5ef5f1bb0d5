"""Disparity propagation by feature self-similarity (UniMatch's SelfAttnPropagation)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from export.config import DTDConfig


class SelfAttnPropagation(nn.Module):
    """Queries and keys from the left post-transformer features, values = the disparity.

    Global (1/8): key = k_proj(q_proj(f)), a quirk of the UniMatch code kept for the
    authors' checkpoint. Local (1/4, (2r+1)^2 window, zero padded): key = k_proj(f).
    """

    def __init__(self, cfg: DTDConfig) -> None:
        super().__init__()
        self.q_proj = nn.Linear(cfg.feature_dim, cfg.feature_dim)
        self.k_proj = nn.Linear(cfg.feature_dim, cfg.feature_dim)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, feature: torch.Tensor, disparity: torch.Tensor, local_radius: int = 0) -> torch.Tensor:
        """feature (B, C, H, W), disparity (B, 1, H, W) -> (B, 1, H, W); global when ``local_radius`` is 0.

        ``local_radius`` is a static architecture choice (``DTDConfig.prop_radius_fine``), not data.
        """
        if local_radius > 0:
            return self.forward_local(feature, disparity, local_radius)
        return self.forward_global(feature, disparity)

    def forward_global(self, feature: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
        """feature (B, C, H, W), disparity (B, 1, H, W) -> propagated disparity (B, 1, H, W)."""
        b, c, h, w = feature.shape
        query = self.q_proj(feature.view(b, c, h * w).transpose(1, 2))  # [B, HW, C]
        key = self.k_proj(query)  # [B, HW, C]
        value = disparity.view(b, 1, h * w).transpose(1, 2)  # [B, HW, 1]
        scores = torch.matmul(query, key.transpose(1, 2)) / (c ** 0.5)  # [B, HW, HW]
        out = torch.matmul(torch.softmax(scores, dim=-1), value)  # [B, HW, 1]
        return out.view(b, h, w, 1).permute(0, 3, 1, 2)  # [B, 1, H, W]

    def forward_local(self, feature: torch.Tensor, disparity: torch.Tensor, radius: int) -> torch.Tensor:
        """feature (B, C, H, W), disparity (B, 1, H, W) -> propagated disparity (B, 1, H, W).

        Zero padding: a window position outside the map has key 0 (score 0) and value 0,
        and still takes part in the softmax, as in the authors' code.
        """
        b, c, h, w = feature.shape
        k = 2 * radius + 1
        flat = feature.view(b, c, h * w).transpose(1, 2)  # [B, HW, C]
        query = self.q_proj(flat).reshape(b * h * w, 1, c)  # [BHW, 1, C]
        key = self.k_proj(flat).transpose(1, 2).reshape(b, c, h, w)  # [B, C, H, W]
        key_win = F.unfold(key, kernel_size=k, padding=radius)  # [B, C*k*k, HW]
        key_win = key_win.view(b, c, k * k, h, w).permute(0, 3, 4, 1, 2).reshape(b * h * w, c, k * k)  # [BHW, C, kk]
        val_win = F.unfold(disparity, kernel_size=k, padding=radius)  # [B, kk, HW]
        val_win = val_win.view(b, 1, k * k, h, w).permute(0, 3, 4, 2, 1).reshape(b * h * w, k * k, 1)  # [BHW, kk, 1]
        scores = torch.matmul(query, key_win) / (c ** 0.5)  # [BHW, 1, kk]
        out = torch.matmul(torch.softmax(scores, dim=-1), val_win)  # [BHW, 1, 1]
        return out.view(b, h, w, 1).permute(0, 3, 1, 2).contiguous()  # [B, 1, H, W]
