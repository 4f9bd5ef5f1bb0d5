"""Self/cross feature transformer of the DTD head (UniMatch's, with the layer kinds fixed).

Each of the 6 blocks runs self-attention (2D: global at 1/8, windowed with a
half-window shift on every second block at 1/4) and then cross-attention
along image rows (1D: epipolar lines of a rectified pair) followed by an FFN
on concat(x, message). Both views run as one batch of 2B: left attends to
right and right to left. Single head, no biases in the projections.

UniMatch decides "self or cross" from the data (max |source - target| < 1e-6);
here it is fixed by position, so identical left and right inputs still get
cross-attention (the only case where the two differ).
"""

from __future__ import annotations

import torch
from torch import nn

from export.config import DTDConfig


def full_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """q, k, v of shape (B, L, C) -> (B, L, C); global single-head attention."""
    scores = torch.matmul(q, k.transpose(1, 2)) / (q.shape[2] ** 0.5)  # [B, L, L]
    return torch.matmul(torch.softmax(scores, dim=2), v)  # [B, L, C]


def row_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """q, k, v of shape (B, H*W, C) -> (B, H*W, C); each position attends to its row of the other view."""
    b, _, c = q.shape
    q = q.view(b, h, w, c)  # [B, H, W, C]
    k = k.view(b, h, w, c)
    v = v.view(b, h, w, c)
    scores = torch.matmul(q, k.transpose(2, 3)) / (c ** 0.5)  # [B, H, W, W]
    return torch.matmul(torch.softmax(scores, dim=-1), v).view(b, h * w, c)  # [B, H*W, C]


