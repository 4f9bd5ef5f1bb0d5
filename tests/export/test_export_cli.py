"""dtd-export: each weight file read once, what the metadata says of the weights, a quiet stderr,
and ``--check`` through the runtime's onnx backend (tiny models)."""

from __future__ import annotations

import os

import pytest
import torch

from dtd_runtime import backends
from dtd_runtime.model.contract import parse_contract
from dtd_runtime.errors import ModelError
import export
from export import checkpoints, onnx_export
from export.checkpoints import save_checkpoint, sha256_file
from export.cli import main as cli_main
from export.config import DTDConfig
from export.onnx_export import export_onnx, read_metadata
from dtd_testing.onnx_tiny import save_tiny_checkpoint, tiny_model


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """DINO-layout encoder file, package checkpoints at step 0 and step 5, and an authors-layout head."""
    folder = tmp_path_factory.mktemp("files")
    dino, untrained = save_tiny_checkpoint(folder)
    model = tiny_model()
    save_checkpoint(folder / "stepped.pt", model, model.config, step=5)
    torch.save({"model." + k: v for k, v in model.head_state_dict().items()}, folder / "authors.pth")
    return {"dino": dino, "untrained": untrained, "stepped": folder / "stepped.pt", "authors": folder / "authors.pth"}


@pytest.mark.parametrize("random_init", [False, True])
def test_each_file_is_read_and_hashed_once(files, tmp_path, monkeypatch, capsys, random_init):
    """Everything dtd-export does before tracing (config, weights, sources) reads each file once."""
    loads, hashes, built = [], [], []
    real_load, real_hash = torch.load, checkpoints.sha256_file
    monkeypatch.setattr(torch, "load", lambda f, *a, **k: loads.append(os.path.basename(f)) or real_load(f, *a, **k))
    monkeypatch.setattr(checkpoints, "sha256_file", lambda p: hashes.append(os.path.basename(p)) or real_hash(p))

    def stop(loaded, **kwargs):  # stands in for the trace: record what it was given, then stop
        built.append(loaded)
        raise ModelError("stopped before tracing")

    monkeypatch.setattr(onnx_export, "build_onnx", stop)
    argv = ["--dino-weights", str(files["dino"]), "--checkpoint", str(files["stepped"]), "-o", str(tmp_path / "m.onnx")]
    assert cli_main(argv + (["--random-init"] if random_init else [])) == 5
    assert "stopped before tracing" in capsys.readouterr().err
    assert sorted(loads) == sorted(hashes) == ["stepped.pt", "tiny_dino.pth"]
    assert built[0].sources == {"stepped.pt": sha256_file(files["stepped"]), "tiny_dino.pth": sha256_file(files["dino"])}


def _check_sources(out, files, case, weights, head) -> None:
    ckpt = files["untrained" if case == "random" else case]
    c = parse_contract(read_metadata(out))
    assert c.weights == weights
    assert c.source_sha256 == {files["dino"].name: sha256_file(files["dino"]), ckpt.name: sha256_file(ckpt)}
    assert c.sources["encoder"] == "dino_weights" and c.sources["head"] == head
    assert c.sources["dino_weights"] == {"file": files["dino"].name, "sha256": sha256_file(files["dino"])}
    assert c.sources["checkpoint"] == {"file": ckpt.name, "sha256": sha256_file(ckpt), "layout": "package",
                                       "weights": "unknown" if case != "stepped" else "trained",
                                       "use": "architecture" if case == "random" else "weights"}


@pytest.mark.parametrize("case,weights", [
    ("untrained", "unknown"),  # package checkpoint saved at step 0
    ("stepped", "trained"),  # package checkpoint after 5 trainer steps
])
def test_metadata_says_what_is_known_of_the_weights(files, tmp_path, case, weights):
    """The head's weights from a package checkpoint (--random-init: the test of --check below)."""
    out = tmp_path / "m.onnx"
    assert cli_main(["--dino-weights", str(files["dino"]), "--checkpoint", str(files[case]), "-o", str(out)]) == 0
    _check_sources(out, files, case, weights, "checkpoint")


