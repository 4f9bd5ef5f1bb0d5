"""The committed stand-in checkpoint (models/standin/, benchmarks/train_standin.py): loaded with the
DINO fixture encoder it beats the untrained head on a held-back synthetic pair by a wide margin."""

from __future__ import annotations

from pathlib import Path

import torch

from export.config import DTDConfig
from export.model import DTDNet
from export.synthetic import SyntheticStereo
from export.train import TrainConfig, build_model

REPO = Path(__file__).resolve().parents[2]
STANDIN = REPO / "models" / "standin" / "dtd_standin_head_fp16.pt"
EVAL_SEED = 1001  # benchmarks/train_standin.py: the held-back set
STANDIN_EPE_BOUND_PX = 6.0  # measured on this pair: stand-in 4.13 px, untrained head 14.63 px (models/README.md)


def _epe(model, item: dict, features) -> float:
    with torch.no_grad():
        out = model(item["left"][None], item["right"][None], features=features)
    valid = item["valid"][0]
    return float((out["disparity"][0, 0] - item["disp"][0])[valid].abs().mean())


def test_standin_checkpoint_beats_the_untrained_head(reference_dir):
    dino = reference_dir / "dino_vits8_random_fp16.pth"
    standin, _ = build_model(None, TrainConfig(units="pixels"), dino, init_checkpoint=STANDIN)
    # the paper's network at 96x160, the encoder's last 6 blocks (the coarse branch) trained with the head
    cfg = DTDConfig(disparity_units="pixels", input_height=96, input_width=160, trainable_encoder_blocks=6)
    assert standin.config == cfg and standin.head_state_dict().keys() == DTDNet(cfg).head_state_dict().keys()
    untrained, _ = build_model(cfg, TrainConfig(units="pixels"), dino)  # fresh head, seed 0
    standin.eval()
    untrained.eval()
    item = SyntheticStereo(1, 96, 160, seed=EVAL_SEED, lighting="mixed", quantize=True, max_disp=20.0,
                           min_disp=1.0)[0]  # held-back pair 0 (day)
    with torch.no_grad():
        # the same frozen part (patch embedding, blocks 1-6) for both; each runs its own blocks 7-12
        features = standin.encode_frozen(item["left"][None], item["right"][None])
    epe_standin, epe_untrained = _epe(standin, item, features), _epe(untrained, item, features)
    assert epe_standin <= STANDIN_EPE_BOUND_PX < epe_untrained, (epe_standin, epe_untrained)


def test_standin_checkpoint_says_it_is_a_standin():
    """Exports of it record dtd.weights = "standin", never "trained" (it is a measuring instrument)."""
    from export.checkpoints import Checkpoint

    ckpt = Checkpoint.read(STANDIN)
    assert ckpt.weights == "standin" and ckpt.describe()["weights"] == "standin"


def test_standin_checkpoint_carries_its_trained_encoder_blocks(reference_dir):
    """Blocks 7-12 of the encoder were trained with the head: the checkpoint holds them (and says
    so), they differ from the fixture's, and everything else of the encoder is the fixture."""
    from export.checkpoints import Checkpoint

    ckpt = Checkpoint.read(STANDIN)
    assert ckpt.extra["encoder_trained_blocks"] == [7, 8, 9, 10, 11, 12]
    fixture = torch.load(reference_dir / "dino_vits8_random_fp16.pth", weights_only=True)
    blocks = {k[len("encoder."):]: v for k, v in ckpt.head_state.items() if k.startswith("encoder.")}
    assert sorted({int(k.split(".")[1]) for k in blocks}) == list(range(6, 12))  # 0-based 6..11
    assert blocks.keys() == {k for k in fixture if k.startswith("blocks.") and int(k.split(".")[1]) >= 6}
    assert all(not torch.equal(blocks[k].float(), fixture[k].float()) for k in blocks if k.endswith(".weight"))
