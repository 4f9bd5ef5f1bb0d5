"""Exact graph rewrites: fused encoder attention gives the same outputs."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from export.optimize import MS_DOMAIN, fuse_encoder_attention
from onnx_tiny import export_tiny_model


@pytest.fixture(scope="module")
def tiny_path(tmp_path_factory):
    return export_tiny_model(tmp_path_factory.mktemp("opt"), fuse_attention=False)


def _run(model: onnx.ModelProto, feeds):
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(["disparity", "mask"], feeds)


def test_fused_attention_matches(tiny_path):
    plain = onnx.load(tiny_path)
    fused, count = fuse_encoder_attention(onnx.load(tiny_path))
    assert count == 4  # DTDConfig.tiny() has 4 ViT blocks
    ops = [n.op_type for n in fused.graph.node]
    assert ops.count("MultiHeadAttention") == 4 and ops.count("Softmax") < [n.op_type for n in plain.graph.node].count("Softmax")
    assert any(o.domain == MS_DOMAIN for o in fused.opset_import)
    onnx.checker.check_model(fused)
    rng = np.random.default_rng(0)
    feeds = {k: rng.random((1, 3, 64, 96), dtype=np.float32) for k in ("left", "right")}
    (d0, m0), (d1, m1) = _run(plain, feeds), _run(fused, feeds)
    assert np.abs(d0 - d1).max() <= 1e-3
    assert (m0 != m1).mean() <= 1e-3


def test_export_fuses_by_default(tmp_path):
    fused = onnx.load(export_tiny_model(tmp_path))
    assert [n.op_type for n in fused.graph.node].count("MultiHeadAttention") == 4


def test_no_match_leaves_graph_alone(tiny_path):
    fused, _ = fuse_encoder_attention(onnx.load(tiny_path))
    again, count = fuse_encoder_attention(fused)
    assert count == 0 and len(again.graph.node) == len(fused.graph.node)
