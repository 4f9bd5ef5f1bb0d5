"""Trainer: loss and gradient parity with the authors' training step, smoke run, exact resume,
DDP on CPU (gloo, two processes) and the dtd-train CLI."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

import export
from dtd_runtime.errors import EXIT_CODES, UsageError
from export.checkpoints import read_package_checkpoint
from export.config import DTDConfig
from export.synthetic import SyntheticStereo
from export.train import LAST, TrainConfig, step_losses, train, training_intrinsics
from export.standin_losses import LossWeights
from export.train_cli import build_parser, loss_weights
from export.train_cli import main as train_main
from tests.fixtures import on_recorded_cpu

LOSS_RTOL = 1e-4  # issue 3: each term and the total
# issue 3: every per-parameter gradient L2 norm, 1e-3 on the recording's kernel ISA (AVX-512,
# where the reference was recorded). Kernels of other ISAs sum fp32 in another order: worst 4.2e-3
# (cross-attention q/k projections) on an AVX2-only AMD EPYC Zen 3, so 1e-2 there.
GRAD_RTOL = 1e-3 if on_recorded_cpu() else 1e-2
GRAD_ATOL = 1e-9


def tiny_cfg() -> DTDConfig:
    return DTDConfig.tiny(input_height=32, input_width=64)  # the smallest input tiny allows: fast steps


def tiny_pairs(n: int, seed: int = 0) -> SyntheticStereo:
    cfg = tiny_cfg()
    return SyntheticStereo(n, cfg.input_height, cfg.input_width, seed=seed, max_disp=12.0, cache=True)


def tcfg(tmp_path, **kw) -> TrainConfig:
    base = dict(batch_size=2, lr=1e-3, val_fraction=0.0, out_dir=str(tmp_path), progress=False, epochs=50)
    base.update(kw)
    return TrainConfig(**base)


# ------------------------------------------------------------------------------------------
# parity with the authors' training step (full-size model, pair 0, reference units)


def test_training_intrinsics_are_the_authors_at_320(reference_dir):
    with np.load(reference_dir / "dtd_reference.npz") as z:
        k = z["train_K"]
    np.testing.assert_allclose(training_intrinsics(DTDConfig(), 192, 320).numpy(), k, rtol=1e-6)
    # any config: the warp shift fx / 100 equals px_per_unit at that width
    cfg = DTDConfig.tiny()
    assert training_intrinsics(cfg, 64, 96)[0, 0, 0].item() / 100 == pytest.approx(cfg.px_per_unit(96))
    assert training_intrinsics(cfg, 64, 192)[0, 0, 0].item() / 100 == pytest.approx(cfg.px_per_unit(192))


def test_loss_and_gradient_parity(reference_dir, recorded_threads):
    cfg = DTDConfig(normalization="imagenet")  # train.py normalises
    model = export.load_model(reference_dir / "dino_vits8_random_fp16.pth", reference_dir / "dtd_head_random.pth",
                              config=cfg).model
    model.train()
    with np.load(reference_dir / "dtd_reference.npz") as z:
        ref = {k: z[k] for k in z.files if k.startswith(("train_", "input_"))}
    left, right = torch.from_numpy(ref["input_left_0"]), torch.from_numpy(ref["input_right_0"])
    losses, _ = step_losses(model, cfg, left, right, units="reference", K=torch.from_numpy(ref["train_K"]),
                            pose=torch.from_numpy(ref["train_pose"]))
    np.testing.assert_allclose(losses["photo"].detach().numpy(), ref["train_loss_photo"], rtol=LOSS_RTOL)
    np.testing.assert_allclose(losses["smooth"].detach().numpy(), ref["train_loss_smooth"], rtol=LOSS_RTOL)
    np.testing.assert_allclose(losses["distance"].item(), ref["train_loss_distance"][0], rtol=LOSS_RTOL)
    np.testing.assert_allclose(losses["total"].item(), ref["train_loss_total"][0], rtol=LOSS_RTOL)

    losses["total"].backward()
    keys = [k[len("model."):] for k in torch.load(reference_dir / "dtd_head_random.pth", weights_only=True)]
    params = dict(model.named_parameters())
    assert len(keys) == len(ref["train_grad_l2norm"]) == 108
    assert all(params[k].grad is not None for k in keys)
    assert all(p.grad is None for n, p in params.items() if n.startswith("encoder."))  # frozen
    norms = np.array([params[k].grad.norm().item() for k in keys])
    expected = ref["train_grad_l2norm"]
    rel = np.abs(norms - expected) / np.abs(expected)
    worst = {keys[i]: f"{rel[i]:.2e}" for i in np.argsort(-rel)[:5]}
    np.testing.assert_allclose(norms, expected, rtol=GRAD_RTOL, atol=GRAD_ATOL, err_msg=str(worst))


# ------------------------------------------------------------------------------------------
# runs of the tiny config


def test_smoke_run_lowers_the_loss(tmp_path):
    # 4 pairs, batch 4: every step sees the same batch, so the loss must go down
    res = train(tiny_cfg(), tcfg(tmp_path, batch_size=4, max_steps=10, lr=2e-3), tiny_pairs(4))
    assert res.step == 10 and res.config.disparity_units == "pixels"
    lines = [json.loads(s) for s in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    totals = [r["total"] for r in lines if r["kind"] == "train"]
    assert len(totals) == 10
    assert min(totals[-3:]) < totals[0]
    rec = lines[-2] if lines[-1]["kind"] == "val" else lines[-1]
    for key in ("step", "total", "photo_0", "photo_3", "smooth_0", "distance", "lr", "pairs_per_s", "time"):
        assert key in rec
    assert (tmp_path / "last.pth").is_file() and (tmp_path / "best.pth").is_file()


def test_coarse_distance_regulariser_raises_the_coarse_distances(tmp_path):
    # the same 4 pairs, seed and steps; only distance_coarse_weight differs. The coarse nearest-neighbour
    # distances (the input of the 1/8 mask) must rise more with the term than without it.
    pairs = tiny_pairs(4)
    batch = {k: torch.stack([pairs[i][k] for i in range(4)]) for k in ("left", "right")}
    torch.manual_seed(0)
    start = export.DTDNet(tiny_cfg()).train()
    _, out0 = step_losses(start, start.config, batch["left"], batch["right"], units="pixels")
    rise, logged = {}, {}
    for beta in (0.0, 1.0):
        run = tmp_path / f"beta{beta}"
        weights = LossWeights(distance_coarse_weight=beta)
        res = train(tiny_cfg(), tcfg(run, batch_size=4, max_steps=15, lr=2e-3, loss=weights), pairs)
        losses, out = step_losses(res.model.train(), res.config, batch["left"], batch["right"], units="pixels",
                                  weights=weights)
        rise[beta] = float((out["nn_distance_coarse"].mean() - out0["nn_distance_coarse"].mean()).detach())
        lines = [json.loads(s) for s in (run / "train_log.jsonl").read_text().splitlines()]
        logged[beta] = ("distance_coarse" in losses, all("distance_coarse" in r for r in lines if r["kind"] == "train"))
    assert logged == {0.0: (False, False), 1.0: (True, True)}
    assert rise[1.0] > rise[0.0] + 0.05, rise


def test_pyramid_photometric_terms_are_trained_and_logged(tmp_path):
    tc = tcfg(tmp_path, batch_size=2, max_steps=2, loss={"photo_pyramid": [2, 4], "photo_pyramid_weight": 0.5})
    assert tc.loss.photo_pyramid == (2, 4) and TrainConfig(**tc.to_dict()) == tc  # a list from JSON reads back
    assert TrainConfig.from_dict(json.loads(json.dumps(tc.to_dict()))) == tc
    train(tiny_cfg(), tc, tiny_pairs(2))
    recs = [json.loads(s) for s in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    rec = next(r for r in recs if r["kind"] == "train")
    terms = [rec[f"photo_pyramid_{i}_{j}"] for i in range(4) for j in range(2)]
    assert math.isclose(rec["photo_pyramid_sum"], sum(terms), rel_tol=1e-6)
    rest = rec["photo_sum"] + rec["distance"] + 0.1 * rec["smooth_sum"]  # beta1 = 1, beta2 = 0.1
    assert math.isclose(rec["total"], rest + 0.5 * rec["photo_pyramid_sum"], rel_tol=1e-5)


def test_match_photo_term_is_trained_and_logged(tmp_path):
    """``match_photo_weight`` > 0: the training forward's 1/8 matching probabilities (a distribution over
    each row's candidates) feed the expected block cost, which is logged and in the total."""
    tc = tcfg(tmp_path, batch_size=2, max_steps=2, loss=LossWeights(match_photo_weight=0.5))
    assert TrainConfig(**tc.to_dict()) == tc
    res = train(tiny_cfg(), tc, tiny_pairs(2))
    recs = [json.loads(s) for s in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    rec = next(r for r in recs if r["kind"] == "train")
    rest = rec["photo_sum"] + rec["distance"] + 0.1 * rec["smooth_sum"]  # beta1 = 1, beta2 = 0.1
    assert rec["match_photo"] > 0
    assert math.isclose(rec["total"], rest + 0.5 * rec["match_photo"], rel_tol=1e-5)
    item = tiny_pairs(1)[0]
    cfg = res.config
    _, out = step_losses(res.model.train(), cfg, item["left"][None], item["right"][None], units="pixels")
    prob = out["global_match_prob"]
    h8, w8 = cfg.input_height // 8, cfg.input_width // 8
    assert prob.shape == (1, h8, w8, w8)
    torch.testing.assert_close(prob.detach().sum(-1), torch.ones(1, h8, w8))
    assert float(prob.detach().triu(1).abs().max()) == 0.0  # no candidate right of the query


def test_supervised_term_is_trained_logged_and_lowers_the_error_to_ground_truth(tmp_path):
    """``supervised_weight`` > 0: the batch's ground truth reaches the loss (the logged term is the
    mean L1 of the predictions), and the same steps get closer to it than the self-supervised loss."""
    pairs = tiny_pairs(4)
    gt = torch.stack([pairs[i]["disp"] for i in range(4)])  # [4, 1, H, W] px
    valid = torch.stack([pairs[i]["valid"] for i in range(4)])  # [4, 1, H, W]
    epe = {}
    for w in (0.0, 1.0):
        run = tmp_path / f"w{w}"
        weights = LossWeights(supervised_weight=w)
        res = train(tiny_cfg(), tcfg(run, batch_size=4, max_steps=20, lr=2e-3, loss=weights), pairs)
        lines = [json.loads(s) for s in (run / "train_log.jsonl").read_text().splitlines()]
        assert all(("supervised" in r) == (w > 0) for r in lines if r["kind"] == "train")
        left = torch.stack([pairs[i]["left"] for i in range(4)])
        right = torch.stack([pairs[i]["right"] for i in range(4)])
        with torch.no_grad():
            losses, out = step_losses(res.model.train(), res.config, left, right, units="pixels", weights=weights,
                                      gt=(gt, valid))
        if w > 0:
            want = torch.stack([((p - gt).abs() * valid).sum() / valid.sum() for p in out["preds"]]).mean()
            torch.testing.assert_close(losses["supervised"], want)
        epe[w] = float(((out["preds"][-1] - gt).abs() * valid).sum() / valid.sum())
    assert epe[1.0] < 0.8 * epe[0.0], epe


def test_batch_gt_is_none_unless_every_item_has_ground_truth():
    from export.train import batch_gt, collate_pairs

    item = tiny_pairs(1)[0]
    unlabelled = {k: item[k] for k in ("left", "right")}
    disp, valid = batch_gt(collate_pairs([item, item]), "cpu")
    assert disp.shape == valid.shape == (2, 1, *item["disp"].shape[-2:]) and valid.dtype == torch.bool
    assert batch_gt(collate_pairs([item, unlabelled]), "cpu") is None


def test_train_config_refuses_bad_loss_weights():
    for bad in (-1.0, float("nan")):
        with pytest.raises(UsageError, match="distance_coarse_weight"):
            TrainConfig(loss={"distance_coarse_weight": bad})
        with pytest.raises(UsageError, match="distance_coarse_weight"):
            TrainConfig.from_dict({"beta_coarse": bad})  # the old name, validated as the field
    with pytest.raises(UsageError, match="loss must be a LossWeights"):
        TrainConfig(loss=0.5)
    with pytest.raises(UsageError, match="units='pixels'"):
        TrainConfig(units="reference", loss=LossWeights(photo_pyramid=(2,)))
    with pytest.raises(UsageError, match=r"unknown TrainConfig entries \['beta3'\]"):
        TrainConfig.from_dict({"beta3": 1.0})


#: results files whose train_config TrainConfig.to_dict wrote before LossWeights (flat beta1, beta_coarse, ...)
RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results"
_CONFIGS = {p.name: json.loads(p.read_text()).get("train_config") for p in RESULTS.glob("train_*.json")}
OLD_RESULTS = sorted(n for n, c in _CONFIGS.items() if c is not None and "loss" not in c)
#: results files written since, with the LossWeights under "loss"
NEW_RESULTS = sorted(n for n, c in _CONFIGS.items() if c is not None and "loss" in c)


@pytest.mark.parametrize("name", NEW_RESULTS)
def test_train_config_reads_the_recorded_results_with_loss_weights(name):
    """Each recorded config reads back as written; a weight added since (supervised_weight) takes its
    default, the authors' loss."""
    tc = TrainConfig.from_dict(_CONFIGS[name])
    recorded = {**_CONFIGS[name], "loss": {**LossWeights().to_dict(), **_CONFIGS[name]["loss"]}}
    assert tc.to_dict() == recorded and TrainConfig.from_dict(tc.to_dict()) == tc


@pytest.mark.parametrize("name", OLD_RESULTS)
def test_train_config_reads_the_recorded_results_flat_loss_names(name):
    old = json.loads((RESULTS / name).read_text())["train_config"]
    assert "loss" not in old and "beta1" in old  # written before LossWeights
    tc = TrainConfig.from_dict(old)
    got = tc.loss
    assert (got.beta1, got.beta2, got.smooth_weights) == (old["beta1"], old["beta2"], tuple(old["smooth_weights"]))
    assert got.distance_coarse_weight == old.get("beta_coarse", 0.0)
    assert got.photo_pyramid == tuple(old.get("photo_pyramid", ()))
    assert got.photo_pyramid_weight == old.get("beta_pyramid", 1.0)
    assert got.match_photo_weight == old.get("beta_match", 0.0)
    assert got.match_temperature == old.get("match_temperature", 0.0)
    assert (tc.lr, tc.seed, tc.units) == (old["lr"], old["seed"], old["units"])
    assert TrainConfig.from_dict(tc.to_dict()) == tc  # and the new form reads back


def test_checkpoint_train_config_reads_back(tmp_path):
    tc = tcfg(tmp_path, batch_size=2, max_steps=1, loss=LossWeights(distance_coarse_weight=0.5, match_photo_weight=0.25))
    train(tiny_cfg(), tc, tiny_pairs(2))
    saved = read_package_checkpoint(tmp_path / LAST)["extra"]["train_config"]
    assert saved["loss"]["distance_coarse_weight"] == 0.5 and "beta_coarse" not in saved
    assert TrainConfig.from_dict(saved) == tc


@pytest.mark.parametrize("argv, want", [
    ([], LossWeights()),
    (["--distance-coarse", "1", "--photo-pyramid", "2", "4", "--photo-pyramid-weight", "0.5",
      "--match-photo-weight", "4", "--match-temperature", "0.01"],
     LossWeights(distance_coarse_weight=1.0, photo_pyramid=(2, 4), photo_pyramid_weight=0.5, match_photo_weight=4.0,
                 match_temperature=0.01)),
])
def test_cli_loss_flags_set_their_fields(argv, want):
    """Each loss flag's destination is its LossWeights field, its default the field's default."""
    args = build_parser().parse_args(["--synthetic", "2"] + argv)
    assert loss_weights(args) == want
    dests = {a.dest for a in build_parser()._actions}
    ours = {f.name for f in dataclasses.fields(LossWeights) if f.name not in ("beta1", "beta2", "smooth_weights")}
    assert ours <= dests


def _optimizer_tensors(state: dict) -> list[torch.Tensor]:
    return [v for s in state["state"].values() for v in (s["exp_avg"], s["exp_avg_sq"], torch.as_tensor(s["step"]))]


def test_resume_is_exact(tmp_path):
    data = tiny_pairs(6)  # 3 steps per epoch at batch 2: step 2 stops mid-epoch, step 4 is in the next
    straight = train(tiny_cfg(), tcfg(tmp_path / "a", max_steps=4), data)
    train(tiny_cfg(), tcfg(tmp_path / "b", max_steps=2), data)
    resumed = train(None, tcfg(tmp_path / "b", max_steps=4), data, resume=tmp_path / "b" / LAST)
    assert straight.step == resumed.step == 4 and straight.epoch == resumed.epoch == 1
    sa, sb = straight.model.state_dict(), resumed.model.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    ca, cb = read_package_checkpoint(tmp_path / "a" / LAST), read_package_checkpoint(tmp_path / "b" / LAST)
    assert ca["step"] == cb["step"] == 4
    for x, y in zip(_optimizer_tensors(ca["optimizer"]), _optimizer_tensors(cb["optimizer"]), strict=True):
        assert torch.equal(x, y)


def _train_losses(log_path) -> list[float]:
    return [r["total"] for r in map(json.loads, open(log_path).read().splitlines()) if r["kind"] == "train"]


@pytest.mark.parametrize("blocks", [0, 1, 2])  # tiny: depth 4, split 2, so 2 is the whole coarse branch
@pytest.mark.parametrize("dtype, rtol", [("float32", 0.0), ("float16", 1e-3)])
def test_feature_cache_gives_the_uncached_losses(tmp_path, dtype, rtol, blocks):
    # fp32 cache at batch 1: the head sees bit-identical features, so the losses are equal;
    # fp16 rounds the features (relative 2^-11), which moves the loss by well under 1e-3.
    # With trained encoder blocks the cache holds the tokens entering the first of them, the
    # blocks run (and train) every step: the two paths still agree, and the blocks' weights too
    data = tiny_pairs(3)
    cfg = tiny_cfg().replace(trainable_encoder_blocks=blocks)
    plain = train(cfg, tcfg(tmp_path / "a", batch_size=1, max_steps=2), data)
    cache_dir = tmp_path / "cache"
    cached = train(cfg, tcfg(tmp_path / "b", batch_size=1, max_steps=2, cache_features=str(cache_dir),
                             cache_dtype=dtype), data)
    a, b = _train_losses(plain.log_path), _train_losses(cached.log_path)
    assert len(a) == len(b) == 2
    np.testing.assert_allclose(b, a, rtol=rtol, atol=0)
    if dtype == "float32":
        assert b == a  # exact
    else:
        assert b != a  # the fp16 cache did round: the test can tell the two paths apart
    name = "coarse_in" if blocks else "coarse"
    assert len(list(cache_dir.glob(f"*.{name}.npy"))) == 2 * len(data)  # one entry per image
    assert not list(cache_dir.glob(f"*.{'coarse' if blocks else 'coarse_in'}.npy"))
    manifest = json.loads((cache_dir / "manifest.json").read_text())
    assert manifest["dtype"] == dtype and len(manifest["contexts"]) == 1
    if dtype == "float32":
        sa, sb = plain.model.state_dict(), cached.model.state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_trained_encoder_blocks_train_and_the_rest_stays(tmp_path):
    """Only the last N blocks change; they are in the checkpoint's head weights and a resumed run
    (which loads the encoder from the checkpoint, then those blocks) continues exactly."""
    cfg = tiny_cfg().replace(trainable_encoder_blocks=1)
    data = tiny_pairs(4)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)  # build_model's seed: the same initial weights
        before = export.DTDNet(cfg)
    straight = train(cfg, tcfg(tmp_path / "a", max_steps=4), data)
    after = straight.model.encoder.state_dict()
    first = before.encoder.state_dict()
    changed = sorted({k.split(".")[1] for k in after if k.startswith("blocks.") and not torch.equal(after[k], first[k])})
    assert changed == ["3"]  # the last block (0-based 3 of depth 4)
    assert all(torch.equal(after[k], first[k]) for k in after if not k.startswith("blocks.3."))
    head = read_package_checkpoint(tmp_path / "a" / LAST)["model"]
    assert {k for k in head if k.startswith("encoder.")} == {"encoder." + k for k in after if k.startswith("blocks.3.")}
    train(cfg, tcfg(tmp_path / "b", max_steps=2), data)
    resumed = train(None, tcfg(tmp_path / "b", max_steps=4), data, resume=tmp_path / "b" / LAST)
    sa, sb = straight.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_cosine_schedule_decays_to_zero(tmp_path):
    t = TrainConfig(lr=1e-3, lr_schedule="cosine", warmup_steps=2)
    lrs = [t.lr_at(s, 10) for s in range(10)]
    assert lrs[0] == pytest.approx(0.5e-3 * 0.5 * (1 + np.cos(0.0)))  # half of the warm-up
    assert lrs[1] == pytest.approx(1e-3 * 0.5 * (1 + np.cos(np.pi / 10)))
    assert all(a > b for a, b in zip(lrs[1:], lrs[2:])) and lrs[-1] < 0.03e-3
    assert TrainConfig(lr=1e-3).lr_at(7, 10) == 1e-3  # constant: the authors'
    data = tiny_pairs(6)
    run = dict(max_steps=4, lr_schedule="cosine", warmup_steps=1)
    straight = train(tiny_cfg(), tcfg(tmp_path / "a", **run), data)
    logged = [r["lr"] for r in map(json.loads, open(straight.log_path).read().splitlines()) if r["kind"] == "train"]
    cos = TrainConfig(lr=1e-3, **{k: v for k, v in run.items() if k != "max_steps"})
    assert logged == [cos.lr_at(s, 4) for s in range(4)]
    with pytest.raises(UsageError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")


def test_feature_cache_refuses_a_trained_encoder(tmp_path):
    with pytest.raises(UsageError, match="frozen encoder"):
        train(DTDConfig.tiny(input_height=32, input_width=64, freeze_encoder=False),
              tcfg(tmp_path, max_steps=1, cache_features=str(tmp_path / "c")), tiny_pairs(2))


def test_resume_refuses_other_units(tmp_path):
    train(tiny_cfg(), tcfg(tmp_path, max_steps=1), tiny_pairs(2))
    with pytest.raises(UsageError, match="units"):
        train(None, tcfg(tmp_path, max_steps=2, units="reference"), tiny_pairs(2), resume=tmp_path / LAST)


# ------------------------------------------------------------------------------------------
# DDP on CPU


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    cfg = TrainConfig(batch_size=1, max_steps=1, lr=1e-3, val_fraction=0.0, out_dir=os.path.join(out, "run"),
                      progress=False, device="cpu")
    res = train(tiny_cfg(), cfg, tiny_pairs(2))
    torch.save({"head": res.model.head_state_dict(), "last": str(res.last_checkpoint)},
               os.path.join(out, f"rank{rank}.pt"))


def test_ddp_gloo_two_processes_stay_identical(tmp_path):
    mp.spawn(_ddp_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert r0["head"].keys() == r1["head"].keys()
    assert all(torch.equal(r0["head"][k], r1["head"][k]) for k in r0["head"])
    with torch.random.fork_rng():
        torch.manual_seed(0)  # TrainConfig.seed: the initial head of both ranks
        init = export.DTDNet(tiny_cfg()).head_state_dict()
    assert any(not torch.equal(init[k], r0["head"][k]) for k in init)  # a step was taken
    assert r0["last"].endswith(LAST) and r1["last"] == "None"  # only rank 0 writes
    assert read_package_checkpoint(tmp_path / "run" / LAST)["extra"]["world_size"] == 2


# ------------------------------------------------------------------------------------------
# CLI


@pytest.mark.parametrize("argv, code", [
    ([], "usage"),
    (["--synthetic", "2"], "usage"),  # neither --dino-weights nor --random-encoder
    (["--synthetic", "2", "--random-encoder", "--dino-weights", "x.pth"], "usage"),
    (["--synthetic", "2", "--random-encoder", "--data", "d"], "usage"),
    (["--synthetic", "2", "--random-encoder", "--batch-size", "0"], "usage"),
    (["--synthetic", "2", "--random-encoder", "--arch", "huge"], "usage"),
    (["--synthetic", "2", "--random-encoder", "--distance-coarse", "-1"], "usage"),
    (["--synthetic", "2", "--random-encoder", "--photo-pyramid", "1"], "usage"),
    (["--synthetic", "2", "--random-encoder", "--match-photo-weight", "-1"], "usage"),
    (["--synthetic", "2", "--random-encoder", "--photo-pyramid", "2", "--units", "reference"], "usage"),
    (["--robotcar", "r", "--random-encoder"], "usage"),  # no --split
    (["--data", "/nonexistent/pairs", "--random-encoder", "--arch", "tiny"], "input"),
    (["--resume", "/nonexistent/last.pth", "--synthetic", "2"], "model"),
])
def test_cli_bad_arguments(argv, code, tmp_path, capsys):
    assert train_main(argv + ["--out", str(tmp_path)]) == EXIT_CODES[code]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dtd-train: error:")


def test_cli_tiny_synthetic_run_and_resume(tmp_path, capsys):
    out = tmp_path / "run"
    base = ["--synthetic", "4", "--random-encoder", "--arch", "tiny", "--batch-size", "2", "--val-fraction", "0.25",
            "--no-progress", "--out", str(out)]
    assert train_main(base + ["--max-steps", "2"]) == 0
    assert (out / "last.pth").is_file() and (out / "best.pth").is_file()
    records = [json.loads(s) for s in (out / "train_log.jsonl").read_text().splitlines()]
    assert {r["kind"] for r in records} == {"train", "val"}
    assert [r["step"] for r in records if r["kind"] == "train"] == [1, 2]
    ckpt = read_package_checkpoint(out / "last.pth")
    assert ckpt["config"]["disparity_units"] == "pixels" and ckpt["step"] == 2
    # the checkpoint feeds load_model (dtd-export) with its config
    loaded = export.load_model(checkpoint=out / "last.pth", random_encoder=True)
    assert loaded.config == DTDConfig.from_dict(ckpt["config"])
    # resuming takes the architecture from the checkpoint; a contradicting --arch is refused
    resume = ["--synthetic", "4", "--batch-size", "2", "--val-fraction", "0.25", "--no-progress", "--out", str(out),
              "--resume", str(out / "last.pth")]
    capsys.readouterr()
    assert train_main(resume + ["--arch", "vits8", "--max-steps", "3"]) == EXIT_CODES["usage"]
    assert "contradicts" in capsys.readouterr().err
    assert train_main(resume + ["--max-steps", "3"]) == 0
    assert read_package_checkpoint(out / "last.pth")["step"] == 3


def test_cli_fine_tune_reads_the_checkpoint_once(tmp_path, monkeypatch):
    """dtd-train --checkpoint parses the file once (export.checkpoints.Checkpoint) and starts from that object."""
    first = tmp_path / "first"
    base = ["--synthetic", "2", "--random-encoder", "--batch-size", "1", "--val-fraction", "0", "--no-progress",
            "--max-steps", "1"]
    assert train_main(base + ["--arch", "tiny", "--out", str(first)]) == 0
    loads = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda f, *a, **k: loads.append(Path(f).name) or real_load(f, *a, **k))
    assert train_main(base + ["--checkpoint", str(first / "last.pth"), "--out", str(tmp_path / "second")]) == 0
    assert loads == ["last.pth"]


def test_cli_cache_features(tmp_path):
    cache = tmp_path / "cache"
    argv = ["--synthetic", "3", "--random-encoder", "--arch", "tiny", "--batch-size", "1", "--val-fraction", "0",
            "--no-progress", "--max-steps", "2", "--cache-features", str(cache), "--cache-dtype", "float32"]
    assert train_main(argv + ["--out", str(tmp_path / "a")]) == 0
    assert len(list(cache.glob("*.fine.npy"))) == 6  # 3 pairs, 2 views each
    assert json.loads((cache / "manifest.json").read_text())["dtype"] == "float32"
    # a second run reads the cache and gives the same losses
    assert train_main(argv + ["--out", str(tmp_path / "b")]) == 0
    assert _train_losses(tmp_path / "a" / "train_log.jsonl") == _train_losses(tmp_path / "b" / "train_log.jsonl")


@pytest.mark.slow
def test_cli_vits8_with_dino_weights_and_cache(tmp_path, reference_dir):
    # the paper's architecture with the official-layout DINO fixture, frozen and cached (about a minute)
    cache = tmp_path / "cache"
    argv = ["--synthetic", "2", "--arch", "vits8", "--dino-weights", str(reference_dir / "dino_vits8_random_fp16.pth"),
            "--batch-size", "1", "--val-fraction", "0", "--no-progress", "--max-steps", "1",
            "--cache-features", str(cache), "--out", str(tmp_path / "run")]
    assert train_main(argv) == 0
    assert len(list(cache.glob("*.coarse.npy"))) == 4
    assert read_package_checkpoint(tmp_path / "run" / "last.pth")["extra"]["encoder_sha256"]


def test_cli_trainable_encoder_blocks_and_cosine(tmp_path):
    argv = ["--synthetic", "2", "--random-encoder", "--arch", "tiny", "--batch-size", "2", "--val-fraction", "0",
            "--no-progress", "--max-steps", "2", "--trainable-encoder-blocks", "1", "--lr-schedule", "cosine",
            "--warmup-steps", "1", "--out", str(tmp_path / "a")]
    assert train_main(argv) == 0
    ckpt = read_package_checkpoint(tmp_path / "a" / LAST)
    assert ckpt["config"]["trainable_encoder_blocks"] == 1
    assert any(k.startswith("encoder.blocks.3.") for k in ckpt["model"])
    lrs = [r["lr"] for r in map(json.loads, (tmp_path / "a" / "train_log.jsonl").read_text().splitlines())
           if r["kind"] == "train"]
    assert lrs == [TrainConfig(lr_schedule="cosine", warmup_steps=1).lr_at(s, 2) for s in range(2)]
    # the checkpoint's architecture wins; a contradicting count is a usage error
    bad = argv[:-1] + [str(tmp_path / "b"), "--checkpoint", str(tmp_path / "a" / LAST)]
    bad[bad.index("--trainable-encoder-blocks") + 1] = "2"
    assert train_main([a for a in bad if a not in ("--arch", "tiny")]) == EXIT_CODES["usage"]
    with pytest.raises(UsageError, match="trainable_encoder_blocks"):
        DTDConfig.tiny(trainable_encoder_blocks=3)  # depth 4 - split 2 = 2 at most