def _split_windows(x: torch.Tensor, splits: int) -> torch.Tensor:
    """(B, H, W, C) -> (B*K*K, H/K*W/K, C), windows in row-major order."""
    b, h, w, c = x.shape
    x = x.view(b, splits, h // splits, splits, w // splits, c)  # [B, K, H/K, K, W/K, C]
    return x.permute(0, 1, 3, 2, 4, 5).reshape(b * splits * splits, (h // splits) * (w // splits), c)


def _merge_windows(x: torch.Tensor, b: int, h: int, w: int, splits: int) -> torch.Tensor:
    """(B*K*K, H/K*W/K, C) -> (B, H, W, C); inverse of :func:`_split_windows`."""
    c = x.shape[-1]
    x = x.view(b, splits, splits, h // splits, w // splits, c)  # [B, K, K, H/K, W/K, C]
    return x.permute(0, 1, 3, 2, 4, 5).reshape(b, h, w, c)  # [B, H, W, C]


def shifted_window_mask(h: int, w: int, splits: int, *, device: torch.device | None = None,
                        dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Additive mask of shape (K*K, L, L) for shifted windows: -100 across region boundaries.

    Regions are those of a Swin shifted-window layout with window (H/K, W/K) and shift half a
    window; built from static sizes only, so it is a constant in an exported graph.
    """
    wh, ww = h // splits, w // splits
    sh, sw = wh // 2, ww // 2
    regions = torch.zeros(h, w, dtype=torch.float32, device=device)
    label = 0
    for hs in (slice(0, h - wh), slice(h - wh, h - sh), slice(h - sh, h)):
        for ws in (slice(0, w - ww), slice(w - ww, w - sw), slice(w - sw, w)):
            regions[hs, ws] = label
            label += 1
    windows = _split_windows(regions.view(1, h, w, 1), splits).squeeze(-1)  # [K*K, L]
    diff = windows.unsqueeze(1) - windows.unsqueeze(2)  # [K*K, L, L]
    return torch.where(diff != 0, torch.full_like(diff, -100.0), torch.zeros_like(diff)).to(dtype)


def window_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, h: int, w: int, splits: int,
                     shift: bool, mask: torch.Tensor | None) -> torch.Tensor:
    """q, k, v of shape (B, H*W, C) -> (B, H*W, C); attention inside K x K windows (Swin style).

    With ``shift`` the map is rolled by half a window first and ``mask`` (K*K, L, L) is added.
    """
    b, _, c = q.shape
    q = q.view(b, h, w, c)  # [B, H, W, C]
    k = k.view(b, h, w, c)
    v = v.view(b, h, w, c)
    sh, sw = (h // splits) // 2, (w // splits) // 2
    if shift:
        q = torch.roll(q, shifts=(-sh, -sw), dims=(1, 2))
        k = torch.roll(k, shifts=(-sh, -sw), dims=(1, 2))
        v = torch.roll(v, shifts=(-sh, -sw), dims=(1, 2))
    qw, kw, vw = (_split_windows(t, splits) for t in (q, k, v))  # [B*K*K, L, C]
    scores = torch.matmul(qw, kw.transpose(1, 2)) / (c ** 0.5)  # [B*K*K, L, L]
    if shift:
        assert mask is not None
        scores = scores + mask.repeat(b, 1, 1)  # [B*K*K, L, L]
    out = torch.matmul(torch.softmax(scores, dim=-1), vw)  # [B*K*K, L, C]
    out = _merge_windows(out, b, h, w, splits)  # [B, H, W, C]
    if shift:
        out = torch.roll(out, shifts=(sh, sw), dims=(1, 2))
    return out.reshape(b, h * w, c)  # [B, H*W, C]


class TransformerLayer(nn.Module):
    """One attention layer; with ``ffn`` it is the cross-attention + FFN layer."""

    def __init__(self, d_model: int, ffn: bool, ffn_dim_expansion: int) -> None:
        super().__init__()
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.norm1 = nn.LayerNorm(d_model)
        self.has_ffn = ffn
        if ffn:
            hidden = 2 * d_model * ffn_dim_expansion
            self.mlp = nn.Sequential(
                nn.Linear(2 * d_model, hidden, bias=False),
                nn.GELU(),
                nn.Linear(hidden, d_model, bias=False),
            )
            self.norm2 = nn.LayerNorm(d_model)

    def forward(self, source: torch.Tensor, target: torch.Tensor, h: int, w: int, splits: int,
                shift: bool, mask: torch.Tensor | None) -> torch.Tensor:
        """source, target of shape (B, H*W, C) -> (B, H*W, C).

        Self-attention (no FFN): 2D, global when ``splits`` is 1, else windowed.
        Cross-attention (FFN): 1D along rows of ``target``.
        """
        q, k, v = self.q_proj(source), self.k_proj(target), self.v_proj(target)  # [B, HW, C]
        if self.has_ffn:
            message = row_attention(q, k, v, h, w)
        elif splits > 1:
            message = window_attention(q, k, v, h, w, splits, shift, mask)
        else:
            message = full_attention(q, k, v)
        message = self.norm1(self.merge(message))  # [B, HW, C]
        if self.has_ffn:
            message = self.norm2(self.mlp(torch.cat([source, message], dim=-1)))  # [B, HW, C]
        return source + message


class TransformerBlock(nn.Module):
    def __init__(self, d_model: int, ffn_dim_expansion: int) -> None:
        super().__init__()
        self.self_attn = TransformerLayer(d_model, ffn=False, ffn_dim_expansion=ffn_dim_expansion)
        self.cross_attn_ffn = TransformerLayer(d_model, ffn=True, ffn_dim_expansion=ffn_dim_expansion)

    def forward(self, source: torch.Tensor, target: torch.Tensor, h: int, w: int, splits: int,
                shift: bool, mask: torch.Tensor | None) -> torch.Tensor:
        source = self.self_attn(source, source, h, w, splits, shift, mask)
        return self.cross_attn_ffn(source, target, h, w, splits, shift, mask)


class FeatureTransformer(nn.Module):
    """Six self/cross blocks shared by both scales."""

    def __init__(self, cfg: DTDConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            [TransformerBlock(cfg.feature_dim, cfg.ffn_dim_expansion) for _ in range(cfg.num_transformer_layers)]
        )
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, feature0: torch.Tensor, feature1: torch.Tensor, splits: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Left and right features of shape (B, C, H, W) -> transformed, same shapes.

        ``splits`` is the number of self-attention windows per side (1: global).
        """
        b, c, h, w = feature0.shape
        f0 = feature0.flatten(2).transpose(1, 2)  # [B, HW, C]
        f1 = feature1.flatten(2).transpose(1, 2)  # [B, HW, C]
        mask = shifted_window_mask(h, w, splits, device=feature0.device, dtype=feature0.dtype) if splits > 1 else None
        concat0 = torch.cat((f0, f1), dim=0)  # [2B, HW, C]
        concat1 = torch.cat((f1, f0), dim=0)  # [2B, HW, C]
        for i, layer in enumerate(self.layers):
            concat0 = layer(concat0, concat1, h, w, splits, splits > 1 and i % 2 == 1, mask)
            concat1 = torch.cat(concat0.chunk(2, dim=0)[::-1], dim=0)  # swap views
        out0, out1 = concat0.chunk(2, dim=0)  # [B, HW, C]
        out0 = out0.reshape(b, h, w, c).permute(0, 3, 1, 2).contiguous()  # [B, C, H, W]
        out1 = out1.reshape(b, h, w, c).permute(0, 3, 1, 2).contiguous()  # [B, C, H, W]
        return out0, out1
