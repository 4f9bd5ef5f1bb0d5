"""export/nncf_quantize.py: the attention form decides what NNCF quantizes, and the scope where (tiny exports)."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from dtd_runtime.backends.capabilities import cpu_capabilities
from export.quantize import quantized_ops

pytest.importorskip("nncf")
INT8 = ("i8", "u8")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from dtd_testing.onnx_tiny import export_tiny_model

    return export_tiny_model(tmp_path_factory.mktemp("nncf_attention"))


@pytest.fixture(scope="module")
def quantized(tiny):
    """quantized(attention, scope): the path of the tiny export quantized by quantize_nncf with that recipe."""
    from export.nncf_quantize import quantize_nncf

    made = {}

    def get(attention: str = "matmul", scope: str = "encoder"):
        if (attention, scope) not in made:
            out = tiny.with_name(f"{attention}_{scope.replace('+', '_')}.nncf_int8.onnx")
            quantize_nncf(tiny, out, synthetic=1, attention=attention, scope=scope)
            made[attention, scope] = out
        return made[attention, scope]

    return get


@pytest.mark.parametrize("attention, products_quantized", [("mha", 0), ("matmul", 4)])
def test_the_matmul_form_lets_nncf_quantize_q_k(quantized, attention, products_quantized):
    """On a tiny fused export (4 ViT blocks): the fused attention keeps its products float; rewritten to
    MatMul-Softmax-MatMul, q.k^T of each block is quantized too, and OpenVINO runs it at int8: with
    VNNI or AMX in one int8 layer with the softmax, without them as a MatMul of its own (the softmax f32).

    The branch is ``cpu_capabilities().vnni`` (avx512_vnni, avx_vnni or amx_int8), as OpenVINO's CPU
    plugin tokenizes an int8 MHA subgraph only with avx512_core_vnni, avx2_vnni or AMX."""
    ov = pytest.importorskip("openvino")
    out = quantized(attention)
    ops = quantized_ops(onnx.load(out))
    assert ops["activation_products_quantized"] == products_quantized
    assert ops["matmul_quantized"] == 4 * 4 + products_quantized  # qkv, projection, 2 MLP per block (+ q.k^T)
    compiled = ov.Core().compile_model(str(out), "CPU")
    rng = np.random.default_rng(0)
    disparity = compiled({k: rng.random((1, 3, 64, 96), dtype=np.float32) for k in ("left", "right")})["disparity"]
    assert np.isfinite(disparity).all()
    # (layer type, runtime precision, the graph's nodes it holds) of each compiled layer
    layers = [tuple(op.get_rt_info()[k].astype(str) for k in ("layerType", "runtimePrecision", "originalLayersNames"))
              for op in compiled.get_runtime_model().get_ops()]
    holding = [p for _, p, names in layers if "_mha_scores" in names or "_mha_probs" in names]
    if cpu_capabilities().vnni:
        # OpenVINO fuses each block's int8 q.k^T, softmax and softmax @ v into one layer (its MHA
        # Snippets subgraph, int8 only with VNNI or AMX): the layers that hold the scores run at i8/u8
        assert (len(holding) >= 4 and all(p in INT8 for p in holding)) == (attention == "matmul")
    else:
        # no VNNI or AMX (an AVX2-only AMD EPYC, OpenVINO 2026.5.1, 2026-12-23): nothing is fused; q.k^T is
        # a MatMul layer of its own at i8 (oneDNN jit_gemm_i8, both inputs i8), named after the scale Mul
        # that OpenVINO folds into it (_mha_scaled); the softmax and softmax @ v run at f32; the fused form
        # has no int8 MatMul layer (its int8 weight products are FullyConnected layers)
        products = [names for t, p, names in layers if t == "MatMul" and p in INT8]
        assert len(products) == products_quantized
        assert all("_mha_scaled" in names or "_mha_scores" in names for names in products)
        assert len(holding) == products_quantized and all(p == "f32" for p in holding)


@pytest.mark.parametrize("scope, transformer_quantized", [("encoder", False), ("encoder+transformer", True)])
def test_scope_picks_the_name_scopes_nncf_may_quantize(quantized, scope, transformer_quantized):
    model = onnx.load(quantized(scope=scope))
    made_by = {o: n for n in model.graph.node for o in n.output}

    def scoped(node, name):
        return any(f"'{name}'" in p.value for p in node.metadata_props)

    matmuls = [n for n in model.graph.node if n.op_type == "MatMul"
               and any(made_by.get(i) is not None and made_by[i].op_type == "DequantizeLinear" for i in n.input)]
    assert any(scoped(n, "net.encoder") for n in matmuls)
    assert any(scoped(n, "net.transformer") for n in matmuls) == transformer_quantized
    assert not any(scoped(n, "net.global_matching") or scoped(n, "net.refinement") for n in matmuls)
