"""benchmarks/standin/train_standin.py: the start of a run (an earlier stand-in's head, a scaled projection) and its
training set."""

from __future__ import annotations

import pytest
import torch

from benchmarks.standin.train_standin import (TRAIN_SEED, _init_for, scaled_projection_init, training_set,
                                              write_head_fp16)
from export.config import DTDConfig
from export.model import DTDNet
from export.synthetic import SyntheticStereo
from export.train import TrainConfig, build_model


@pytest.fixture
def head_only(tmp_path):
    """A head-only (frozen encoder) fp16 stand-in checkpoint of a tiny config, and its encoder file."""
    cfg = DTDConfig.tiny(input_height=32, input_width=64, disparity_units="pixels")
    torch.manual_seed(3)
    dino = tmp_path / "dino.pth"
    torch.save(DTDNet(cfg).encoder.state_dict(), dino)
    model, _ = build_model(cfg, TrainConfig(units="pixels", seed=7), dino)
    path = tmp_path / "head.pt"
    write_head_fp16(path, model, cfg, 40, {"weights": "standin"})
    return cfg, dino, path, model


def test_init_for_same_config_is_the_file(head_only, tmp_path):
    cfg, dino, path, _ = head_only
    assert _init_for(cfg, path, tmp_path / "run", dino) == path


@pytest.mark.parametrize("size", [(32, 64), (64, 96)])
def test_init_for_more_trained_blocks_starts_them_from_the_encoder_file(head_only, tmp_path, size):
    cfg, dino, path, model = head_only
    new_cfg = cfg.replace(input_height=size[0], input_width=size[1], trainable_encoder_blocks=1)
    out = _init_for(new_cfg, path, tmp_path / "run", dino)
    assert out != path
    loaded, _ = build_model(None, TrainConfig(units="pixels"), dino, init_checkpoint=out)
    assert loaded.config == new_cfg
    head = {k: v for k, v in model.head_state_dict().items()}
    got = loaded.state_dict()
    assert all(torch.equal(got[k], v.half().float()) for k, v in head.items())  # the earlier phase's head
    file_state = torch.load(dino, weights_only=True)
    last = f"blocks.{cfg.depth - 1}."
    trained = [k for k in loaded.head_state_dict() if k.startswith("encoder.")]
    assert trained and all(k.startswith("encoder." + last) for k in trained)
    assert all(torch.equal(got[k], file_state[k[len("encoder."):]]) for k in trained)  # as the file had them


@pytest.mark.parametrize("change", [{"feature_dim": 16}, {"trainable_encoder_blocks": -1}])
def test_init_for_refuses_other_architectures_or_dropping_trained_blocks(head_only, tmp_path, change):
    cfg, dino, path, _ = head_only
    if change.get("trainable_encoder_blocks") == -1:  # a checkpoint with one trained block, asked for none
        one = cfg.replace(trainable_encoder_blocks=1)
        model, _ = build_model(one, TrainConfig(units="pixels"), dino)
        path = tmp_path / "one.pt"
        write_head_fp16(path, model, one, 1, {})
        change = {"trainable_encoder_blocks": 0}
    with pytest.raises(SystemExit, match="architecture differs|would drop"):
        _init_for(cfg.replace(**change), path, tmp_path / "run", dino)


@pytest.mark.parametrize("scale", [0.5, 8.0])
def test_scaled_projection_init_scales_only_the_projection_output_layer(head_only, tmp_path, scale):
    """The fresh head train() would build (seed 0), with projector.2 (weight and bias) times
    ``scale``; everything else, and what the projection sees, unchanged: its output scales by it."""
    cfg, dino, _, _ = head_only
    path = scaled_projection_init(cfg, dino, scale, tmp_path / "run" / "init.pth")  # a run folder not yet made
    fresh, _ = build_model(cfg, TrainConfig(units="pixels"), dino)
    scaled, _ = build_model(None, TrainConfig(units="pixels"), dino, init_checkpoint=path)
    want, got = fresh.state_dict(), scaled.state_dict()
    for k in want:
        factor = scale if k.startswith("projector.2.") else 1.0
        assert torch.allclose(got[k], want[k] * factor, rtol=1e-6, atol=0), k
    x = torch.randn(1, cfg.embed_dim, 3, 4)
    with torch.no_grad():
        torch.testing.assert_close(scaled.projector(x), fresh.projector(x) * scale, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("scale", [0.0, -1.0, float("nan")])
def test_scaled_projection_init_refuses_a_bad_scale(head_only, tmp_path, scale):
    cfg, dino, _, _ = head_only
    with pytest.raises(SystemExit, match="proj-init-scale"):
        scaled_projection_init(cfg, dino, scale, tmp_path / "init.pth")


def test_training_set_is_the_set_the_stand_ins_were_trained_on():
    """Seed TRAIN_SEED, day and night, 8-bit, disparities within [min, max]; never a held-back seed."""
    part = training_set(3, (32, 96), 1.0, 8.0)
    plain = SyntheticStereo(3, 32, 96, seed=TRAIN_SEED, lighting="mixed", quantize=True, max_disp=8.0, min_disp=1.0)
    assert part.seed == TRAIN_SEED and TRAIN_SEED not in (1001, 2002)
    for i in range(3):
        for key in ("left", "right", "disp"):
            assert torch.equal(part[i][key], plain[i][key]), (i, key)
        d = part[i]["disp"][part[i]["valid"].bool()]
        assert d.numel() > 0 and float(d.min()) >= 1.0 - 1e-4 and float(d.max()) <= 8.0 + 1e-4
