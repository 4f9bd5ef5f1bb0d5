"""benchmarks/attention_forms.py: each attention form computes the fused attention's function."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from benchmarks.attention_forms import FORMS, block_flops, block_model, measure, render
from dtd_testing.onnx_tiny import export_tiny_model


def _attention(q, k, v, heads: int = 6):
    """Scaled dot-product attention by hand: q, k, v of shape (B, S, heads * d)."""
    b, s, hidden = q.shape
    d = hidden // heads
    split = lambda x: x.reshape(b, s, heads, d).transpose(0, 2, 1, 3)  # noqa: E731  [B, h, S, d]
    scores = split(q) @ split(k).transpose(0, 1, 3, 2) / np.sqrt(d)  # [B, h, S, S]
    p = np.exp(scores - scores.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return (p @ split(v)).transpose(0, 2, 1, 3).reshape(b, s, hidden)  # [B, S, h * d]


@pytest.mark.parametrize("form", FORMS)
def test_one_block_in_each_form_is_attention(form):
    rng = np.random.default_rng(3)
    qkv = {name: rng.standard_normal((2, 37, 384), dtype=np.float32) for name in "qkv"}
    model = block_model(37, form=form)
    onnx.checker.check_model(model)
    ops = [n.op_type for n in model.graph.node]
    assert ("MultiHeadAttention" in ops) == (form == "mha") and ("Attention" in ops) == (form == "attention23")
    assert (ops.count("MatMul") == 2) == (form == "matmul")
    out = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, qkv)[0]
    np.testing.assert_allclose(out, _attention(qkv["q"], qkv["k"], qkv["v"]), atol=2e-5)


def test_block_flops_by_hand():
    assert block_flops(3714) == 4 * 2 * 6 * 3714 ** 2 * 64  # two products, 2 FLOPs per multiply-add


@pytest.fixture(scope="module")
def tiny_fused(tmp_path_factory):
    return export_tiny_model(tmp_path_factory.mktemp("forms"))


def test_measure_times_every_form_and_renders(tiny_fused):
    result = measure(tiny_fused, runs=1, block_runs=1, forms=("mha", "matmul"))
    assert result["parity_px"]["mha"] == 0.0 and result["parity_px"]["matmul"] <= 1e-3
    assert set(result["whole"]) == {f"{f} / {r}" for f in ("mha", "matmul") for r in result["runtimes"]}
    assert all(len(t["samples"]) == 1 and t["p50"] > 0 for t in result["whole"].values())
    for block in result["blocks"].values():
        assert len(block["p50"]) == 2 * len(result["runtimes"])
    table = render(json.loads(json.dumps(result)))
    assert "MatMul-Softmax-MatMul" in table and "blocks 1-6 (3714 tokens" in table


def test_measure_times_an_int8_file_on_openvino_bf16(tiny_fused, monkeypatch):
    pytest.importorskip("openvino")
    import dtd_runtime.backends.openvino as ov_backend

    monkeypatch.setattr(ov_backend, "native_bf16", lambda core: True)  # the hint compiles to f32 without it
    result = measure(tiny_fused, runs=1, block_runs=1, forms=("mha",), nncf={"mha": tiny_fused})
    assert result["whole"]["mha / openvino int8 (NNCF) + bf16"]["p50"] > 0
    assert result["int8"]["mha"]["matmul_quantized"] == 0  # an fp32 file stands in for the int8 one
    assert "openvino int8 (NNCF) + bf16 (s)" in render(result)


def test_an_int8_file_without_native_bf16_is_refused(tiny_fused, monkeypatch):
    pytest.importorskip("openvino")
    import dtd_runtime.backends.openvino as ov_backend
    from dtd_runtime.errors import UsageError

    monkeypatch.setattr(ov_backend, "native_bf16", lambda core: False)
    with pytest.raises(UsageError, match="need OpenVINO with native bf16"):
        measure(tiny_fused, runs=1, block_runs=1, forms=("mha",), nncf={"mha": tiny_fused})
