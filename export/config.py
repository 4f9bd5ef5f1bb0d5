"""The one architecture config of the DTD network.

A :class:`DTDConfig` is saved in every package checkpoint and in the ONNX
metadata, so training, export and the runtime read it instead of redeclaring
architecture flags on the command line.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from dtd_runtime.evaluation import robotcar
from dtd_runtime.errors import UsageError

#: ImageNet statistics DINO was trained with (train.py feeds them; test.py does not)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

ENCODERS = ("dino_vits8", "dinov2_vits14")
NORMALIZATIONS = ("none", "imagenet")
DISPARITY_UNITS = ("reference", "pixels")


@dataclass(frozen=True)
class DTDConfig:
    """Every architecture choice of the DTD network; defaults are the authors' released code."""

    # --- encoder -------------------------------------------------------------------------
    encoder: str = "dino_vits8"  # "dino_vits8" (paper) or "dinov2_vits14" (authors' side branch)
    embed_dim: int = 384  # ViT-S width
    depth: int = 12  # ViT blocks
    num_heads: int = 6  # ViT-S heads
    mlp_ratio: float = 4.0  # ViT MLP hidden = 4 * 384 = 1536
    patch_size: int = 8  # kernel of the patch convolution (14 for DINOv2)
    patch_stride: int = 4  # stride of the patch convolution: overlapping patches (7 for DINOv2)
    pretrain_grid: int = 28  # side of the checkpoint's positional-embedding grid (224/8; 37 for DINOv2)
    split_block: int = 6  # blocks run on the fine grid; its output is the fine feature, then [::2, ::2]
    layer_scale: bool = False  # DINOv2 blocks carry LayerScale (ls1/ls2.gamma)
    freeze_encoder: bool = True  # encoder computed under no_grad and never trained
    trainable_encoder_blocks: int = 0  # last N ViT blocks trained with the head (0 = the paper: encoder frozen)
    normalization: str = "none"  # "none" (authors' test.py) or "imagenet" (their train.py)
    # --- head ----------------------------------------------------------------------------
    proj_hidden: int = 256  # projection head: 1x1 conv 384 -> 256, ReLU, 1x1 conv 256 -> 128
    feature_dim: int = 128  # width of the head (transformer d_model)
    num_transformer_layers: int = 6  # self + cross blocks
    ffn_dim_expansion: int = 4  # cross-attention FFN: Linear 256 -> 1024 -> 128
    attn_splits_fine: int = 8  # windows per side for self-attention at 1/4 (coarse is global)
    local_radius: int = 4  # horizontal local-matching radius at 1/4
    prop_radius_fine: int = 1  # 3x3 local propagation at 1/4 (coarse propagation is global)
    zeta: float = 0.2  # feature-distance mask threshold on unit-vector distances
    # --- input and units -----------------------------------------------------------------
    input_height: int = 192  # network input height (export bakes this size)
    input_width: int = 320  # network input width
    disparity_units: str = "reference"  # "reference": authors' units (px / reference_px_per_unit); "pixels"
    reference_focal_px: float = robotcar.REFERENCE_FOCAL_PX  # 245.761: fx at input_width in the authors' warp (983.044 / 4 at 320 px)
    reference_depth_scale: float = robotcar.REFERENCE_DEPTH_SCALE  # 100: authors' depth = 100 / disparity, unit baseline
    extra: Mapping[str, Any] = field(default_factory=dict)  # free-form notes, never read by the model

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise UsageError(f"encoder={self.encoder!r}, expected one of {ENCODERS}")
        if self.normalization not in NORMALIZATIONS:
            raise UsageError(f"normalization={self.normalization!r}, expected one of {NORMALIZATIONS}")
        if self.disparity_units not in DISPARITY_UNITS:
            raise UsageError(f"disparity_units={self.disparity_units!r}, expected one of {DISPARITY_UNITS}")
        if not 0 < self.split_block < self.depth:
            raise UsageError(f"split_block={self.split_block} must lie in (0, depth={self.depth})")
        if not 0 <= self.trainable_encoder_blocks <= self.depth - self.split_block:
            raise UsageError(f"trainable_encoder_blocks={self.trainable_encoder_blocks} must lie in "
                             f"[0, depth - split_block = {self.depth - self.split_block}] (only coarse-branch "
                             "blocks can be trained: the fine feature stays the frozen blocks' output)")
        if self.trainable_encoder_blocks and not self.freeze_encoder:
            raise UsageError(f"trainable_encoder_blocks={self.trainable_encoder_blocks} needs freeze_encoder=True "
                             "(freeze_encoder=False trains the whole encoder)")
        if self.patch_size % self.patch_stride:
            raise UsageError(f"patch_stride={self.patch_stride} must divide patch_size={self.patch_size}")
        if self.embed_dim % self.num_heads:
            raise UsageError(f"num_heads={self.num_heads} must divide embed_dim={self.embed_dim}")
        if not math.isfinite(self.zeta) or not 0.0 <= self.zeta <= 2.0:
            raise UsageError(f"zeta={self.zeta} must lie in [0, 2] (distance between unit vectors)")
        self.check_input_size(self.input_height, self.input_width)

    # ----------------------------------------------------------------------------------------
    @classmethod
    def dinov2_vits14(cls, **overrides: Any) -> "DTDConfig":
        """DINOv2 ViT-S/14 with stride 7 (392x672 input keeps the windows integral)."""
        base = dict(encoder="dinov2_vits14", patch_size=14, patch_stride=7, pretrain_grid=37,
                    layer_scale=True, input_height=392, input_width=672, normalization="imagenet",
                    reference_focal_px=robotcar.FX_PX_ROUNDED * 672 / robotcar.WIDTH)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def tiny(cls, **overrides: Any) -> "DTDConfig":
        """A small random-weight architecture for tests, smoke runs and CPU convergence checks."""
        base = dict(embed_dim=64, depth=4, num_heads=2, split_block=2, pretrain_grid=8, proj_hidden=64,
                    feature_dim=32, num_transformer_layers=2, input_height=64, input_width=96,
                    freeze_encoder=True)
        base.update(overrides)
        return cls(**base)

    @property
    def first_trained_block(self) -> int:
        """Index (0-based) of the first encoder block trained with the head; ``depth`` when none is."""
        if not self.freeze_encoder:
            return 0
        return self.depth - self.trainable_encoder_blocks

    @property
    def size_multiple(self) -> int:
        """Input height and width must be multiples of this (see :meth:`check_input_size`)."""
        return self.patch_stride * math.lcm(2, self.attn_splits_fine)

    @property
    def upsample_factor(self) -> int:
        """Convex upsampling factor from the fine grid to the input resolution."""
        return self.patch_stride

    def check_input_size(self, height: int, width: int) -> None:
        """Raise :class:`UsageError` unless (height, width) satisfy the divisibility rule.

        The fine grid (input / patch_stride, after padding the stride grid by one) must be even
        (it is subsampled by 2 to the coarse grid) and split into ``attn_splits_fine`` windows.
        """
        m = self.size_multiple
        if height <= 0 or width <= 0 or height % m or width % m:
            raise UsageError(
                f"input size {height}x{width} not supported: height and width must be positive "
                f"multiples of {m} (patch stride {self.patch_stride} x lcm(2, {self.attn_splits_fine} windows))"
            )

    def px_per_unit(self, width: int | None = None) -> float:
        """Pixels of disparity (at an input ``width``) per unit of the network's raw output."""
        if self.disparity_units == "pixels":
            return 1.0
        width = self.input_width if width is None else width
        return self.reference_focal_px * (width / self.input_width) / self.reference_depth_scale

    # ----------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["extra"] = dict(self.extra)
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "DTDConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise UsageError(f"unknown DTDConfig fields {unknown}; known: {sorted(names)}")
        return cls(**dict(data))

    def replace(self, **changes: Any) -> "DTDConfig":
        return dataclasses.replace(self, **changes)
