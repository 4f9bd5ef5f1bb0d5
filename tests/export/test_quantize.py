"""export/quantize.py: what a QDQ graph quantizes (quantized_ops), counted on a hand-built graph."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from export.quantize import quantized_ops


def qdq_graph() -> onnx.ModelProto:
    """x -> Q -> DQ -> xd; a = xd @ DQ(w8) (quantized weight); b = xd @ w (float weight: one input
    quantized); s = xd @ Transpose(xd) (an activation product, both inputs quantized through a layout
    op); c = s @ a (an activation product, not quantized); MultiHeadAttention(c, b, c) from plain tensors."""
    init = [numpy_helper.from_array(np.eye(4, dtype=np.float32), "w"),
            numpy_helper.from_array(np.eye(4, dtype=np.int8), "w8"),
            numpy_helper.from_array(np.array(0.1, np.float32), "s"), numpy_helper.from_array(np.array(0, np.uint8), "z")]
    nodes = [helper.make_node("QuantizeLinear", ["x", "s", "z"], ["xq"]),
             helper.make_node("DequantizeLinear", ["xq", "s", "z"], ["xd"]),
             helper.make_node("DequantizeLinear", ["w8", "s"], ["wd"]),
             helper.make_node("MatMul", ["xd", "wd"], ["a"]),                 # [1, 2, 4]
             helper.make_node("MatMul", ["xd", "w"], ["b"]),                  # [1, 2, 4]
             helper.make_node("Transpose", ["xd"], ["xt"], perm=[0, 2, 1]),   # [1, 4, 2]
             helper.make_node("MatMul", ["xd", "xt"], ["sc"]),                # [1, 2, 2]
             helper.make_node("MatMul", ["sc", "a"], ["c"]),                  # [1, 2, 4]
             helper.make_node("MultiHeadAttention", ["c", "b", "c"], ["y"], domain="com.microsoft", num_heads=1)]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 4])], init)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)])


def test_quantized_ops_counts_what_reads_a_dequantize():
    assert quantized_ops(qdq_graph()) == {"matmul": 4, "matmul_quantized": 2, "matmul_one_input_quantized": 1,
                                          "activation_products": 2, "activation_products_quantized": 1,
                                          "attention": 1, "attention_quantized": 0}


def test_the_hand_built_graph_runs():
    ort = pytest.importorskip("onnxruntime")
    x = np.arange(8, dtype=np.float32).reshape(1, 2, 4) / 10
    assert ort.InferenceSession(qdq_graph().SerializeToString()).run(None, {"x": x})[0].shape == (1, 2, 4)


def test_a_fused_attention_reading_a_dequantize_counts_as_quantized():
    model = qdq_graph()
    model.graph.node[-1].input[1] = "xd"  # MultiHeadAttention's k straight from a DequantizeLinear
    assert quantized_ops(model)["attention_quantized"] == 1
