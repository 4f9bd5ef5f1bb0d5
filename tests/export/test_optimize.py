"""Exact graph rewrites: fused encoder attention and fused GELU give the same outputs."""

from __future__ import annotations

import ast
import importlib.util

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from export.optimize import MS_DOMAIN, fuse_contrib_ops, fuse_encoder_attention, fuse_gelu, fuse_skip_layernorm
from dtd_testing.onnx_tiny import export_tiny_model
from export.optimize_lookup import rewrite_lookups


@pytest.fixture(scope="module")
def tiny_path(tmp_path_factory):
    return export_tiny_model(tmp_path_factory.mktemp("opt"), fuse_attention=False)


def _run(model: onnx.ModelProto, feeds):
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(["disparity", "mask"], feeds)


def _assert_same_outputs(plain: onnx.ModelProto, fused: onnx.ModelProto, seed: int) -> None:
    """The rewritten graph is valid and gives the plain graph's disparity (1e-3 px) and mask."""
    onnx.checker.check_model(fused)
    rng = np.random.default_rng(seed)
    feeds = {k: rng.random((1, 3, 64, 96), dtype=np.float32) for k in ("left", "right")}
    (d0, m0), (d1, m1) = _run(plain, feeds), _run(fused, feeds)
    assert np.abs(d0 - d1).max() <= 1e-3
    assert (m0 != m1).mean() <= 1e-3


def test_fused_attention_matches(tiny_path):
    plain = onnx.load(tiny_path)
    fused, count = fuse_encoder_attention(onnx.load(tiny_path))
    assert count == 4  # DTDConfig.tiny() has 4 ViT blocks
    ops = [n.op_type for n in fused.graph.node]
    assert ops.count("MultiHeadAttention") == 4 and ops.count("Softmax") < [n.op_type for n in plain.graph.node].count("Softmax")
    assert any(o.domain == MS_DOMAIN for o in fused.opset_import)
    _assert_same_outputs(plain, fused, seed=0)


def test_export_fuses_by_default(tmp_path):
    nodes = onnx.load(export_tiny_model(tmp_path)).graph.node
    ops = [n.op_type for n in nodes]
    assert ops.count("MultiHeadAttention") == 4 and ops.count("BiasGelu") + ops.count("Gelu") == 8 and "Erf" not in ops
    # the lookups too (export.optimize_lookup): the matching window's GridSample and the three unfolds
    assert ops.count("GridSample") == 1 and sum(n.name.endswith("_lookup") for n in nodes) == 1
    assert sum(n.name.endswith("_slices") for n in nodes) == 3


def _scopes(node: onnx.NodeProto) -> str:
    return next((p.value for p in node.metadata_props if p.key == "pkg.torch.onnx.name_scopes"), "")


def test_fused_nodes_keep_the_torch_name_scope(tmp_path):
    """Each block's Split and MultiHeadAttention carry its attention module's scope, each GELU its MLP's
    (the ViT's) or FFN's (the head's): what quantization scopes and the stage profile select by."""
    model = onnx.load(export_tiny_model(tmp_path))
    for op, count in (("Split", 4), ("MultiHeadAttention", 4)):
        nodes = [n for n in model.graph.node if n.op_type == op and n.name.endswith(("_qkv_split", "_mha"))]
        assert len(nodes) == count
        assert sorted(ast.literal_eval(_scopes(n))[-2] for n in nodes) == [f"net.encoder.blocks.{i}.attn" for i in range(4)]
    gelus = [n for n in model.graph.node if n.op_type in ("BiasGelu", "Gelu")]
    assert len(gelus) == 8 and all(_scopes(n) for n in gelus)
    assert sum("'net.encoder'" in _scopes(n) for n in gelus) == 4  # the ViT MLPs; the rest are the head's


def test_no_match_leaves_graph_alone(tiny_path):
    fused, _ = fuse_encoder_attention(onnx.load(tiny_path))
    again, count = fuse_encoder_attention(fused)
    assert count == 0 and len(again.graph.node) == len(fused.graph.node)


