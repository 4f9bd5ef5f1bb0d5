"""Checkpoint loading: official layouts, ours, and every documented failure."""

from __future__ import annotations

import os

import pytest
import torch

import export
from dtd_runtime.errors import ModelError, UsageError
from export import checkpoints
from export.checkpoints import PACKAGE_FORMAT, Checkpoint, read_package_checkpoint, save_checkpoint
from export.config import DTDConfig
from export.model import DTDNet


class _Payload:
    """Unpickling this would run os.system: weights_only must refuse it."""

    def __reduce__(self):
        return (os.system, ("echo pwned > /tmp/dtd_pwned",))


@pytest.fixture()
def tiny_files(tmp_path):
    """A tiny model's encoder file (DINO layout) and head file (authors' layout)."""
    torch.manual_seed(0)
    model = DTDNet(DTDConfig.tiny())
    enc = {k: v.half() for k, v in model.encoder.state_dict().items()}
    head = {"model." + k: v for k, v in model.head_state_dict().items()}
    torch.save(enc, tmp_path / "dino.pth")
    torch.save(head, tmp_path / "dtd.pth")
    return model, enc, head, tmp_path


def test_round_trip_authors_layout(tiny_files):
    model, _, _, d = tiny_files
    loaded = export.load_model(d / "dino.pth", d / "dtd.pth", config=DTDConfig.tiny()).model
    for k, v in model.head_state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0)
    for k, v in model.encoder.state_dict().items():  # fp16 file cast into fp32 parameters
        torch.testing.assert_close(loaded.encoder.state_dict()[k], v.half().float(), rtol=0, atol=0)


def test_package_checkpoint_carries_config(tiny_files):
    model, _, _, d = tiny_files
    cfg = DTDConfig.tiny(normalization="imagenet")
    m = DTDNet(cfg)
    m.load_state_dict(model.state_dict())
    save_checkpoint(d / "ours.pth", m, cfg, step=7)
    info = read_package_checkpoint(d / "ours.pth")
    assert info["format"] == PACKAGE_FORMAT and info["step"] == 7
    loaded = export.load_model(d / "dino.pth", d / "ours.pth")
    assert loaded.config == cfg and loaded.weights == "trained"  # step 7: the trainer took optimizer steps
    assert set(loaded.sources) == {"dino.pth", "ours.pth"}
    with pytest.raises(UsageError, match="differs"):
        export.load_model(d / "dino.pth", d / "ours.pth", config=DTDConfig.tiny())


def _mutate(state, how):
    state = dict(state)
    key = sorted(state)[3]
    if how == "renamed":
        state[key + "_renamed"] = state.pop(key)
    elif how == "shape":
        state[key] = torch.zeros(tuple(s + 1 for s in state[key].shape))
    elif how == "missing":
        del state[key]
    elif how == "extra":
        state["model.unexpected.weight" if key.startswith("model.") else "unexpected"] = torch.zeros(1)
    return state


@pytest.mark.parametrize("which", ["encoder", "head"])
@pytest.mark.parametrize("how,message", [("renamed", "missing keys"), ("shape", "shape mismatch"),
                                         ("missing", "missing keys"), ("extra", "unexpected keys")])
def test_mismatched_files_fail_clearly(tiny_files, which, how, message):
    _, enc, head, d = tiny_files
    bad = d / "bad.pth"
    torch.save(_mutate(enc if which == "encoder" else head, how), bad)
    args = (bad, d / "dtd.pth") if which == "encoder" else (d / "dino.pth", bad)
    with pytest.raises(ModelError, match=message) as info:
        export.load_model(*args, config=DTDConfig.tiny())
    assert "bad.pth" in str(info.value)