def test_authors_layout_is_not_called_trained(files, tmp_path):
    """The authors' flat layout (the reference fixture's) cannot say whether its head is trained."""
    loaded = export.load_model(files["dino"], files["authors"], config=DTDConfig.tiny())
    export_onnx(loaded, tmp_path / "a.onnx")
    c = parse_contract(read_metadata(tmp_path / "a.onnx"))
    assert c.weights == "unknown" and (c.sources["encoder"], c.sources["head"]) == ("dino_weights", "checkpoint")
    assert c.sources["checkpoint"] == {"file": "authors.pth", "sha256": sha256_file(files["authors"]),
                                       "layout": "authors", "weights": "unknown", "use": "weights"}


def test_check_runs_the_runtime_backend_quietly(files, tmp_path, monkeypatch, capfd):
    """--check loads the file in the runtime's onnx backend and compares through it; stderr has no
    onnxruntime graph warnings and names only the final files, never the temporary one."""
    made, runs = [], []
    real_new = backends.new_backend

    def spy(name, path, **kwargs):
        backend = real_new(name, path, **kwargs)
        made.append((name, type(backend).__name__))
        real_run = backend.run_graph
        backend.run_graph = lambda feeds: runs.append(sorted(feeds)) or real_run(feeds)
        return backend

    monkeypatch.setattr(backends, "new_backend", spy)
    out = tmp_path / "r.onnx"
    argv = ["--dino-weights", str(files["dino"]), "--checkpoint", str(files["untrained"]), "--random-init", "--check",
            "--quantize", "int8", "-o", str(out)]
    assert cli_main(argv) == 0
    captured = capfd.readouterr()
    assert made == [("onnx", "OnnxBackend")] and runs == [["left", "right"]]
    err = captured.err
    assert "Removing initializer" not in err and ".tmp" not in err, err
    assert f"dtd-export: exported {out} " in err
    assert captured.out.split() == [str(out), str(tmp_path / "r.int8.onnx")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.int8.onnx", "r.onnx"]
    # --random-init: the checkpoint gave the architecture only, the head is random
    _check_sources(out, files, "random", "random", "random")
    assert parse_contract(read_metadata(tmp_path / "r.int8.onnx")).sources == parse_contract(read_metadata(out)).sources


def test_check_failure_writes_nothing(files, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(onnx_export.ParityReport, "ok", lambda self, *a, **k: False)
    argv = ["--dino-weights", str(files["dino"]), "--checkpoint", str(files["untrained"]), "--check",
            "-o", str(tmp_path / "m.onnx")]
    assert cli_main(argv) == 5
    assert "--check failed" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_quantize_nncf_writes_the_file_fast_takes(files, tmp_path, capsys):
    """--quantize nncf-int8 (with int8 too): three files; precision="fast" on a native-bf16 CPU picks the
    NNCF file beside the model with bf16 for its other ops, as the shipped contract measured."""
    pytest.importorskip("nncf")
    from dtd_runtime.fast import resolve_fast
    from tests.runtime.fast_fixtures import ZEN4

    out = tmp_path / "r.onnx"
    argv = ["--dino-weights", str(files["dino"]), "--checkpoint", str(files["untrained"]), "--random-init",
            "--quantize", "nncf-int8", "--quantize", "int8", "-o", str(out)]
    assert cli_main(argv) == 0
    captured = capsys.readouterr()
    assert captured.out.split() == [str(out), str(tmp_path / "r.nncf_int8.onnx"), str(tmp_path / "r.int8.onnx")]
    # stderr: our lines name the final files, not the temporary one; NNCF's per-node INFO lines are dropped
    assert ".tmp" not in captured.err and "INFO:nncf" not in captured.err and "Not adding" not in captured.err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.int8.onnx", "r.nncf_int8.onnx", "r.onnx"]
    nncf_meta = parse_contract(read_metadata(tmp_path / "r.nncf_int8.onnx"))
    assert nncf_meta.precision == "int8" and nncf_meta.source_sha256 == parse_contract(read_metadata(out)).source_sha256
    choice = resolve_fast(out, capabilities=ZEN4)
    # the version the contract measured (the nncf extra pins it); another one makes another recipe
    measured = nncf_meta.quantization_deviation["tool"].startswith("nncf 3.4.0 ")
    assert ((choice.mode, os.path.basename(choice.model)) == ("openvino-nncf-int8-bf16", "r.nncf_int8.onnx")) == measured


@pytest.mark.parametrize("argv, match", [
    (["--quantize", "nncf-int8", "--eval-pairs", "."], "--eval-pairs measures the deviation of --quantize int8"),
    (["--calibration-images", "."], "only make sense with --quantize int8 or nncf-int8"),
    (["--int8-reduce-range"], "--int8-reduce-range only makes sense with --quantize int8"),
    (["--quantize", "nncf-int8", "--int8-scope", "mlp"], "--int8-scope only makes sense with --quantize int8"),
    (["--quantize", "int8", "--calibration-images", ".", "--int8-per-channel"],
     "--int8-per-channel is an option of dynamic int8"),
    (["--quantize", "int8", "--calibration-images", ".", "--int8-weight-type", "u8"],
     "--int8-weight-type is an option of dynamic int8"),
])
def test_quantize_flag_combinations_are_usage_errors(files, tmp_path, capsys, argv, match):
    base = ["--dino-weights", str(files["dino"]), "--checkpoint", str(files["untrained"]), "--random-init"]
    assert cli_main(base + argv + ["-o", str(tmp_path / "m.onnx")]) == 2
    assert match in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_int8_flags_choose_the_scope_and_the_dynamic_options(files, tmp_path, capsys):
    """--int8-scope / --int8-reduce-range / --int8-per-channel / --int8-weight-type: the int8 file beside the
    fp32 one is quantized so and says so in its metadata; the fp32 file is the same as without them."""
    from dtd_runtime.model.contract import quantization_matches
    from export.onnx_export import read_metadata

    out = tmp_path / "r.onnx"
    argv = ["--dino-weights", str(files["dino"]), "--checkpoint", str(files["untrained"]), "--random-init",
            "--quantize", "int8", "--int8-scope", "mlp", "--int8-reduce-range", "--int8-per-channel",
            "--int8-weight-type", "u8", "-o", str(out)]
    assert cli_main(argv) == 0
    assert capsys.readouterr().out.split() == [str(out), str(tmp_path / "r.int8.onnx")]
    q = parse_contract(read_metadata(tmp_path / "r.int8.onnx")).quantization_deviation
    assert {k: q[k] for k in ("scope", "reduce_range", "per_channel", "weight_type")} == {
        "scope": "mlp", "reduce_range": "true", "per_channel": "true", "weight_type": "u8"}
    assert q["mode"].startswith("dynamic: mlp weight MatMuls u8u8 (weights uint8, 7-bit per channel")
    assert not quantization_matches(q, {"mode": "dynamic", "scope": "mlp"})
    assert parse_contract(read_metadata(out)).precision == "fp32"


def test_a_failing_nncf_step_leaves_no_file(files, tmp_path, monkeypatch, capsys):
    pytest.importorskip("nncf")
    from export import nncf_quantize

    def broken(*args, **kwargs):
        raise ModelError("NNCF quantization failed: simulated")

    monkeypatch.setattr(nncf_quantize, "quantize_nncf", broken)
    argv = ["--dino-weights", str(files["dino"]), "--checkpoint", str(files["untrained"]), "--random-init",
            "--quantize", "int8", "--quantize", "nncf-int8", "-o", str(tmp_path / "m.onnx")]
    assert cli_main(argv) == 5
    assert "simulated" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
