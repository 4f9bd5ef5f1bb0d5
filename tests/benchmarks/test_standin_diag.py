"""benchmarks/standin_diag.py: per-stage and per-GT-range errors of a trained head."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.standin_diag import BINS, binned_errors, diagnose, main, render

REPO = Path(__file__).resolve().parents[2]
STANDIN = REPO / "models" / "standin" / "dtd_standin_head_fp16.pt"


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


@pytest.fixture(scope="module")
def standin_record(reference_dir):
    from benchmarks.train_standin import held_back_set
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
    return diagnose(model, data), float(err.abs().mean()), float(err.mean())


def test_diagnose_output_stage_is_the_models_output(standin_record):
    rec, epe, signed = standin_record
    assert rec["stages"]["disp_final"]["epe"] == pytest.approx(epe, rel=1e-6)
    assert rec["stages"]["disp_final"]["signed"] == pytest.approx(signed, rel=1e-5, abs=1e-6)


def test_diagnose_bins_partition_the_output_error(standin_record):
    rec, epe, _ = standin_record
    rows = rec["final_by_gt"]
    assert len(rows) == len(BINS) and sum(r["share"] for r in rows) == pytest.approx(1.0)
    pooled = sum(r["share"] * r["epe"] for r in rows if r["share"] > 0)
    assert pooled == pytest.approx(epe, rel=1e-5)
    for stage in rec["stages"].values():
        assert abs(stage["signed"]) <= stage["epe"] + 1e-9
    c = rec["coarse_matching"]
    assert 0 < c["peak_prob"] <= 1 and c["proj_to_pos"] == pytest.approx(c["proj_norm"] / c["pos_norm"])
    assert 0 <= rec["mask_open"]["coarse"] <= 1 and "open" in render(rec)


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
