"""benchmarks/nncf_int8.py: what a QDQ graph quantizes, counted on a hand-built graph."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

REPO = Path(__file__).resolve().parents[2]


def _graph() -> onnx.ModelProto:
    """x -> Q -> DQ -> MatMul(w) -> MatMul(w) (plain) -> MultiHeadAttention(q, k, v) from plain tensors."""
    init = [numpy_helper.from_array(np.eye(4, dtype=np.float32), "w"),
            numpy_helper.from_array(np.array(0.1, np.float32), "s"), numpy_helper.from_array(np.array(0, np.uint8), "z")]
    nodes = [helper.make_node("QuantizeLinear", ["x", "s", "z"], ["xq"]),
             helper.make_node("DequantizeLinear", ["xq", "s", "z"], ["xd"]),
             helper.make_node("MatMul", ["xd", "w"], ["a"]),
             helper.make_node("MatMul", ["a", "w"], ["b"]),
             helper.make_node("MultiHeadAttention", ["b", "b", "b"], ["y"], domain="com.microsoft", num_heads=1)]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 4])], init)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)])


def test_quantized_ops_counts_what_reads_a_dequantize():
    from benchmarks.nncf_int8 import quantized_ops

    assert quantized_ops(_graph()) == {"matmul": 2, "matmul_quantized": 1, "attention": 1, "attention_quantized": 0}


@pytest.mark.parametrize("attention_from_dq", [False, True])
def test_inspect_prints_the_counts(tmp_path, attention_from_dq):
    model = _graph()
    if attention_from_dq:
        model.graph.node[-1].input[0] = "xd"
    onnx.save(model, str(tmp_path / "q.onnx"))
    done = subprocess.run([sys.executable, "-m", "benchmarks.nncf_int8", str(tmp_path / "q.onnx"), "--inspect"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout)["attention_quantized"] == int(attention_from_dq)
