"""Where a trained DTD head loses accuracy: error per stage, per GT disparity range, and the 1/8 matching.

    python -m benchmarks.standin.standin_diag --checkpoint models/standin/dtd_standin_head_fp16.pt \\
        --dino-weights ../shared/reference/dino_vits8_random_fp16.pth [--seed 2002] [--pairs 12] [--out F.json]

Runs the torch model (:meth:`export.model.DTDNet.stages`) on synthetic pairs of
``benchmarks.standin.train_standin.held_back_set`` (seed 2002 by default: the validation set for choices,
not the held-back seed 1001) and reports, pooled over every valid GT pixel of all pairs:

- each disparity stage (global matching, coarse propagation, the 1/8 result upsampled to 1/4,
  local refinement, fine propagation, the convex-upsampled output), bilinearly upsampled to the
  input as the trainer's predictions are: EPE and mean signed error (prediction - GT; negative
  = underestimate), px of the input, positive left-referenced disparity;
- the output's EPE and signed error per GT disparity range, with the share of pixels in it;
- the 1/8 global matching: the EPE of its winner-take-all (argmax) candidate against the GT
  averaged over each 8x8 cell, its mean peak probability, and the mean L2 norm of the projected
  coarse features against that of the sine position encoding added to them before the
  transformer (a small ratio means the matching sees mostly position, not content); and the
  share of all 1/8 cells whose winner-take-all candidate is the zero-disparity one (the same
  column in the right view) with the mean probability on that candidate: a matching whose
  argmax is always there matches position to itself and gets its disparity only from the
  softmax's spread onto the neighbouring columns;
- the share of open 1/8 and 1/4 feature-distance masks;
- the reach: the mean over pairs of the largest output and GT disparity and of the largest 1/8
  global-matching disparity; and, at the 1/8 cells whose GT (cell mean) is at least
  ``LARGE_PX``, the share whose winner-take-all candidate is within half a cell (4 px) of the
  GT, for the network's global matching, for the raw encoder features entering the
  projection head (L2-normalised, correlated along the row as the matching does) and for the
  images' own 8x8 blocks (the L1 block matcher of :func:`export.standin_losses.block_match_cost`, the
  cost's argmin). A share the encoder reaches and the matching does not is information the head
  loses.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger("benchmarks.standin.standin_diag")

#: (stage key of DTDNet.stages, its grid's downsampling factor)
STAGES = (("global_match_disp", 8), ("disp_coarse_propagated", 8), ("disp_coarse_up2", 4),
          ("disp_fine_refined", 4), ("disp_fine_propagated", 4), ("disp_final", 1))
#: GT disparity ranges [lo, hi) in px of the input
BINS = ((0.0, 5.0), (5.0, 10.0), (10.0, 15.0), (15.0, math.inf))
#: "large" GT disparity for the reach figures, px of the input (1.5 cells of the 1/8 grid)
LARGE_PX = 12.0


def row_wta(left, right):
    """Winner-take-all disparity along the row, in cells: features of shape (C, h, w) each ->
    (h, w), ``x - argmax_{x' <= x} <left[:, y, x], right[:, y, x']>`` (positive, left-referenced;
    candidates right of ``x`` are excluded, as a positive disparity needs)."""
    import torch

    c, h, w = left.shape
    from export.matching import right_of_query

    corr = torch.einsum("chx,chy->hxy", left, right)  # [h, w, w]: left column x against right column x'
    corr = corr.masked_fill(right_of_query(w), -torch.inf)  # [h, w, w]
    return (torch.arange(w).view(1, w) - corr.argmax(-1)).float()  # [h, w]


def block_wta(left, right, factor: int = 8):
    """Winner-take-all disparity of the L1 block matcher, in px of the input: images of shape
    (3, H, W) each -> (H/f, W/f), ``f * (x - argmin_{x' <= x} cost[y, x, x'])`` with the cost of
    :func:`export.standin_losses.block_match_cost` (the cells of the 1/8 matching for f = 8)."""
    import torch

    from export.standin_losses import block_match_cost
    from export.matching import right_of_query

    cost = block_match_cost(left[None], right[None], factor)[0]  # [h, w, w]: left cell x against right cell x'
    w = cost.shape[-1]
    cost = cost.masked_fill(right_of_query(w), torch.inf)  # [h, w, w]
    return (torch.arange(w).view(1, w) - cost.argmin(-1)).float() * factor  # [h, w]


def binned_errors(pred: np.ndarray, gt: np.ndarray, bins=BINS) -> list[dict]:
    """Per GT range of ``bins``: share of the pixels, EPE and mean signed error (pred - gt).

    ``pred`` and ``gt`` are 1-D arrays of the valid pixels (px). Empty ranges give share 0 and
    NaN errors."""
    if pred.shape != gt.shape or pred.ndim != 1:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must be equal 1-D arrays of valid pixels")
    out = []
    for lo, hi in bins:
        m = (gt >= lo) & (gt < hi)
        e = pred[m] - gt[m]
        out.append({"gt_px": [lo, None if math.isinf(hi) else hi], "share": float(m.mean()) if gt.size else 0.0,
                    "epe": float(np.abs(e).mean()) if e.size else math.nan,
                    "signed": float(e.mean()) if e.size else math.nan})
    return out


def diagnose(model, dataset) -> dict:
    """The figures of the module docstring for ``model`` (a DTDNet in eval mode) over ``dataset``
    (items with ``left``/``right`` (3, H, W) in [0, 1], ``disp`` (1, H, W) px and ``valid``)."""
    import torch
    import torch.nn.functional as F

    from export.refinement import upsample_disparity

    ppu = None
    preds = {k: [] for k, _ in STAGES}
    gts, wta_err, pmax, norms, masks = [], [], [], [], {"coarse": [], "fine": []}
    zero_hits, zero_prob, n_cells = 0, [], 0
    reach = {"output_max_px": [], "gt_max_px": [], "global_match_max_px": [], "large_cells": 0,
             "matching_hits": 0, "encoder_hits": 0, "block_hits": 0}
    for i in range(len(dataset)):
        item = dataset[i]
        left, right = item["left"][None], item["right"][None]  # [1, 3, H, W]
        gt, valid = item["disp"][0], item["valid"][0].bool()  # [H, W] px, [H, W]
        ppu = model.config.px_per_unit(left.shape[3])
        with torch.no_grad():
            s = model.stages(left, right)
        for key, f in STAGES:
            d = s[key] if f == 1 else upsample_disparity(s[key], f)  # [1, 1, H, W] raw units of the input grid
            preds[key].append((d[0, 0] * ppu)[valid].numpy())
        gts.append(gt[valid].numpy())
        prob = s["global_match_prob"][0]  # [h8, w8, w8]
        w8 = prob.shape[-1]
        wta = (torch.arange(w8).view(1, w8) - prob.argmax(-1)).float() * 8  # [h8, w8] px of the input (cells x 8)
        gt8 = F.avg_pool2d((gt * valid)[None, None], 8)[0, 0]  # [h8, w8]
        share8 = F.avg_pool2d(valid.float()[None, None], 8)[0, 0]  # [h8, w8]
        cells = share8 > 0.5
        wta_err.append((wta[cells] - gt8[cells] / share8[cells]).abs().numpy())
        pmax.append(prob.max(-1).values.flatten().numpy())
        zero_hits += int((wta == 0).sum())
        n_cells += wta.numel()
        zero_prob.append(torch.diagonal(prob, dim1=-2, dim2=-1).flatten().numpy())  # [h8 * w8]: p(x' = x)
        gt_cell = gt8 / share8.clamp(min=1e-6)  # [h8, w8] px, mean over the cell's valid pixels
        large = cells & (gt_cell >= LARGE_PX)
        enc = F.normalize(s["dino_coarse"].float(), dim=1)  # [2, C_enc, h8, w8]: left, right (B = 1)
        enc_wta = row_wta(enc[0], enc[1]) * 8  # [h8, w8] px of the input
        reach["large_cells"] += int(large.sum())
        reach["matching_hits"] += int(((wta - gt_cell).abs() <= 4)[large].sum())
        reach["encoder_hits"] += int(((enc_wta - gt_cell).abs() <= 4)[large].sum())
        reach["block_hits"] += int(((block_wta(left[0], right[0]) - gt_cell).abs() <= 4)[large].sum())
        reach["output_max_px"].append(float(s["disp_final"].max()) * ppu)
        reach["gt_max_px"].append(float(gt[valid].max()))
        reach["global_match_max_px"].append(float(s["global_match_disp"].max()) * 8 * ppu)
        p0 = s["proj_coarse"][0]  # [1, C, h8, w8]
        norms.append((float(p0.norm(dim=1).mean()), float(model.pos_coarse.norm(dim=1).mean())))
        masks["coarse"].append(float(s["mask_coarse"].mean()))
        masks["fine"].append(float(s["mask_fine"].mean()))
    gt_all = np.concatenate(gts)
    stages = {}
    for key, _ in STAGES:
        e = np.concatenate(preds[key]) - gt_all
        stages[key] = {"epe": float(np.abs(e).mean()), "signed": float(e.mean())}
    proj, pos = np.mean(norms, axis=0)
    return {"pairs": len(dataset), "valid_pixels": int(gt_all.size), "gt_mean_px": float(gt_all.mean()),
            "stages": stages, "final_by_gt": binned_errors(np.concatenate(preds["disp_final"]), gt_all),
            "coarse_matching": {"wta_epe_px": float(np.concatenate(wta_err).mean()),
                                "peak_prob": float(np.concatenate(pmax).mean()),
                                "proj_norm": float(proj), "pos_norm": float(pos), "proj_to_pos": float(proj / pos),
                                "wta_zero_share": _share(zero_hits, n_cells),
                                "zero_disparity_prob": float(np.concatenate(zero_prob).mean())},
            "mask_open": {k: float(np.mean(v)) for k, v in masks.items()},
            "reach": {"output_max_px": float(np.mean(reach["output_max_px"])),
                      "gt_max_px": float(np.mean(reach["gt_max_px"])),
                      "global_match_max_px": float(np.mean(reach["global_match_max_px"])),
                      "large_px": LARGE_PX, "large_cells": reach["large_cells"],
                      "matching_within_half_cell": _share(reach["matching_hits"], reach["large_cells"]),
                      "encoder_within_half_cell": _share(reach["encoder_hits"], reach["large_cells"]),
                      "block_within_half_cell": _share(reach["block_hits"], reach["large_cells"])}}


def _share(hits: int, n: int) -> float:
    return hits / n if n else math.nan


def render(rec: dict) -> str:
    lines = [f"{rec['pairs']} pairs, {rec['valid_pixels']} valid px, GT mean {rec['gt_mean_px']:.2f} px",
             "stage                        EPE px  signed px"]
    lines += [f"{k:28s} {v['epe']:7.3f}  {v['signed']:+8.3f}" for k, v in rec["stages"].items()]
    lines.append("output by GT disparity: range px   share   EPE px  signed px")
    for b in rec["final_by_gt"]:
        hi = "inf" if b["gt_px"][1] is None else f"{b['gt_px'][1]:g}"
        lines.append(f"  [{b['gt_px'][0]:g}, {hi})".ljust(34) + f"{b['share']:6.3f} {b['epe']:8.3f} {b['signed']:+9.3f}")
    c = rec["coarse_matching"]
    lines.append(f"1/8 matching: WTA EPE {c['wta_epe_px']:.2f} px, peak prob {c['peak_prob']:.2f}, "
                 f"|proj| {c['proj_norm']:.3f} vs |pos| {c['pos_norm']:.2f} ({c['proj_to_pos']:.3f})")
    lines.append(f"1/8 matching at zero disparity: argmax there at {c['wta_zero_share']:.3f} of the cells, "
                 f"mean probability {c['zero_disparity_prob']:.3f}")
    lines.append(f"mask open: 1/8 {rec['mask_open']['coarse']:.3f}, 1/4 {rec['mask_open']['fine']:.3f}")
    r = rec["reach"]
    lines.append(f"reach (mean over pairs): output max {r['output_max_px']:.2f} px, GT max {r['gt_max_px']:.2f} px, "
                 f"1/8 matching max {r['global_match_max_px']:.2f} px")
    lines.append(f"1/8 cells with GT >= {r['large_px']:g} px ({r['large_cells']}): WTA within 4 px, "
                 f"global matching {r['matching_within_half_cell']:.3f}, raw encoder features "
                 f"{r['encoder_within_half_cell']:.3f}, 8x8 image blocks {r['block_within_half_cell']:.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, required=True, help="package checkpoint (dtd-train, train_standin)")
    p.add_argument("--dino-weights", type=Path, required=True, help="the DINO file it was trained with")
    p.add_argument("--seed", type=int, default=2002, help="synthetic set seed (default %(default)s, the validation set)")
    p.add_argument("--pairs", type=int, default=12)
    p.add_argument("--max-disp", type=float, default=20.0)
    p.add_argument("--min-disp", type=float, default=1.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--fresh-head", action="store_true",
                   help="diagnose an untrained network instead: the checkpoint's architecture with a fresh "
                        "(seed 0) head and the DINO file's encoder, as the stand-in started")
    p.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    import torch

    from benchmarks.standin.train_standin import held_back_set
    from export.train import TrainConfig, build_model

    torch.set_num_threads(args.threads)
    model, _ = build_model(None, TrainConfig(units="pixels"), args.dino_weights, init_checkpoint=args.checkpoint)
    if args.fresh_head:  # the same architecture, nothing trained (train_standin's "untrained" network)
        model, _ = build_model(model.config.replace(trainable_encoder_blocks=0), TrainConfig(units="pixels"),
                               args.dino_weights)
    model.eval()
    cfg = model.config
    data = held_back_set(args.pairs, (cfg.input_height, cfg.input_width), args.max_disp, args.min_disp, args.seed)
    rec = diagnose(model, data)
    rec.update(checkpoint=str(args.checkpoint), fresh_head=args.fresh_head, seed=args.seed,
               command="python -m benchmarks.standin.standin_diag " + " ".join(argv if argv is not None else sys.argv[1:]))
    print(render(rec))
    if args.out:
        args.out.write_text(json.dumps(rec, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