def test_fused_gelu_matches(tiny_path):
    plain = onnx.load(tiny_path)
    n_erf = [n.op_type for n in plain.graph.node].count("Erf")
    fused, count = fuse_gelu(onnx.load(tiny_path))
    assert count == n_erf == 8  # 4 ViT blocks + 2 head layers at 2 scales
    ops = [n.op_type for n in fused.graph.node]
    # the ViT MLPs have a bias Add in front (-> BiasGelu), the head's bias-free FFNs do not (-> Gelu)
    assert "Erf" not in ops and ops.count("BiasGelu") == 4 and ops.count("Gelu") == 4
    assert len(fused.graph.node) == len(plain.graph.node) - 4 * 5 - 4 * 4  # 6 nodes -> 1, 5 -> 1
    _assert_same_outputs(plain, fused, seed=1)
    again, count = fuse_gelu(fused)
    assert count == 0 and len(again.graph.node) == len(fused.graph.node)


def test_gelu_without_bias_add_becomes_gelu():
    from onnx import TensorProto, helper, numpy_helper

    consts = [numpy_helper.from_array(np.array(v, np.float32), name) for name, v in
              (("sqrt2", 2 ** 0.5), ("one", 1.0), ("half", 0.5))]
    nodes = [helper.make_node("Div", ["x", "sqrt2"], ["d"]), helper.make_node("Erf", ["d"], ["e"]),
             helper.make_node("Add", ["e", "one"], ["a"]), helper.make_node("Mul", ["half", "a"], ["h"]),
             helper.make_node("Mul", ["x", "h"], ["y"])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4, 5])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [4, 5])], consts)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    x = np.random.default_rng(2).normal(size=(4, 5)).astype(np.float32) * 3
    y0 = _run_one(model, x)
    fused, count = fuse_gelu(model)
    assert count == 1 and [n.op_type for n in fused.graph.node] == ["Gelu"]
    np.testing.assert_allclose(_run_one(fused, x), y0, rtol=1e-6, atol=1e-6)


def _run_one(model: onnx.ModelProto, x):
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(["y"], {"x": x})[0]


def _residual_norms(model: onnx.ModelProto) -> list[onnx.NodeProto]:
    """The LayerNormalizations that read an Add of two computed tensors (not of a constant)."""
    inits = {i.name for i in model.graph.initializer}
    producer = {o: n for n in model.graph.node for o in n.output}
    out = []
    for n in model.graph.node:
        add = producer.get(n.input[0]) if n.op_type == "LayerNormalization" else None
        if add is not None and add.op_type == "Add" and not set(add.input) & inits:
            out.append(n)
    return out


@pytest.mark.parametrize("after_contrib", [False, True])
def test_fused_skip_layernorm_matches(tiny_path, after_contrib):
    """Each residual Add feeding a norm, with the bias Add in front of it, becomes one
    SkipLayerNormalization; the sum the residual stream reads on is its 4th output."""
    plain = onnx.load(tiny_path)
    want = len(_residual_norms(plain))
    # 4 ViT blocks x 2 norms, less block 0's first (patch tokens + position, a constant) and the first
    # of the coarse branch (block 2: it reads a Concat of the tokens)
    assert want == 6
    base = fuse_contrib_ops(onnx.load(tiny_path))[0] if after_contrib else onnx.load(tiny_path)
    n_base = len(base.graph.node)
    fused, count = fuse_skip_layernorm(base)
    assert count == want
    nodes = [n for n in fused.graph.node if n.op_type == "SkipLayerNormalization"]
    assert len(nodes) == want and all(n.domain == MS_DOMAIN and len(n.input) == 5 for n in nodes)  # bias folded
    consumers = {i for n in fused.graph.node for i in n.input}
    for n in nodes:  # the sum is an output exactly where something reads it
        assert (len(n.output) == 4 and n.output[3] in consumers) or len(n.output) == 1
    assert sum(len(n.output) == 4 for n in nodes) >= want - 1  # all but the last norm feed a residual on
    assert len(fused.graph.node) == n_base - 2 * want  # Add + Add + LayerNorm -> 1
    assert all(_scopes(n) for n in nodes)
    _assert_same_outputs(plain, fused, seed=3)
    again, count = fuse_skip_layernorm(fused)
    assert count == 0 and len(again.graph.node) == len(fused.graph.node)


@pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="extra [openvino] not installed")
def test_openvino_reads_the_skip_layernorm_file(tiny_path, tmp_path):
    import openvino as ov

    plain = onnx.load(tiny_path)
    fused, count = fuse_skip_layernorm(fuse_contrib_ops(onnx.load(tiny_path))[0])
    assert count == 6
    onnx.save(fused, str(tmp_path / "skipln.onnx"))
    rng = np.random.default_rng(5)
    feeds = {k: rng.random((1, 3, 64, 96), dtype=np.float32) for k in ("left", "right")}
    want = _run(plain, feeds)[0]
    compiled = ov.Core().compile_model(str(tmp_path / "skipln.onnx"), "CPU")
    got = compiled(feeds)[compiled.output("disparity")]
    assert np.abs(got - want).max() <= 1e-3


def test_skip_layernorm_leaves_unknown_shapes_alone():
    from onnx import TensorProto, helper, numpy_helper

    consts = [numpy_helper.from_array(np.ones(4, np.float32), "gamma"), numpy_helper.from_array(np.zeros(4, np.float32), "beta")]
    nodes = [helper.make_node("Add", ["x", "y"], ["s"]),
             helper.make_node("LayerNormalization", ["s", "gamma", "beta"], ["z"], axis=-1)]
    dims = ["n", 3, 4]  # a symbolic batch: not a static shape
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info(k, TensorProto.FLOAT, dims) for k in "xy"],
                              [helper.make_tensor_value_info("z", TensorProto.FLOAT, dims)], consts,
                              value_info=[helper.make_tensor_value_info("s", TensorProto.FLOAT, dims)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    assert fuse_skip_layernorm(model)[1] == 0
    graph.input[0].type.tensor_type.shape.dim[0].dim_value = 2  # static, but x and y now differ
    assert fuse_skip_layernorm(model)[1] == 0


def test_skip_layernorm_keeps_a_sum_the_graph_outputs():
    from onnx import TensorProto, helper, numpy_helper

    consts = [numpy_helper.from_array(np.full(4, 2.0, np.float32), "gamma"), numpy_helper.from_array(np.ones(4, np.float32), "beta")]
    nodes = [helper.make_node("Add", ["x", "y"], ["s"]),
             helper.make_node("LayerNormalization", ["s", "gamma", "beta"], ["z"], axis=-1)]
    info = [helper.make_tensor_value_info(k, TensorProto.FLOAT, [2, 3, 4]) for k in "xysz"]
    graph = helper.make_graph(nodes, "g", info[:2], info[2:], consts, value_info=[])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    rng = np.random.default_rng(4)
    feeds = {k: rng.normal(size=(2, 3, 4)).astype(np.float32) for k in "xy"}
    want = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(["s", "z"], feeds)
    fused, count = fuse_skip_layernorm(model)
    assert count == 1 and [n.op_type for n in fused.graph.node] == ["SkipLayerNormalization"]
    assert list(fused.graph.node[0].output) == ["z", "", "", "s"]
    got = ort.InferenceSession(fused.SerializeToString(), providers=["CPUExecutionProvider"]).run(["s", "z"], feeds)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def _lookups(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    model, counts = rewrite_lookups(model)
    return model, sum(counts.values())


@pytest.mark.parametrize("rewrite", ["plain", "attention", "gelu", "lookups"])
def test_no_initializer_is_left_unread(tiny_path, rewrite):
    """The rewrites drop the constants only the removed nodes read (onnxruntime would warn
    "Removing initializer ..." for each); the plain export has none either."""
    model = onnx.load(tiny_path)
    if rewrite != "plain":
        model, count = {"attention": fuse_encoder_attention, "gelu": fuse_gelu, "lookups": _lookups}[rewrite](model)
        assert count > 0
    read = {i for n in model.graph.node for i in n.input} | {o.name for o in model.graph.output}
    assert [i.name for i in model.graph.initializer if i.name not in read] == []
