"""export/attention_forms.py: the rewritten attention computes the fused one's function and keeps its scope."""

from __future__ import annotations

import ast

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from dtd_runtime.errors import ModelError, UsageError
from export.attention_forms import rewrite
from dtd_testing.onnx_tiny import export_tiny_model


@pytest.fixture(scope="module")
def tiny_fused(tmp_path_factory):
    return export_tiny_model(tmp_path_factory.mktemp("forms"))


@pytest.mark.parametrize("form", ["matmul", "attention23"])
def test_rewritten_export_keeps_disparity_and_scope(tiny_fused, form):
    base = onnx.load(tiny_fused)
    new = rewrite(base, form)
    onnx.checker.check_model(new)
    assert not [n for n in new.graph.node if n.op_type == "MultiHeadAttention"]
    assert base.graph.node[0] is not new.graph.node[0] and any(n.op_type == "MultiHeadAttention" for n in base.graph.node)
    scoped = [n for n in new.graph.node if n.name.endswith(("_scores", "_attention"))]
    assert len(scoped) == 4
    assert all(any("net.encoder" in p.value for p in n.metadata_props) for n in scoped)
    rng = np.random.default_rng(0)
    feeds = {k: rng.random((1, 3, 64, 96), dtype=np.float32) for k in ("left", "right")}
    run = lambda m: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(  # noqa: E731
        ["disparity"], feeds)[0]
    assert np.abs(run(base) - run(new)).max() <= 1e-3


@pytest.mark.parametrize("old_file", [False, True])
def test_rewritten_nodes_take_the_attention_scope_or_the_nearest_one_up(tiny_fused, old_file):
    """A dtd-export file's attention carries its block's attention scope; in a file exported before it
    did (Split and MultiHeadAttention stripped of metadata here) the new nodes take the qkv Linear's."""
    base = onnx.load(tiny_fused)
    if old_file:
        for node in base.graph.node:
            if node.op_type in ("Split", "MultiHeadAttention") and node.name.endswith(("_qkv_split", "_mha")):
                del node.metadata_props[:]
    new = rewrite(base, "matmul")
    scores = [n for n in new.graph.node if n.name.endswith("_scores")]
    leaves = {ast.literal_eval(next(p.value for p in n.metadata_props if p.key == "pkg.torch.onnx.name_scopes"))[-2]
              for n in scores}
    assert leaves == {f"net.encoder.blocks.{i}.attn{'.qkv' if old_file else ''}" for i in range(4)}


def test_rewrite_refuses_what_it_cannot_rewrite(tiny_fused):
    with pytest.raises(UsageError, match="attention form 'sdpa'"):
        rewrite(onnx.load(tiny_fused), "sdpa")
    plain = rewrite(onnx.load(tiny_fused), "matmul")
    with pytest.raises(ModelError, match="no com.microsoft MultiHeadAttention"):
        rewrite(plain, "attention23")
    masked = onnx.load(tiny_fused)
    next(n for n in masked.graph.node if n.op_type == "MultiHeadAttention").input.extend(["", "", "mask"])
    with pytest.raises(ModelError, match="expected q, k, v only"):
        rewrite(masked, "matmul")
