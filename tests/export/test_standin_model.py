"""The committed stand-in checkpoints (models/standin/, benchmarks/standin/train_standin.py), at 96x160
and at 192x320: loaded with the DINO fixture encoder each beats the untrained head on a held-back
synthetic pair by a wide margin."""

from __future__ import annotations

from pathlib import Path

import torch

from export.config import DTDConfig
from export.model import DTDNet
from export.synthetic import SyntheticStereo
from export.standin_losses import LossWeights
from export.train import TrainConfig, build_model

REPO = Path(__file__).resolve().parents[2]
STANDIN = REPO / "models" / "standin" / "dtd_standin_head_fp16.pt"
STANDIN_192 = REPO / "models" / "standin" / "dtd_standin_head_192_fp16.pt"
EVAL_SEED = 1001  # benchmarks/standin/train_standin.py: the held-back set
STANDIN_EPE_BOUND_PX = 3.0  # measured on this pair: stand-in 1.41 px, untrained head 14.63 px; the previous
#                             stand-in (2026-12-18), position-locked, had 3.43 px (models/README.md)


def _held_back_pair() -> dict:
    return SyntheticStereo(1, 96, 160, seed=EVAL_SEED, lighting="mixed", quantize=True, max_disp=20.0,
                           min_disp=1.0)[0]  # held-back pair 0 (day)


def _models(dino):
    standin, _ = build_model(None, TrainConfig(units="pixels"), dino, init_checkpoint=STANDIN)
    # the paper's network at 96x160 with the frozen encoder: only the head was trained
    cfg = DTDConfig(disparity_units="pixels", input_height=96, input_width=160)
    assert standin.config == cfg and standin.head_state_dict().keys() == DTDNet(cfg).head_state_dict().keys()
    untrained, _ = build_model(cfg, TrainConfig(units="pixels"), dino)  # fresh head, seed 0
    return standin.eval(), untrained.eval()


def test_standin_checkpoint_beats_the_untrained_head(reference_dir):
    standin, untrained = _models(reference_dir / "dino_vits8_random_fp16.pth")
    item = _held_back_pair()
    valid = item["valid"][0]
    epe = {}
    with torch.no_grad():
        features = standin.encode_frozen(item["left"][None], item["right"][None])  # the same frozen encoder
        for name, model in (("standin", standin), ("untrained", untrained)):
            out = model(item["left"][None], item["right"][None], features=features)
            epe[name] = float((out["disparity"][0, 0] - item["disp"][0])[valid].abs().mean())
    assert epe["standin"] <= STANDIN_EPE_BOUND_PX < epe["untrained"], epe


def test_standin_global_matching_is_not_masked_out(reference_dir):
    """The 1/8 mask multiplies the global matching's disparity. Trained with the authors' loss alone,
    the previous stand-in (2026-12-17) had every coarse distance below zeta: mask 0 on every pixel,
    the 1/8 branch dead. This one was trained with the coarse distance regulariser
    (--distance-coarse) and its mask is open (measured on this pair: 1.0; the untrained head 0.22)."""
    from export.checkpoints import Checkpoint

    recorded = Checkpoint.read(STANDIN).extra["train"]  # the committed file: flat old names (beta_coarse, ...)
    assert LossWeights.split_record(recorded)[0].distance_coarse_weight > 0
    standin, untrained = _models(reference_dir / "dino_vits8_random_fp16.pth")
    item = _held_back_pair()
    with torch.no_grad():
        open_share = {name: float(m.stages(item["left"][None], item["right"][None])["mask_coarse"].mean())
                      for name, m in (("standin", standin), ("untrained", untrained))}
    assert open_share["standin"] >= 0.9 > open_share["untrained"], open_share


def test_standin_checkpoint_says_it_is_a_standin():
    """Exports of it record dtd.weights = "standin", never "trained" (it is a measuring instrument)."""
    from export.checkpoints import Checkpoint

    ckpt = Checkpoint.read(STANDIN)
    assert ckpt.weights == "standin" and ckpt.describe()["weights"] == "standin"


def test_standin_checkpoint_holds_only_the_head():
    """The encoder stayed frozen: no encoder weights in the checkpoint, none said to be trained."""
    from export.checkpoints import Checkpoint

    ckpt = Checkpoint.read(STANDIN)
    assert ckpt.extra["encoder_trained_blocks"] == []
    assert not any(k.startswith("encoder.") for k in ckpt.head_state)
    assert all(v.dtype == torch.float16 for v in ckpt.head_state.values() if v.is_floating_point())


# ------------------------------------------------------------------------------------------
# the 192x320 stand-in (fine-tuned from the 96x160 head with the supervised term)

STANDIN_192_EPE_BOUND_PX = 11.0  # measured on this pair: stand-in 9.86 px, untrained head 15.90 px; the
#                                   earlier 192x320 head (fine-tuned without the supervised term) 12.63 px


def _held_back_pair_192() -> dict:
    return SyntheticStereo(1, 192, 320, seed=EVAL_SEED, lighting="mixed", quantize=True, max_disp=40.0,
                           min_disp=2.0)[0]  # held-back pair 0 (day) of the 192x320 set


def test_standin_192_checkpoint_beats_the_untrained_head(reference_dir):
    dino = reference_dir / "dino_vits8_random_fp16.pth"
    standin, _ = build_model(None, TrainConfig(units="pixels"), dino, init_checkpoint=STANDIN_192)
    cfg = DTDConfig(disparity_units="pixels", input_height=192, input_width=320)
    assert standin.config == cfg  # the paper's network at the deployed size, frozen encoder
    untrained, _ = build_model(cfg, TrainConfig(units="pixels"), dino)
    item = _held_back_pair_192()
    valid = item["valid"][0]
    epe = {}
    with torch.no_grad():
        features = standin.eval().encode_frozen(item["left"][None], item["right"][None])
        for name, model in (("standin", standin), ("untrained", untrained.eval())):
            out = model(item["left"][None], item["right"][None], features=features)
            epe[name] = float((out["disparity"][0, 0] - item["disp"][0])[valid].abs().mean())
    assert epe["standin"] <= STANDIN_192_EPE_BOUND_PX < epe["untrained"], epe


def test_standin_192_checkpoint_records_its_supervised_term_and_holds_only_the_head():
    from export.checkpoints import Checkpoint

    ckpt = Checkpoint.read(STANDIN_192)
    assert ckpt.weights == "standin" and ckpt.extra["encoder_trained_blocks"] == []
    assert not any(k.startswith("encoder.") for k in ckpt.head_state)
    weights = LossWeights.split_record(ckpt.extra["train"])[0]
    assert weights.supervised_weight > 0 and weights.distance_coarse_weight > 0  # not self-supervised (README)
