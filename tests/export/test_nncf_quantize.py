"""export/nncf_quantize.py: the fast mode's int8 file, made with the contract's recipe (tiny exports)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from dtd_runtime.model.contract import parse_contract
from dtd_runtime.errors import ModelError, UsageError
from dtd_runtime.fast import DEFAULT_CONTRACT, load_contract, quantization_matches
from export.nncf_quantize import RECIPE, calibration_feeds, quantize_nncf, recipe
from export.onnx_export import read_metadata
from dtd_testing.onnx_tiny import export_tiny_model

nncf = pytest.importorskip("nncf")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return export_tiny_model(tmp_path_factory.mktemp("nncf"))


@pytest.fixture(scope="module")
def tiny_nncf(tiny):
    return quantize_nncf(tiny, tiny.with_name("dtd_tiny.nncf_int8.onnx"), synthetic=1)


def test_the_file_carries_the_contracts_recipe(tiny_nncf):
    """What precision="fast" matches: the shipped contract's NNCF modes take this file's quantization."""
    meta = parse_contract(read_metadata(tiny_nncf.path))
    assert meta.precision == "int8"
    quantization = meta.quantization_deviation
    assert quantization["tool"] == recipe(version=nncf.__version__)
    if nncf.__version__ == "3.4.0":  # the version the contract measured (the nncf extra pins it)
        assert quantization["tool"] == RECIPE
    contract = load_contract(DEFAULT_CONTRACT)
    for name in ("openvino-nncf-int8", "openvino-nncf-int8-bf16"):
        want = contract.modes[name].quantization
        assert quantization_matches(quantization, {k: v for k, v in want.items() if k != "tool"})
        assert quantization_matches(quantization, want) == (nncf.__version__ == "3.4.0")


def test_the_matmul_form_quantizes_every_dense_layer_and_q_k(tiny_nncf):
    # the tiny ViT's 4 blocks: qkv, projection, 2 MLP each, and q.k^T (softmax @ v stays float)
    assert tiny_nncf.ops["matmul_quantized"] == 4 * 4 + 4 and tiny_nncf.ops["activation_products_quantized"] == 4
    assert tiny_nncf.info["calibration_pairs"] == 1 and tiny_nncf.size_bytes == tiny_nncf.path.stat().st_size


def test_the_file_runs_in_the_runtime(tiny_nncf):
    from dtd_runtime.backends.onnxruntime import OnnxBackend

    rng = np.random.default_rng(0)
    left, right = (rng.random((64, 96, 3), dtype=np.float32) for _ in range(2))
    disparity, valid, _ = OnnxBackend(tiny_nncf.path).run(left, right)
    assert disparity.shape == (64, 96) and np.isfinite(disparity).all()


@pytest.mark.parametrize("kwargs, match", [
    ({"scope": "head"}, "scope='head', expected one of 'encoder', 'encoder\\+transformer', 'all'"),
    ({"attention": "sdpa"}, "attention='sdpa', expected 'matmul' or 'mha'"),
    ({"preset": "fast"}, "preset='fast', expected one of 'performance', 'mixed'"),
    ({"synthetic": 0}, "no calibration pairs"),
    ({"synthetic": -1}, "synthetic=-1"),
])
def test_bad_arguments_are_usage_errors(tiny, tmp_path, kwargs, match):
    with pytest.raises(UsageError, match=match):
        quantize_nncf(tiny, tmp_path / "q.onnx", **kwargs)
    assert not (tmp_path / "q.onnx").exists()


def test_an_int8_file_is_not_quantized_again(tiny_nncf, tmp_path):
    with pytest.raises(UsageError, match="already int8; quantize the fp32 export"):
        quantize_nncf(tiny_nncf.path, tmp_path / "again.onnx", synthetic=1)


def test_an_unfused_export_is_refused_in_the_matmul_form(tmp_path):
    fp32 = export_tiny_model(tmp_path, fuse_attention=False)
    with pytest.raises(ModelError, match="no com.microsoft MultiHeadAttention"):
        quantize_nncf(fp32, tmp_path / "q.onnx", synthetic=1)


def test_missing_nncf_names_the_extra(tiny, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "nncf", None)
    with pytest.raises(UsageError, match=r'pip install "dtd-runtime\[export,nncf\]"'):
        quantize_nncf(tiny, tmp_path / "q.onnx", synthetic=1)


def test_calibration_takes_the_folders_pairs_then_synthetic_ones(tmp_path):
    import cv2

    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        for side in ("left", "right"):
            cv2.imwrite(str(tmp_path / name / f"{side}.png"), np.full((40, 60, 3), 128, np.uint8))
    feeds = calibration_feeds(tmp_path, 2, 64, 96)
    assert len(feeds) == 4 and all(f["left"].shape == f["right"].shape == (1, 3, 64, 96) for f in feeds)
    np.testing.assert_allclose(feeds[0]["left"], 128 / 255, atol=1e-6)  # the folder's first, resized
    assert not np.allclose(feeds[2]["left"], feeds[3]["left"])  # seeds 5000 and 5001


def test_a_missing_output_folder_fails_before_calibrating(tiny, tmp_path, monkeypatch):
    from dtd_runtime.errors import OutputError
    from export import nncf_quantize

    monkeypatch.setattr(nncf_quantize, "calibration_feeds", lambda *a, **k: pytest.fail("calibrated"))
    with pytest.raises(OutputError, match="does not exist"):
        quantize_nncf(tiny, tmp_path / "nope" / "q.onnx")
