"""The stand-in model's ingredients: the night rendering, the held-back case folders, the
unlabelled real pairs and the feature cache's keys (the checkpoint itself: test_standin_model.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dtd_runtime.evaluation.datasets import discover, load_gt_maps
from dtd_runtime.errors import UsageError
from export.config import DTDConfig
from export.data import CaseFolders, load_rgb, to_tensor
from export.feature_cache import CachedFeatures, FeatureCache
from export.model import DTDNet
from export.synthetic import SyntheticStereo, render_night, render_pair, write_cases

EVAL_SEED = 1001  # benchmarks/standin/train_standin.py: the held-back set


# ------------------------------------------------------------------------------------------
# night rendering


@pytest.mark.parametrize("seed", [[3, 0], [3, 1], [7, 5]])
def test_night_is_dark_noisy_and_keeps_the_geometry(seed):
    day = render_pair(96, 160, seed=seed, max_disp=12.0)
    night = render_night(day, seed=seed)
    # low exposure: well under half the day brightness (the recorded RobotCar night pairs: ~0.10)
    assert day.left.mean() > 0.3 and max(night.left.mean(), night.right.mean()) < min(0.2, day.left.mean() / 2.5)
    # the geometry is the day pair's
    for name in ("disp", "valid", "labels", "labels_right"):
        assert np.array_equal(getattr(night, name), getattr(day, name))
    # 8-bit quantised, with sensor noise that differs between the views
    np.testing.assert_allclose(night.left * 255, np.round(night.left * 255), atol=1e-3)
    assert not np.array_equal(night.left, night.right)
    # deterministic by seed, another seed another rendering
    assert np.array_equal(render_night(day, seed=seed).left, night.left)
    assert not np.array_equal(render_night(day, seed=seed + [9]).left, night.left)


def test_night_sky_is_dark_and_textureless():
    import cv2

    day = render_pair(96, 160, seed=[3, 2], max_disp=12.0)
    night = render_night(day, seed=[3, 2])
    # pixels whose 5x5 neighbourhood is background in rows 0-9 (the horizon lies at 20-40 % of the
    # height), away from the glare of any light
    sky = np.zeros(day.labels.shape, np.uint8)
    sky[:10] = day.labels[:10] == 0
    sky &= night.left.max(0) < 0.3
    inner = cv2.erode(sky, np.ones((5, 5), np.uint8)).astype(bool)
    assert inner.sum() > 100
    night_mean, day_mean = night.left.mean(0), day.left.mean(0)  # [H, W] grey
    # dark, and without texture: a 5x5 mean leaves only the remains of white sensor noise
    assert night_mean[inner].mean() < 0.1
    smooth_night = cv2.blur(night_mean, (5, 5))[inner]
    smooth_day = cv2.blur(day_mean, (5, 5))[inner]
    assert smooth_night.std() < 0.005 < 0.03 < smooth_day.std()


def test_night_has_point_lights_with_glare():
    day = render_pair(96, 160, seed=[4, 0], max_disp=12.0)
    night = render_night(day, seed=[4, 0])
    bright = night.left.max(0) >= 0.99  # saturated light cores
    assert 1 <= bright.sum() < 0.05 * bright.size
    # glare: the ring around a core is far above the scene's typical level
    y, x = np.argwhere(bright)[0]
    ring = night.left.max(0)[max(y - 4, 0):y + 5, max(x - 4, 0):x + 5]
    assert np.median(ring) > 2 * np.median(night.left.max(0))


def test_mixed_lighting_alternates():
    data = SyntheticStereo(4, 32, 64, seed=5, max_disp=8.0, lighting="mixed")
    names = [data[i]["name"] for i in range(4)]
    assert [n.endswith("_night") for n in names] == [False, True, False, True]
    assert data[1]["left"].mean() < data[0]["left"].mean()  # the darkness itself: test above
    with pytest.raises(UsageError, match="lighting"):
        SyntheticStereo(2, lighting="dusk")


# ------------------------------------------------------------------------------------------
# held-back case folders and unlabelled real pairs


def test_write_cases_round_trips_through_dtd_eval_discovery(tmp_path):
    data = SyntheticStereo(2, 64, 96, seed=EVAL_SEED, max_disp=12.0, lighting="mixed", quantize=True)
    names = write_cases(tmp_path, data, focal_px=100.0, baseline_m=0.5)
    ds = discover(tmp_path)
    assert [c.name for c in ds.cases] == sorted(names) and not ds.skipped
    for i, case in enumerate(sorted(ds.cases, key=lambda c: names.index(c.name))):
        item = data[i]
        # the PNGs are the quantised items bit for bit
        assert torch.equal(to_tensor(load_rgb(case.left), None), item["left"])
        depth, disp = load_gt_maps(case)
        valid = item["valid"][0].numpy()
        np.testing.assert_array_equal(disp[valid], item["disp"][0].numpy()[valid])
        assert not (disp[~valid] > 0).any()  # occluded pixels carry no GT (inf in the PFM, 0 once read)
        np.testing.assert_allclose(depth[valid], 100.0 * 0.5 / disp[valid], rtol=1e-6)


def test_case_folders_keep_only_pairs_without_gt(tmp_path):
    data = SyntheticStereo(2, 32, 64, seed=1, max_disp=8.0, quantize=True)
    names = write_cases(tmp_path, data, focal_px=100.0, baseline_m=0.5)
    unlabelled = tmp_path / names[0]
    (unlabelled / "disp_gt.pfm").unlink()
    manifest = json.loads((unlabelled / "manifest.json").read_text())
    manifest["ground_truth"] = None
    (unlabelled / "manifest.json").write_text(json.dumps(manifest))
    kept = CaseFolders(tmp_path, size=(32, 64))
    assert [p[0] for p in kept.pairs] == [names[0]]
    assert len(CaseFolders(tmp_path, size=(32, 64), unlabelled_only=False)) == 2


def test_shared_unlabelled_pairs_have_no_gt(stereo_dir):
    index = {c["case"]: c for c in json.loads((stereo_dir / "index.json").read_text())["cases"]}
    kept = CaseFolders(stereo_dir, size=(192, 320))
    assert kept.pairs and all(not index[name]["gt"] for name, _, _ in kept.pairs)
    assert {name for name, _, _ in kept.pairs} == {k for k, c in index.items() if not c["gt"]}


# ------------------------------------------------------------------------------------------
# feature cache keys


def test_feature_cache_keys_and_dtype(tmp_path):
    cfg = DTDConfig.tiny(input_height=32, input_width=64)
    torch.manual_seed(0)
    model = DTDNet(cfg)
    cache = FeatureCache(tmp_path, model, "float32")
    data = SyntheticStereo(2, 32, 64, seed=2, max_disp=8.0, cache=True)
    a, b = data[0]["left"], data[1]["left"]
    assert cache.key(a) != cache.key(b) and cache.key(a) == cache.key(a.clone())
    assert cache.key(a) != cache.key(a + 1 / 255)  # any change of the input is another key
    assert cache.fill(data) == {"computed": 2, "cached": 0}
    assert cache.fill(data) == {"computed": 0, "cached": 2}
    item = CachedFeatures(data, cache)[0]
    coarse, fine = model.encode(data[0]["left"][None], data[0]["right"][None])
    assert torch.equal(item["feat_coarse"], coarse) and torch.equal(item["feat_fine"], fine)
    # a changed image misses: the item carries no features and its batch runs the encoder
    shifted = [{**data[0], "left": data[0]["left"].flip(-1)}]
    assert "feat_coarse" not in CachedFeatures(shifted, cache)[0]
    # another encoder: other keys
    torch.manual_seed(1)
    other = FeatureCache(tmp_path, DTDNet(cfg), "float32")
    assert other.key(a) != cache.key(a) and "feat_coarse" not in CachedFeatures(data, other)[0]
    with pytest.raises(UsageError, match="float32 features"):
        FeatureCache(tmp_path, model, "float16")


# ------------------------------------------------------------------------------------------
# trained encoder blocks (DTDConfig.trainable_encoder_blocks): checkpoint -> load_model -> ONNX


def test_trained_encoder_blocks_reach_the_loaded_and_exported_model(tmp_path):
    """A head trained with the encoder's last block: load_model (DINO file + checkpoint) applies
    the checkpoint's block over the file's, and the ONNX export computes with it."""
    pytest.importorskip("onnxruntime")
    import onnxruntime as ort

    from dtd_runtime.model.contract import KEY_SOURCES
    from export.loading import load_model
    from export.onnx_export import export_onnx
    from export.train import TrainConfig, train

    cfg = DTDConfig.tiny(input_height=32, input_width=64, disparity_units="pixels", trainable_encoder_blocks=1)
    torch.manual_seed(3)
    dino = tmp_path / "dino.pth"
    torch.save(DTDNet(cfg).encoder.state_dict(), dino)  # an official-layout encoder file
    data = SyntheticStereo(2, 32, 64, seed=5, max_disp=8.0, cache=True)
    res = train(cfg, TrainConfig(batch_size=2, lr=1e-2, max_steps=3, val_fraction=0.0, out_dir=str(tmp_path / "run"),
                                 progress=False), data, dino_weights=dino)
    loaded = load_model(dino, res.last_checkpoint)
    file_state = torch.load(dino, weights_only=True)
    enc = loaded.model.encoder.state_dict()
    assert all(torch.equal(enc[k], res.model.encoder.state_dict()[k]) for k in enc)  # the trained block, exactly
    assert not torch.equal(enc["blocks.3.attn.qkv.weight"], file_state["blocks.3.attn.qkv.weight"])  # it trained
    assert all(torch.equal(enc[k], file_state[k]) for k in enc if not k.startswith("blocks.3."))  # the rest: file's
    assert loaded.provenance["encoder_trained_blocks"] == {"blocks": [4], "from": "checkpoint"}

    left, right = data[0]["left"][None], data[0]["right"][None]
    res.model.eval()
    with torch.no_grad():
        want = res.model(left, right)["disparity"]
        reverted = load_model(dino, res.last_checkpoint).model
        reverted.encoder.load_state_dict(file_state)  # the trained head with the file's block 4
        plain = reverted(left, right)["disparity"]
    path = tmp_path / "m.onnx"
    export_onnx(loaded, path)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    got = sess.run(["disparity"], dict(zip(names, (left.numpy(), right.numpy()))))[0]
    np.testing.assert_allclose(got, want.numpy(), atol=1e-3)
    assert float(np.abs(got - plain.numpy()).max()) > 1e-2  # the trained block matters
    meta = sess.get_modelmeta().custom_metadata_map
    assert json.loads(meta[KEY_SOURCES])["encoder_trained_blocks"]["blocks"] == [4]
