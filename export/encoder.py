"""Frozen ViT encoder (DINO ViT-S/8, optionally DINOv2 ViT-S/14) as DTD runs it.

The patch convolution keeps the checkpoint's kernel (8x8) but runs at stride 4,
so patches overlap and the token grid is (H - 8) / 4 + 1 by (W - 8) / 4 + 1
(47 x 79 for 192 x 320). Blocks 1..6 run on that grid; their output (without
CLS) is the *fine* feature. The grid is then subsampled [::2, ::2] (24 x 40),
CLS kept, and blocks 7..12 run on it; their output (before the final
LayerNorm, without CLS) is the *coarse* feature.

``DTDConfig.trainable_encoder_blocks`` = N > 0 trains the last N blocks with the head (the
coarse branch only; the patch embedding and the blocks before stay frozen): :meth:`frozen_part`
then stops at the tokens entering the first trained block, :meth:`trained_part` runs the rest.
The graph is the same for every N; only which weights are trained differs.

Parameter names follow the official checkpoints (``cls_token``, ``pos_embed``,
``patch_embed.proj.*``, ``blocks.N.*``, ``norm.*``), so a DINO state dict loads
with ``strict=True``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from export.config import DTDConfig


class PatchEmbed(nn.Module):
    """Patch convolution; ``proj`` keeps the checkpoint's kernel, the stride comes from the config."""

    def __init__(self, dim: int, patch_size: int, stride: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Images of shape (B, 3, H, W) -> tokens of shape (B, h*w, C)."""
        x = self.proj(x)  # [B, C, h, w]
        return x.flatten(2).transpose(1, 2)  # [B, h*w, C]


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Tokens of shape (B, N, C) -> (B, N, C); global multi-head attention."""
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads)  # [B, N, 3, h, C/h]
        qkv = qkv.permute(2, 0, 3, 1, 4)  # [3, B, h, N, C/h]
        q, k, v = qkv[0], qkv[1], qkv[2]
        attn = (q @ k.transpose(-2, -1)) * self.scale  # [B, h, N, N]
        attn = attn.softmax(dim=-1)
        x = (attn @ v).transpose(1, 2).reshape(b, n, c)  # [B, N, C]
        return self.proj(x)


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """DINOv2's per-channel residual scale (``ls1.gamma`` / ``ls2.gamma``)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), 1e-5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(norm1(x)), then x + mlp(norm2(x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, layer_scale: bool) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls1 = LayerScale(dim) if layer_scale else nn.Identity()
        self.ls2 = LayerScale(dim) if layer_scale else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


def interpolate_pos_embed(pos_embed: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
    """Resize a square positional embedding to a (grid_h, grid_w) token grid.

    ``pos_embed`` of shape (1, 1 + M*M, C) -> (1, 1 + grid_h*grid_w, C). Bicubic,
    align_corners False, with the DINO code's "+0.1" scale factor
    (scale = (new + 0.1) / M, recompute_scale_factor False), as the authors run it.
    """
    n = pos_embed.shape[1] - 1
    m = int(math.sqrt(n))
    assert m * m == n, "positional embedding grid must be square"
    cls_pos = pos_embed[:, :1]  # [1, 1, C]
    patch_pos = pos_embed[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)  # [1, C, M, M]
    patch_pos = F.interpolate(
        patch_pos,
        scale_factor=((grid_h + 0.1) / m, (grid_w + 0.1) / m),
        mode="bicubic",
        align_corners=False,
        recompute_scale_factor=False,
    )  # [1, C, grid_h, grid_w]
    assert patch_pos.shape[-2:] == (grid_h, grid_w)
    patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)  # [1, h*w, C]
    return torch.cat((cls_pos, patch_pos), dim=1)  # [1, 1 + h*w, C]


class ViTEncoder(nn.Module):
    """DINO-style ViT returning DTD's coarse and fine features."""

    def __init__(self, cfg: DTDConfig) -> None:
        super().__init__()
        dim = cfg.embed_dim
        self.patch_size = cfg.patch_size
        self.stride = cfg.patch_stride
        self.split_block = cfg.split_block
        self.freeze = cfg.freeze_encoder
        self.trainable_blocks = cfg.trainable_encoder_blocks if cfg.freeze_encoder else 0
        self.patch_embed = PatchEmbed(dim, cfg.patch_size, cfg.patch_stride)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + cfg.pretrain_grid**2, dim))
        if cfg.layer_scale:  # DINOv2 checkpoints carry an (unused) mask token
            self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.blocks = nn.ModuleList(
            [Block(dim, cfg.num_heads, cfg.mlp_ratio, cfg.layer_scale) for _ in range(cfg.depth)]
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)  # in the checkpoint; DTD never applies it
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        # Positional embedding resized to one token grid, filled by bake_pos_embed() before
        # export so the graph holds it as a constant; forward never writes it.
        self.register_buffer("baked_pos_embed", torch.zeros(0), persistent=False)
        if self.freeze:
            self.requires_grad_(False)
            for blk in self.blocks[cfg.depth - self.trainable_blocks:]:
                blk.requires_grad_(True)  # the last blocks trained with the head (trainable_encoder_blocks)

    def grid_size(self, height: int, width: int) -> tuple[int, int]:
        """Token grid of the strided patch convolution for an (height, width) input."""
        return 1 + (height - self.patch_size) // self.stride, 1 + (width - self.patch_size) // self.stride

    @torch.no_grad()
    def bake_pos_embed(self, height: int, width: int) -> None:
        """Store the positional embedding resized for (height, width) inputs (export helper)."""
        self.baked_pos_embed = interpolate_pos_embed(self.pos_embed, *self.grid_size(height, width)).detach()

    def _pos_embed(self, grid_h: int, grid_w: int) -> torch.Tensor:
        baked = self.baked_pos_embed
        if baked.dim() == 3 and baked.shape[1] == 1 + grid_h * grid_w:  # shape test: static when traced
            return baked
        return interpolate_pos_embed(self.pos_embed, grid_h, grid_w)

    def train(self, mode: bool = True) -> "ViTEncoder":
        # a frozen encoder stays in eval mode whatever its parent does (no block has dropout,
        # so the trained last blocks, if any, compute the same in either mode)
        return super().train(mode and not self.freeze)

    def trained_block_keys(self) -> list[str]:
        """State-dict keys (without ``encoder.``) of the blocks trained with the head."""
        first = len(self.blocks) - self.trainable_blocks
        return [k for k in self.state_dict() if k.startswith("blocks.") and int(k.split(".")[1]) >= first]

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Images of shape (B, 3, H, W) -> (coarse (B, C, ceil(h/2), ceil(w/2)), fine (B, C, h+1, w+1)).

        h, w is the stride grid (47 x 79 for 192 x 320); the fine feature is zero-padded by one
        row and column (48 x 80), the coarse one is the [::2, ::2] subsampled grid (24 x 40).
        """
        return self.trained_part(*self.frozen_part(images))

    def frozen_part(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What the frozen blocks compute (under no_grad when frozen): (boundary, fine).

        ``fine`` (B, C, h+1, w+1) as in :meth:`forward`. ``boundary``: with every block frozen
        (``trainable_encoder_blocks`` 0) the coarse feature (B, C, ch, cw) itself; else the tokens
        entering the first trained block, (B, 1 + ch*cw, C), CLS first. This is what the feature
        cache stores.
        """
        if self.freeze:
            with torch.no_grad():
                return self._frozen(images)
        return self._frozen(images)

    def _frozen(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = images.shape[0]
        gh, gw = self.grid_size(images.shape[2], images.shape[3])
        x = self.patch_embed(images)  # [B, gh*gw, C]
        x = torch.cat((self.cls_token.expand(b, -1, -1), x), dim=1)  # [B, 1 + gh*gw, C]
        x = x + self._pos_embed(gh, gw)
        for blk in self.blocks[: self.split_block]:
            x = blk(x)
        c = x.shape[-1]
        fine = x[:, 1:].transpose(1, 2).reshape(b, c, gh, gw)  # [B, C, gh, gw]
        sub = fine[:, :, ::2, ::2]  # [B, C, ceil(gh/2), ceil(gw/2)]
        ch, cw = sub.shape[2], sub.shape[3]
        x = torch.cat((x[:, :1], sub.flatten(2).transpose(1, 2)), dim=1)  # [B, 1 + ch*cw, C]
        for blk in self.blocks[self.split_block: len(self.blocks) - self.trainable_blocks]:
            x = blk(x)
        fine = F.pad(fine, (0, 1, 0, 1))  # [B, C, gh+1, gw+1], zero row and column
        if self.trainable_blocks:
            return x, fine  # [B, 1 + ch*cw, C], [B, C, gh+1, gw+1]
        return x[:, 1:].transpose(1, 2).reshape(b, c, ch, cw), fine  # [B, C, ch, cw], [B, C, gh+1, gw+1]

    def trained_part(self, boundary: torch.Tensor, fine: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(boundary, fine) of :meth:`frozen_part` -> (coarse, fine) of :meth:`forward`: runs the
        trained last blocks on the boundary tokens (identity when every block is frozen)."""
        if not self.trainable_blocks:
            return boundary, fine
        x = boundary  # [B, 1 + ch*cw, C]
        for blk in self.blocks[len(self.blocks) - self.trainable_blocks:]:
            x = blk(x)
        b, _, c = x.shape
        ch, cw = fine.shape[2] // 2, fine.shape[3] // 2  # ceil(gh/2) with fine = gh + 1 rows
        return x[:, 1:].transpose(1, 2).reshape(b, c, ch, cw), fine  # [B, C, ch, cw]
