"""Sine positional encoding (DETR style, as UniMatch uses it)."""

from __future__ import annotations

import math
from typing import Callable

import torch


def sine_position_encoding(height: int, width: int, channels: int, *, dtype: torch.dtype = torch.float32,
                           device: torch.device | None = None, temperature: float = 10000.0) -> torch.Tensor:
    """Encoding of shape (1, channels, height, width): y half then x half, normalised to 2*pi."""
    half = channels // 2
    ones = torch.ones(1, height, width, dtype=torch.float32, device=device)
    y_embed = ones.cumsum(1)  # [1, H, W], 1..H
    x_embed = ones.cumsum(2)  # [1, H, W], 1..W
    eps = 1e-6
    scale = 2 * math.pi
    y_embed = y_embed / (y_embed[:, -1:, :] + eps) * scale
    x_embed = x_embed / (x_embed[:, :, -1:] + eps) * scale
    dim_t = torch.arange(half, dtype=torch.float32, device=device)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / half)  # [half]
    pos_x = x_embed[:, :, :, None] / dim_t  # [1, H, W, half]
    pos_y = y_embed[:, :, :, None] / dim_t  # [1, H, W, half]
    pos_x = torch.stack((pos_x[..., 0::2].sin(), pos_x[..., 1::2].cos()), dim=4).flatten(3)  # [1, H, W, half]
    pos_y = torch.stack((pos_y[..., 0::2].sin(), pos_y[..., 1::2].cos()), dim=4).flatten(3)  # [1, H, W, half]
    return torch.cat((pos_y, pos_x), dim=3).permute(0, 3, 1, 2).to(dtype)  # [1, C, H, W]


def windowed_position_encoding(height: int, width: int, channels: int, splits: int, *,
                               dtype: torch.dtype = torch.float32, device: torch.device | None = None) -> torch.Tensor:
    """Encoding of shape (1, C, H, W): one (H/splits, W/splits) window's encoding tiled splits x splits."""
    window = sine_position_encoding(height // splits, width // splits, channels, dtype=dtype, device=device)
    return window.repeat(1, 1, splits, splits)  # [1, C, H, W]


def settled(compute: Callable[[], torch.Tensor], attempts: int = 4) -> torch.Tensor:
    """Eager helper (never traced): ``compute()`` until two consecutive results agree bit for bit.

    On the 2-vCPU development VM, torch 2.13's float32 ``sin`` occasionally (about 1 process in 10)
    returned values off by about 1e-4 relative for part of the tensor, on its first call after
    the encoder had run; repeated calls agreed. The encodings are computed once at model
    construction through this helper, so one bad call cannot reach the network.
    """
    previous = compute()
    for _ in range(attempts - 1):
        current = compute()
        if torch.equal(current, previous):
            return current
        previous = current
    raise RuntimeError(f"position encoding did not settle after {attempts} evaluations")
