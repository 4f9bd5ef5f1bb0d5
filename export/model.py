"""The DTD network: encoder, projection head, mask, transformer, matching, refinement, upsampling.

Disparity conventions at this boundary: positive, left-referenced (left pixel x
matches right pixel x - d). ``disparity_raw`` is in the network's native units
(for the authors' checkpoint: pixel disparity at the input width divided by
``config.px_per_unit()`` = 2.45761 at 320 px); ``disparity`` is in pixels of
the input image.
"""

from __future__ import annotations

import torch
from torch import nn

from export.config import IMAGENET_MEAN, IMAGENET_STD, DTDConfig
from export.encoder import ViTEncoder
from export.head import projection_head
from export.mask import FeatureDistanceMask
from export.matching import GlobalMatching, LocalMatching
from export.position import settled, sine_position_encoding, windowed_position_encoding
from export.propagation import SelfAttnPropagation
from export.refinement import Refinement, upsample_disparity
from export.transformer import FeatureTransformer
from export.upsampler import convex_upsample, convex_upsampler

#: prefix of every head key in the authors' checkpoint (StereoDepthNet.model)
AUTHORS_PREFIX = "model."


class DTDNet(nn.Module):
    """Dusk Till Dawn stereo network as the authors' released code computes it.

    Submodule names match the authors' checkpoint (``projector``, ``transformer``,
    ``feature_flow_attn``, ``upsampler``) and the DINO checkpoint (``encoder.*``).
    """

    def __init__(self, cfg: DTDConfig) -> None:
        super().__init__()
        self.config = cfg
        self.encoder = ViTEncoder(cfg)
        self.projector = projection_head(cfg)
        self.transformer = FeatureTransformer(cfg)
        self.feature_flow_attn = SelfAttnPropagation(cfg)
        self.upsampler = convex_upsampler(cfg)
        # parameter-free stages as modules, so exported graphs and profiles name them
        self.distance_mask = FeatureDistanceMask(cfg.zeta)
        self.global_matching = GlobalMatching()
        self.refinement = Refinement()
        self.local_matching = LocalMatching(cfg.local_radius)
        # sine encodings of the config's coarse grid and fine windows, computed once (see settled);
        # other input sizes compute theirs in forward
        hf, wf = cfg.input_height // cfg.patch_stride, cfg.input_width // cfg.patch_stride  # fine grid
        c, sp = cfg.feature_dim, cfg.attn_splits_fine
        self.register_buffer("pos_coarse", settled(lambda: sine_position_encoding(hf // 2, wf // 2, c)),
                             persistent=False)  # [1, C, h8, w8]
        self.register_buffer("pos_fine", settled(lambda: windowed_position_encoding(hf, wf, c, sp)),
                             persistent=False)  # [1, C, h4, w4]
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    # ------------------------------------------------------------------------------------
    def head_state_dict(self) -> dict[str, torch.Tensor]:
        """Trained state: everything but the frozen encoder, i.e. the head and, with
        ``trainable_encoder_blocks`` > 0, the trained last encoder blocks (``encoder.blocks.N.*``)."""
        trained = {"encoder." + k for k in self.encoder.trained_block_keys()}
        return {k: v for k, v in self.state_dict().items() if not k.startswith("encoder.") or k in trained}

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    # ------------------------------------------------------------------------------------
    def forward(self, left: torch.Tensor, right: torch.Tensor,
                features: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        """Left/right RGB images in [0, 1] of shape (B, 3, H, W); ``features``: their
        :meth:`encode_frozen` output when already computed (None: run the encoder).

        Returns a dict with ``disparity`` (B, 1, H, W) in input pixels, ``disparity_raw``
        (B, 1, H, W) in native units and ``mask`` (B, 1, H, W) (1 = distinctive feature),
        and in training mode also ``preds`` (the four supervised predictions, raw units,
        each (B, 1, H, W)), ``nn_distance_fine`` (B, H/4*W/4), ``nn_distance_coarse``,
        ``mask_fine``, ``mask_coarse`` and ``global_match_prob`` (B, H/8, W/8, W/8), the 1/8
        matching's softmax over the candidate columns of each row.
        """
        s = self.stages(left, right, with_train_preds=self.training, features=features)
        out: dict[str, torch.Tensor | list[torch.Tensor]] = {
            "disparity": s["disp_final"] * self.config.px_per_unit(left.shape[3]),
            "disparity_raw": s["disp_final"],
            "mask": s["mask_full"],
        }
        if self.training:
            out["preds"] = s["train_preds"]
            for key in ("nn_distance_fine", "nn_distance_coarse", "mask_fine", "mask_coarse", "global_match_prob"):
                out[key] = s[key]
        return out

    def _project(self, features: torch.Tensor, b: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Encoder features of shape (2B, C_enc, h, w) -> left and right projections (B, C, h, w)."""
        return self.projector(features[:b].contiguous()), self.projector(features[b:].contiguous())

    def encode(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encoder features of both views (the encoder/head boundary, ``encoder_coarse``/``encoder_fine``
        in the ONNX export): left/right (B, 3, H, W) in [0, 1] -> (coarse (2B, C_enc, H/8, W/8),
        fine (2B, C_enc, H/4, W/4)), the left views first."""
        return self.encoder(self._encoder_input(left, right))  # [2B, 384, H/8, W/8], [2B, 384, H/4, W/4]

    def _encoder_input(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        images = torch.cat((left, right), dim=0)  # [2B, 3, H, W], both views in one encoder call
        if self.config.normalization == "imagenet":
            images = (images - self.image_mean) / self.image_std
        return images

    def encode_frozen(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What the frozen part of the encoder computes for both views (the feature cache's content):
        :meth:`export.encoder.ViTEncoder.frozen_part` of the images, left views first. Equal to
        :meth:`encode` when no encoder block is trained; else (tokens entering the first trained
        block (2B, 1 + H/8*W/8, C_enc), fine (2B, C_enc, H/4, W/4))."""
        return self.encoder.frozen_part(self._encoder_input(left, right))

    def stages(self, left: torch.Tensor, right: torch.Tensor, with_train_preds: bool = False,
               features: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict:
        """Every intermediate tensor of one forward pass (used by forward and the parity tests).

        ``features``: the output of :meth:`encode_frozen` for these images, computed earlier (a
        frozen encoder's feature cache); the trained encoder blocks, if any, run on it. None runs
        the encoder.
        """
        cfg = self.config
        b, _, height, width = left.shape
        cfg.check_input_size(height, width)
        s: dict = {}
        coarse, fine = self.encode(left, right) if features is None else self.encoder.trained_part(*features)
        s["dino_coarse"], s["dino_fine"] = coarse, fine
        train_preds = []

        # --- 1/8: global matching and propagation ---------------------------------------
        # each view through the projector on its own, as the authors call it: a batched call
        # is the same maths but rounds differently, and the photometric gradient amplifies that
        p0, p1 = self._project(coarse, b)  # [B, 128, h8, w8] each
        mask_c, dist_c = self.distance_mask(p0)  # [B, 1, h8, w8], [B, h8*w8]
        h8, w8 = p0.shape[2:]
        pos = self.pos_coarse  # [1, C, h8, w8]
        if pos.shape[2:] != (h8, w8):  # shape test: static when traced
            pos = sine_position_encoding(h8, w8, cfg.feature_dim, device=p0.device)
        pos = pos.to(p0.dtype)
        t_in0, t_in1 = p0 + pos, p1 + pos
        t0, t1 = self.transformer(t_in0, t_in1, splits=1)
        disp_g, prob_g = self.global_matching(t0, t1)  # [B, 1, h8, w8] in 1/8 px
        disp = (disp_g * mask_c).clamp(min=0)
        s.update(proj_coarse=(p0, p1), mask_coarse=mask_c, nn_distance_coarse=dist_c, tr_in_coarse=(t_in0, t_in1),
                 tr_out_coarse=(t0, t1), global_match_disp=disp_g, global_match_prob=prob_g,
                 disp_coarse_matched=disp)
        if with_train_preds:
            train_preds.append(upsample_disparity(disp, 8))
        disp = self.feature_flow_attn(t0, disp.detach())
        s["disp_coarse_propagated"] = disp
        if with_train_preds:
            train_preds.append(upsample_disparity(disp, 8))

        # --- 1/4: warp, local matching, residual, local propagation -----------------------
        q0, q1 = self._project(fine, b)  # [B, 128, h4, w4] each
        mask_f, dist_f = self.distance_mask(q0)  # [B, 1, h4, w4], [B, h4*w4]
        up, q1w = self.refinement(disp, q1)  # x2 disparity in 1/4 px (detached), right warped by it
        h4, w4 = q0.shape[2:]
        splits = cfg.attn_splits_fine
        pos_f = self.pos_fine  # [1, C, h4, w4]
        if pos_f.shape[2:] != (h4, w4):
            pos_f = windowed_position_encoding(h4, w4, cfg.feature_dim, splits, device=q0.device)
        pos_f = pos_f.to(q0.dtype)
        u_in0, u_in1 = q0 + pos_f, q1w + pos_f
        u0, u1 = self.transformer(u_in0, u_in1, splits=splits)
        residual, prob_l = self.local_matching(u0, u1)  # [B, 1, h4, w4] in 1/4 px
        disp = (up + residual * mask_f).clamp(min=0)
        s.update(disp_coarse_up2=up, proj_fine=(q0, q1), mask_fine=mask_f, nn_distance_fine=dist_f,
                 warped_right_proj_fine=q1w, tr_in_fine=(u_in0, u_in1), tr_out_fine=(u0, u1),
                 local_match_disp=residual, local_match_prob=prob_l, disp_fine_refined=disp)
        if with_train_preds:
            train_preds.append(upsample_disparity(disp, cfg.upsample_factor))
        disp = self.feature_flow_attn(u0, disp.detach(), cfg.prop_radius_fine)
        s["disp_fine_propagated"] = disp
        final = convex_upsample(self.upsampler, disp, u0, cfg.upsample_factor)  # [B, 1, H, W]
        f = cfg.upsample_factor
        s["disp_final"] = final
        s["mask_full"] = mask_f.repeat_interleave(f, dim=2).repeat_interleave(f, dim=3)  # [B, 1, H, W]
        if with_train_preds:
            train_preds.append(final)
            s["train_preds"] = train_preds
        return s