@pytest.mark.parametrize("payload,message", [
    ([1, 2, 3], "not a .* state dict"),
    ({"a": 1}, "not a .* state dict"),
    (torch.zeros(3), "not a .* state dict"),
    (_Payload(), "refused"),
])
def test_not_a_state_dict(tmp_path, tiny_files, payload, message):
    _, _, _, d = tiny_files
    path = tmp_path / "odd.pth"
    torch.save(payload, path)
    with pytest.raises(ModelError, match=message):
        export.load_model(path, d / "dtd.pth", config=DTDConfig.tiny())
    with pytest.raises(ModelError, match=message):
        export.load_model(d / "dino.pth", path, config=DTDConfig.tiny())
    assert not os.path.exists("/tmp/dtd_pwned")


def test_head_without_authors_prefix(tiny_files):
    model, _, _, d = tiny_files
    torch.save(model.head_state_dict(), d / "noprefix.pth")  # strict=False in the authors' code loads nothing
    with pytest.raises(ModelError, match="prefix"):
        export.load_model(d / "dino.pth", d / "noprefix.pth", config=DTDConfig.tiny())


@pytest.mark.parametrize("content", [b"", b"not a torch file", b"PK\x03\x04truncated"])
def test_corrupt_and_missing_files(tmp_path, tiny_files, content):
    _, _, _, d = tiny_files
    path = tmp_path / "corrupt.pth"
    path.write_bytes(content)
    with pytest.raises(ModelError, match="corrupt"):
        export.load_model(path, config=DTDConfig.tiny())
    with pytest.raises(ModelError, match="does not exist"):
        export.load_model(tmp_path / "nope.pth", config=DTDConfig.tiny())


def test_truncated_checkpoint(tiny_files):
    _, _, _, d = tiny_files
    data = (d / "dtd.pth").read_bytes()
    (d / "trunc.pth").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError, match="corrupt"):
        export.load_model(d / "dino.pth", d / "trunc.pth", config=DTDConfig.tiny())


def test_encoder_required_unless_random():
    with pytest.raises(UsageError, match="dino_weights"):
        export.load_model(config=DTDConfig.tiny())
    loaded = export.load_model(config=DTDConfig.tiny(), random_encoder=True)
    assert isinstance(loaded, export.LoadedModel) and isinstance(loaded.model, DTDNet)
    assert not loaded.model.training and loaded.weights == "random" and loaded.sources == {}
    assert loaded.provenance == {"encoder": "random", "head": "random"}


def test_reference_files_load_strictly(reference_dir):
    loaded = export.load_model(reference_dir / "dino_vits8_random_fp16.pth", reference_dir / "dtd_head_random.pth")
    assert loaded.weights == "unknown" and len(loaded.sources) == 2  # the authors' layout cannot say "trained"
    assert all(len(v) == 64 for v in loaded.sources.values())


def test_package_checkpoint_with_its_own_encoder(tiny_files):
    """Runs that train (or draw) the encoder save it; load_model then uses it, not a DINO file."""
    model, _, _, d = tiny_files
    cfg = DTDConfig.tiny()
    save_checkpoint(d / "own.pth", model, cfg, extra={"encoder_state": model.encoder.state_dict()})
    loaded = export.load_model(checkpoint=d / "own.pth").model
    for k, v in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0)
    with pytest.raises(UsageError, match="carries its own encoder"):
        export.load_model(d / "dino.pth", d / "own.pth")


def test_package_checkpoint_names_its_dino_file(tiny_files):
    model, _, _, d = tiny_files
    save_checkpoint(d / "sha.pth", model, DTDConfig.tiny(), extra={"encoder_sha256": "0" * 64})
    with pytest.raises(ModelError, match="sha256"):
        export.load_model(d / "dino.pth", d / "sha.pth")
    with pytest.raises(UsageError, match="pass that file"):
        export.load_model(checkpoint=d / "sha.pth")


