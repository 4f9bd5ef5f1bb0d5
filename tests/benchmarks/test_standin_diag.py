"""benchmarks/standin/standin_diag.py: per-stage and per-GT-range errors of a trained head."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.standin.standin_diag import BINS, LARGE_PX, binned_errors, block_wta, diagnose, main, render, row_wta

REPO = Path(__file__).resolve().parents[2]
STANDIN = REPO / "models" / "standin" / "dtd_standin_head_fp16.pt"


@pytest.mark.parametrize("shift", [0, 2, 5])
def test_block_wta_finds_a_known_block_shift(shift):
    """Left view of a fronto-parallel scene ``shift`` cells (8 px each) away: every cell that has
    its match in the image gets exactly 8 * shift px."""
    g = torch.Generator().manual_seed(shift)
    wide = torch.rand(3, 16, 64 + 8 * shift, generator=g)
    left, right = wide[:, :, :64], wide[:, :, 8 * shift:].contiguous()  # left x matches right x - 8 * shift
    d = block_wta(left, right)
    assert d.shape == (2, 8)
    assert torch.all(d[:, shift:] == 8.0 * shift)


def test_binned_errors_on_hand_computed_pixels():
    gt = np.array([1.0, 4.0, 6.0, 12.0, 20.0, 30.0])
    pred = np.array([2.0, 4.0, 5.0, 12.0, 10.0, 20.0])
    rows = binned_errors(pred, gt)
    assert [r["share"] for r in rows] == pytest.approx([2 / 6, 1 / 6, 1 / 6, 2 / 6])
    assert [r["epe"] for r in rows] == pytest.approx([0.5, 1.0, 0.0, 10.0])
    assert [r["signed"] for r in rows] == pytest.approx([0.5, -1.0, 0.0, -10.0])
    assert rows[-1]["gt_px"] == [15.0, None]


def test_binned_errors_empty_range_and_bad_shapes():
    rows = binned_errors(np.array([1.0]), np.array([2.0]), bins=((0.0, 5.0), (5.0, 10.0)))
    assert rows[1]["share"] == 0.0 and math.isnan(rows[1]["epe"])
    with pytest.raises(ValueError, match="1-D"):
        binned_errors(np.zeros((2, 2)), np.zeros((2, 2)))


@pytest.mark.parametrize("shift", [0, 1, 3])
def test_row_wta_finds_a_known_shift(shift):
    """Right features = left shifted by ``shift`` columns (left x matches right x - shift): every
    column x >= shift gets the shift; columns left of it have no true match and get <= x."""
    torch.manual_seed(0)
    c, h, w = 16, 3, 10
    left = torch.nn.functional.normalize(torch.randn(c, h, w), dim=0)
    right = torch.zeros(c, h, w)
    right[:, :, : w - shift] = left[:, :, shift:]
    right[:, :, w - shift:] = torch.nn.functional.normalize(torch.randn(c, h, shift), dim=0)
    d = row_wta(left, right)
    assert d.shape == (h, w)
    assert torch.all(d[:, shift:] == shift)
    assert torch.all(d >= 0) and torch.all(d <= torch.arange(w).float())


@pytest.fixture(scope="module")
def standin_record(reference_dir):
    from benchmarks.standin.train_standin import held_back_set
    from export.train import TrainConfig, build_model

    model, _ = build_model(None, TrainConfig(units="pixels"), reference_dir / "dino_vits8_random_fp16.pth",
                           init_checkpoint=STANDIN)
    model.eval()
    data = held_back_set(1, (96, 160), 20.0, 1.0, seed=2002)
    with torch.no_grad():
        item = data[0]
        out = model(item["left"][None], item["right"][None])["disparity"][0, 0]  # [H, W] px
    valid = item["valid"][0].bool()
    err = (out - item["disp"][0])[valid]
    return diagnose(model, data), float(err.abs().mean()), float(err.mean()), float(out.max())


def test_diagnose_output_stage_is_the_models_output(standin_record):
    rec, epe, signed, _ = standin_record
    assert rec["stages"]["disp_final"]["epe"] == pytest.approx(epe, rel=1e-6)
    assert rec["stages"]["disp_final"]["signed"] == pytest.approx(signed, rel=1e-5, abs=1e-6)


def test_diagnose_bins_partition_the_output_error(standin_record):
    rec, epe, _, _ = standin_record
    rows = rec["final_by_gt"]
    assert len(rows) == len(BINS) and sum(r["share"] for r in rows) == pytest.approx(1.0)
    pooled = sum(r["share"] * r["epe"] for r in rows if r["share"] > 0)
    assert pooled == pytest.approx(epe, rel=1e-5)
    for stage in rec["stages"].values():
        assert abs(stage["signed"]) <= stage["epe"] + 1e-9
    c = rec["coarse_matching"]
    assert 0 < c["peak_prob"] <= 1 and c["proj_to_pos"] == pytest.approx(c["proj_norm"] / c["pos_norm"])
    assert 0 <= c["wta_zero_share"] <= 1 and 0 < c["zero_disparity_prob"] <= c["peak_prob"] + 1e-6
    # the committed stand-in (2026-12-21) is not position-locked (models/README.md): on this pair its
    # matching's argmax is the zero candidate at 0.43 of the cells (the 2026-12-18 one: at every cell,
    # so there the WTA error was the GT itself) and its projected features are 0.47 of the position
    # encoding's norm (0.028)
    assert c["wta_zero_share"] < 0.6 and c["proj_to_pos"] > 0.2
    assert c["wta_epe_px"] < 0.8 * rec["gt_mean_px"]
    assert "argmax there" in render(rec)
    assert 0 <= rec["mask_open"]["coarse"] <= 1 and "open" in render(rec)


def test_diagnose_reach(standin_record):
    """The reach figures: the output's max is the model's; shares are shares of the large cells."""
    rec, _, _, out_max = standin_record
    r = rec["reach"]
    assert r["output_max_px"] == pytest.approx(out_max, rel=1e-6)
    assert r["large_px"] == LARGE_PX and r["large_cells"] > 0  # pair 0 of seed 2002 has GT above 12 px
    assert r["gt_max_px"] >= LARGE_PX
    for key in ("matching_within_half_cell", "encoder_within_half_cell", "block_within_half_cell"):
        assert 0.0 <= r[key] <= 1.0
    assert r["global_match_max_px"] >= 0 and "raw encoder" in render(rec) and "image blocks" in render(rec)


@pytest.mark.parametrize("fresh", [False, True])
def test_cli_writes_json(reference_dir, standin_record, tmp_path, capsys, fresh):
    """The CLI's figures are diagnose()'s on the same pair; --fresh-head diagnoses the untrained
    network (another projection, so another norm)."""
    import json

    out = tmp_path / "d.json"
    assert main(["--checkpoint", str(STANDIN), "--dino-weights", str(reference_dir / "dino_vits8_random_fp16.pth"),
                 "--pairs", "1", "--threads", "1", "--out", str(out)] + (["--fresh-head"] if fresh else [])) == 0
    rec = json.loads(out.read_text())
    assert rec["pairs"] == 1 and rec["seed"] == 2002 and rec["fresh_head"] is fresh
    assert "disp_final" in capsys.readouterr().out
    same = rec["coarse_matching"]["proj_norm"] == pytest.approx(standin_record[0]["coarse_matching"]["proj_norm"])
    assert same is not fresh
