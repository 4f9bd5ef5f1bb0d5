"""Model behaviour beyond parity: sizes, gradients, training outputs, config round trips."""

from __future__ import annotations

import pytest
import torch

import export
from dtd_runtime.errors import UsageError
from export.config import DTDConfig
from export.model import DTDNet


def _pair(cfg, h=None, w=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    h = h or cfg.input_height
    w = w or cfg.input_width
    return torch.rand(1, 3, h, w, generator=g), torch.rand(1, 3, h, w, generator=g)


@pytest.mark.parametrize("h,w", [(64, 96), (96, 128), (128, 64)])
def test_other_sizes_work(h, w):
    torch.manual_seed(0)
    model = DTDNet(DTDConfig.tiny()).eval()
    left, right = _pair(model.config, h, w)
    with torch.no_grad():
        out = model(left, right)
    assert out["disparity"].shape == (1, 1, h, w)
    assert out["mask"].shape == (1, 1, h, w)
    assert torch.isfinite(out["disparity"]).all()
    assert (out["disparity"] >= 0).all()


def test_full_architecture_at_another_size():
    """The ViT-S/8 architecture at 128x160 (not 192x320): grids 15x19 -> fine 16x20, coarse 8x10."""
    torch.manual_seed(0)
    model = DTDNet(DTDConfig()).eval()
    left, right = _pair(model.config, 128, 160)
    with torch.no_grad():
        s = model.stages(left, right)
    assert s["dino_fine"].shape == (2, 384, 32, 40)
    assert s["dino_coarse"].shape == (2, 384, 16, 20)
    assert s["disp_final"].shape == (1, 1, 128, 160)


@pytest.mark.parametrize("h,w", [(100, 96), (64, 90), (16, 32), (0, 64)])
def test_bad_sizes_name_the_rule(h, w):
    model = DTDNet(DTDConfig.tiny()).eval()
    left, right = torch.rand(1, 3, max(h, 1), w), torch.rand(1, 3, max(h, 1), w)
    with pytest.raises(UsageError, match="multiples of 32"):
        with torch.no_grad():
            model(left, right) if h else DTDConfig.tiny().check_input_size(h, w)


def test_gradients_reach_head_not_encoder():
    torch.manual_seed(0)
    model = DTDNet(DTDConfig.tiny(zeta=0.0)).train()
    left, right = _pair(model.config)
    out = model(left, right)
    loss = sum(p.mean() for p in out["preds"]) + out["nn_distance_fine"].mean()
    loss.backward()
    for name, p in model.named_parameters():
        if name.startswith("encoder."):
            assert not p.requires_grad and p.grad is None, name
        else:
            assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient for {name}"
    assert not model.encoder.training  # frozen encoder stays in eval mode


def test_training_outputs():
    torch.manual_seed(0)
    model = DTDNet(DTDConfig.tiny()).train()
    left, right = _pair(model.config)
    out = model(left, right)
    assert len(out["preds"]) == 4
    for p in out["preds"]:
        assert p.shape == (1, 1, 64, 96)
    torch.testing.assert_close(out["preds"][3], out["disparity_raw"])
    assert out["nn_distance_fine"].shape == (1, 16 * 24)
    assert out["nn_distance_coarse"].shape == (1, 8 * 12)
    model.eval()
    assert set(model(left, right)) == {"disparity", "disparity_raw", "mask"}


def test_eval_is_deterministic_and_batch_independent():
    torch.manual_seed(0)
    model = DTDNet(DTDConfig.tiny()).eval()
    a = _pair(model.config, seed=1)
    b = _pair(model.config, seed=2)
    with torch.no_grad():
        single = model(*a)["disparity"]
        batch = model(torch.cat([a[0], b[0]]), torch.cat([a[1], b[1]]))["disparity"]
    torch.testing.assert_close(batch[:1], single, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("units,width,expected", [("reference", 320, 2.45761), ("reference", 640, 4.91522),
                                                  ("pixels", 320, 1.0)])
def test_px_per_unit(units, width, expected):
    assert DTDConfig(disparity_units=units).px_per_unit(width) == pytest.approx(expected)


def test_config_round_trip_and_validation():
    cfg = DTDConfig(normalization="imagenet", zeta=0.3)
    assert DTDConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(UsageError, match="unknown DTDConfig fields"):
        DTDConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    for bad in (dict(encoder="resnet"), dict(normalization="zscore"), dict(zeta=-1.0), dict(zeta=float("nan")),
                dict(split_block=12), dict(patch_stride=3)):
        with pytest.raises(UsageError):
            DTDConfig(**bad)


def test_dinov2_option_builds_and_runs():
    cfg = DTDConfig.dinov2_vits14(embed_dim=64, depth=4, num_heads=2, split_block=2, pretrain_grid=8,
                                  proj_hidden=64, feature_dim=32, num_transformer_layers=2,
                                  input_height=112, input_width=168)
    assert cfg.size_multiple == 56
    model = export.load_model(config=cfg, random_encoder=True).model
    assert "encoder.blocks.0.ls1.gamma" in model.state_dict()
    assert "encoder.mask_token" in model.state_dict()
    left, right = _pair(cfg)
    with torch.no_grad():
        out = model(left, right)
    assert out["disparity"].shape == (1, 1, 112, 168)


def test_settled_returns_the_value_two_calls_agree_on():
    from export.position import settled

    values = iter([torch.tensor([1.0001]), torch.tensor([1.0]), torch.tensor([1.0])])  # one bad first call
    assert torch.equal(settled(lambda: next(values)), torch.tensor([1.0]))
    counter = iter(range(10))
    with pytest.raises(RuntimeError, match="did not settle after 4"):
        settled(lambda: torch.tensor([float(next(counter))]))