@pytest.mark.parametrize("layout,step,extra,weights", [
    ("authors", 0, None, "unknown"),  # a flat state dict cannot tell trained weights from random ones
    ("package", 0, None, "unknown"),  # saved, never stepped
    ("package", 3, None, "trained"),  # the trainer took 3 optimizer steps
    ("package", 3, {"weights": "random"}, "random"),  # the writer's own claim wins
    ("package", 0, {"weights": "trained"}, "trained"),
    ("package", 1040, {"weights": "standin"}, "standin"),  # benchmarks/standin/train_standin.py's measuring instrument
    ("package", 3, {"weights": "unknown"}, "trained"),  # "unknown" is no claim: the steps still count
    ("package", 0, {"weights": "bogus"}, "unknown"),  # an unknown claim is not believed
])
def test_checkpoint_says_what_it_knows(tiny_files, layout, step, extra, weights):
    model, _, _, d = tiny_files
    path = d / "dtd.pth"
    if layout == "package":
        path = d / "ours.pth"
        save_checkpoint(path, model, model.config, step=step, extra=extra)
    ckpt = Checkpoint.read(path)
    assert (ckpt.layout, ckpt.weights, ckpt.step) == (layout, weights, step)
    assert ckpt.sha256 == checkpoints.sha256_file(path) and ckpt.path == path
    assert (ckpt.config is None) == (layout == "authors")
    assert set(ckpt.head_state) == set(model.head_state_dict())
    assert ckpt.describe() == {"file": path.name, "sha256": ckpt.sha256, "layout": layout, "weights": weights}
    loaded = export.load_model(d / "dino.pth", ckpt, config=None if ckpt.config else DTDConfig.tiny())
    assert loaded.weights == weights
    assert loaded.provenance["checkpoint"] == {**ckpt.describe(), "use": "weights"}
    assert loaded.provenance["dino_weights"] == {"file": "dino.pth", "sha256": checkpoints.sha256_file(d / "dino.pth")}


def test_load_model_reads_and_hashes_each_file_once(tiny_files, monkeypatch):
    """A path or a Checkpoint: each file is loaded and hashed exactly once by load_model."""
    model, _, _, d = tiny_files
    save_checkpoint(d / "ours.pth", model, model.config, step=1)
    loads, hashes = [], []
    real_load, real_hash = torch.load, checkpoints.sha256_file
    monkeypatch.setattr(torch, "load", lambda f, *a, **k: loads.append(os.path.basename(f)) or real_load(f, *a, **k))
    monkeypatch.setattr(checkpoints, "sha256_file", lambda p: hashes.append(os.path.basename(p)) or real_hash(p))
    export.load_model(d / "dino.pth", d / "ours.pth")
    assert sorted(loads) == sorted(hashes) == ["dino.pth", "ours.pth"]
    ckpt = Checkpoint.read(d / "ours.pth")
    loads.clear(), hashes.clear()
    export.load_model(d / "dino.pth", ckpt)
    assert loads == hashes == ["dino.pth"]


def test_loaded_model_refuses_unknown_weights_label():
    model = DTDNet(DTDConfig.tiny())
    with pytest.raises(UsageError, match="expected one of"):
        export.LoadedModel(model=model, config=model.config, weights="pretrained")


@pytest.mark.parametrize("layout", ["authors", "package"])
@pytest.mark.parametrize("as_object", [False, True])
def test_trainer_initialises_from_a_checkpoint_read_once(tiny_files, monkeypatch, layout, as_object):
    """export.train.build_model takes the head (and a package checkpoint's config) from one read."""
    from export.train import TrainConfig, build_model

    model, _, _, d = tiny_files
    path = d / "dtd.pth"
    if layout == "package":
        path = d / "ours.pth"
        save_checkpoint(path, model, model.config.replace(disparity_units="pixels"), step=2)
    init = Checkpoint.read(path) if as_object else path
    loads = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda f, *a, **k: loads.append(os.path.basename(f)) or real_load(f, *a, **k))
    net, digest = build_model(DTDConfig.tiny() if layout == "authors" else None, TrainConfig(units="pixels"),
                              dino_weights=d / "dino.pth", init_checkpoint=init)
    assert sorted(loads) == (["dino.pth"] if as_object else sorted(["dino.pth", path.name]))
    assert digest == checkpoints.sha256_file(d / "dino.pth") and net.config.disparity_units == "pixels"
    for k, v in model.head_state_dict().items():
        torch.testing.assert_close(net.state_dict()[k], v, rtol=0, atol=0)
