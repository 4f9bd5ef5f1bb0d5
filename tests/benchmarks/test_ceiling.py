"""benchmarks/profiling/ceiling.py: one-node copies compute the same op, and the bound charges every FLOP node once."""

from __future__ import annotations

import json
import math

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import helper, numpy_helper

from benchmarks.profiling.ceiling import (ceiling, graph_constants, one_node_model, random_feeds, signature,
                                         time_onnxruntime, time_openvino, timers, torch_node)
from benchmarks.profiling.stages import GROUPS, graph_shapes, graph_stages, node_flops
from dtd_runtime.backends.openvino import openvino_version
from dtd_testing.onnx_tiny import export_tiny_model


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return export_tiny_model(tmp_path_factory.mktemp("ceiling"))


def _flop_nodes(model: onnx.ModelProto, shapes):
    return [n for n in model.graph.node if node_flops(n, shapes) > 0]


def test_one_node_matmul_is_the_same_product():
    node = helper.make_node("MatMul", ["a", "w"], ["y"])
    one = one_node_model(node, {"a": [2, 5, 7], "w": [7, 3]}, {"w"}, [helper.make_opsetid("", 17)])
    onnx.checker.check_model(one)
    assert [i.name for i in one.graph.input] == ["a"]  # the weight stays a constant
    w = numpy_helper.to_array(one.graph.initializer[0])
    a = np.random.default_rng(1).standard_normal((2, 5, 7)).astype(np.float32)
    y = ort.InferenceSession(one.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"a": a})[0]
    np.testing.assert_allclose(y, a @ w, rtol=1e-5, atol=1e-6)


def test_copies_of_the_exported_nodes_give_the_graph_shapes(tiny):
    model = onnx.load(tiny)
    shapes, constants = graph_shapes(model), graph_constants(model)
    seen = set()
    for node in _flop_nodes(model, shapes):
        if node.op_type in seen:
            continue
        seen.add(node.op_type)
        one = one_node_model(node, shapes, constants, model.opset_import)
        sess = ort.InferenceSession(one.SerializeToString(), providers=["CPUExecutionProvider"])
        feeds = {i.name: np.zeros(i.shape, np.float32) for i in sess.get_inputs()}
        assert list(sess.run(None, feeds)[0].shape) == shapes[node.output[0]], node.name
    assert {"MatMul", "Conv", "MultiHeadAttention"} <= seen


def test_same_shapes_share_a_signature(tiny):
    model = onnx.load(tiny)
    shapes, constants = graph_shapes(model), graph_constants(model)
    sigs = [signature(n, shapes, constants) for n in _flop_nodes(model, shapes)]
    assert len(set(sigs)) < len(sigs)  # the encoder blocks repeat the same kernels
    a, b = [n for n in model.graph.node if n.op_type == "MultiHeadAttention"][:2]
    assert signature(a, shapes, constants) == signature(b, shapes, constants)


def test_bound_charges_every_flop_node_once(tiny):
    r = ceiling(tiny, threads=1, runs=1, rounds=2)
    model = onnx.load(tiny)
    shapes = graph_shapes(model)
    _, flops = graph_stages(model)
    assert r["skipped_nodes"] == 0
    assert sum(k["count"] for k in r["kernels"]) == len(_flop_nodes(model, shapes))
    assert r["total_gflop"] == pytest.approx(sum(flops.values()) / 1e9, rel=1e-9)
    for row in r["stages"]:
        assert row["gflop"] == pytest.approx(sum(flops.get(m, 0.0) for m in GROUPS[row["stage"]]) / 1e9, rel=1e-9)
    for k in r["kernels"]:
        assert k["seconds"][k["best"]] == min(k["seconds"].values()) > 0
        # each runtime's time is its best round of the two
        assert {n: min(ts) for n, ts in k["rounds"].items()} == k["seconds"] and all(len(ts) == 2 for ts in k["rounds"].values())
    charged = sum(k["count"] * k["seconds"][k["best"]] for k in r["kernels"])
    assert r["total_seconds"] == pytest.approx(charged, rel=1e-9)
    assert r["backends"] == list(timers()) == (["onnxruntime", "openvino"] if openvino_version() else ["onnxruntime"])


def test_torch_kernels_compute_each_exported_node(tiny):
    """torch's op for every FLOP node kind of the export (MatMul, Conv with its strides and pads,
    MultiHeadAttention with its scale and heads) gives onnxruntime's output for the same inputs."""
    torch = pytest.importorskip("torch")
    model = onnx.load(tiny)
    shapes, constants = graph_shapes(model), graph_constants(model)
    checked = set()
    for node in _flop_nodes(model, shapes):
        one = one_node_model(node, shapes, constants, model.opset_import)
        feeds = random_feeds(one)
        want = ort.InferenceSession(one.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
        with torch.no_grad():
            got = torch_node(one, feeds)().numpy()
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * max(1.0, float(np.abs(want).max())))
        checked.add(node.op_type)
    assert {"MatMul", "Conv", "MultiHeadAttention"} <= checked


def test_torch_gemm_follows_the_transposes():
    node = helper.make_node("Gemm", ["a", "w", "b"], ["y"], transB=1, alpha=0.5)
    one = one_node_model(node, {"a": [4, 6], "w": [3, 6], "b": [3], "y": [4, 3]}, {"w", "b"}, [helper.make_opsetid("", 17)])
    feeds = random_feeds(one)
    w, b = (numpy_helper.to_array(i) for i in one.graph.initializer)
    np.testing.assert_allclose(torch_node(one, feeds)().numpy(), 0.5 * feeds["a"] @ w.T + b, rtol=1e-5, atol=1e-6)


def test_the_torch_ceiling_is_kept_apart(tiny):
    r = ceiling(tiny, threads=1, runs=1, rounds=1, torch=True)
    assert "torch" not in r["backends"] and all(k["best"] != "torch" and k["seconds"]["torch"] > 0 for k in r["kernels"])
    assert r["torch_total_seconds"] == pytest.approx(sum(k["count"] * k["seconds"]["torch"] for k in r["kernels"]))
    assert r["torch_total_seconds"] == pytest.approx(sum(row["torch_seconds"] for row in r["stages"]))


@pytest.mark.parametrize("timer", [time_onnxruntime, time_openvino], ids=["onnxruntime", "openvino"])
def test_timers_return_a_positive_time(timer):
    if timer is time_openvino and not openvino_version():
        pytest.skip("the [openvino] extra is not installed")
    node = helper.make_node("MatMul", ["a", "w"], ["y"])
    one = one_node_model(node, {"a": [64, 64], "w": [64, 64]}, {"w"}, [helper.make_opsetid("", 17)])
    t = timer(one, 1, 2)
    assert math.isfinite(t) and t > 0


def test_main_times_the_whole_graph_in_the_same_run(tmp_path):
    """--whole N: each runtime runs the whole file N times before and N after the kernels; JSON has both halves."""
    from benchmarks.profiling import ceiling as ceiling_mod
    from tests.runtime.test_model_cache import conv_model

    model = conv_model(tmp_path / "m.onnx")
    out = tmp_path / "c.json"
    assert ceiling_mod.main([str(model), "--runs", "1", "--gemm", "0", "--whole", "2", "--threads", "1",
                             "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert "onnxruntime" in r["whole_graph"]
    for w in r["whole_graph"].values():
        assert len(w["times"]) == 4 and w["p50"] > 0
        assert r["total_seconds"] > 0 and w["ratio_to_ceiling"] == pytest.approx(w["p50"] / r["total_seconds"])


@pytest.mark.parametrize("flag", [["--rounds", "0"], ["--runs", "0"]])
def test_main_refuses_no_rounds_or_runs(tmp_path, flag, capsys):
    from benchmarks.profiling import ceiling as ceiling_mod

    with pytest.raises(SystemExit) as exc:
        ceiling_mod.main([str(tmp_path / "m.onnx"), *flag])
    assert exc.value.code == 2 and "each must be at least 1" in capsys.readouterr().err
