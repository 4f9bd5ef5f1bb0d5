"""benchmarks/nncf_int8.py: --inspect, the attention forms, scopes and the softmax @ v probe (tiny exports)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from dtd_runtime.backends.capabilities import cpu_capabilities
from tests.export.test_quantize import qdq_graph

REPO = Path(__file__).resolve().parents[2]
INT8 = ("i8", "u8")


@pytest.mark.parametrize("attention_from_dq", [False, True])
def test_inspect_prints_the_counts(tmp_path, attention_from_dq):
    model = qdq_graph()
    if attention_from_dq:
        model.graph.node[-1].input[1] = "xd"
    onnx.save(model, str(tmp_path / "q.onnx"))
    done = subprocess.run([sys.executable, "-m", "benchmarks.nncf_int8", str(tmp_path / "q.onnx"), "--inspect"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout)["attention_quantized"] == int(attention_from_dq)


@pytest.mark.parametrize("attention, products_quantized", [("mha", 0), ("matmul", 4)])
def test_the_matmul_form_lets_nncf_quantize_q_k(tmp_path, attention, products_quantized):
    """On a tiny fused export (4 ViT blocks): the fused attention keeps its products float; rewritten to
    MatMul-Softmax-MatMul, q.k^T of each block is quantized too, and OpenVINO runs it at int8: with
    VNNI or AMX in one int8 layer with the softmax, without them as a MatMul of its own (the softmax f32).

    The branch is ``cpu_capabilities().vnni`` (avx512_vnni, avx_vnni or amx_int8), as OpenVINO's CPU
    plugin tokenizes an int8 MHA subgraph only with avx512_core_vnni, avx2_vnni or AMX."""
    pytest.importorskip("nncf")
    ov = pytest.importorskip("openvino")
    from dtd_testing.onnx_tiny import export_tiny_model

    fp32 = export_tiny_model(tmp_path)
    out = tmp_path / f"{attention}.nncf_int8.onnx"
    done = subprocess.run([sys.executable, "-m", "benchmarks.nncf_int8", str(fp32), "-o", str(out), "--synthetic", "1",
                           "--attention", attention], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    ops = json.loads(done.stdout[done.stdout.index("{"):])["ops"]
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
def test_scope_picks_the_name_scopes_nncf_may_quantize(tmp_path, scope, transformer_quantized):
    pytest.importorskip("nncf")
    from benchmarks.nncf_int8 import main
    from dtd_testing.onnx_tiny import export_tiny_model

    fp32 = export_tiny_model(tmp_path)
    out = tmp_path / "q.onnx"
    assert main([str(fp32), "-o", str(out), "--synthetic", "1", "--scope", scope]) == 0
    model = onnx.load(out)
    made_by = {o: n for n in model.graph.node for o in n.output}

    def scoped(node, name):
        return any(f"'{name}'" in p.value for p in node.metadata_props)

    quantized = [n for n in model.graph.node if n.op_type == "MatMul"
                 and any(made_by.get(i) is not None and made_by[i].op_type == "DequantizeLinear" for i in n.input)]
    assert any(scoped(n, "net.encoder") for n in quantized)
    assert any(scoped(n, "net.transformer") for n in quantized) == transformer_quantized
    assert not any(scoped(n, "net.global_matching") or scoped(n, "net.refinement") for n in quantized)


def test_softmax_v_probe_quantizes_both_products_of_each_block(tmp_path):
    pytest.importorskip("nncf")
    from benchmarks.nncf_int8 import main, quantized_ops
    from dtd_testing.onnx_tiny import export_tiny_model

    fp32 = export_tiny_model(tmp_path)
    with pytest.raises(SystemExit, match="needs --attention matmul"):
        main([str(fp32), "-o", str(tmp_path / "mha.onnx"), "--synthetic", "1", "--attention", "mha", "--softmax-v-int8"])
    out = tmp_path / "av.onnx"
    assert main([str(fp32), "-o", str(out), "--synthetic", "1", "--softmax-v-int8"]) == 0
    model = onnx.load(out)
    assert quantized_ops(model)["activation_products_quantized"] == 2 * 4  # q.k^T and softmax @ v, 4 blocks
    scales = {i.name: float(numpy_helper.to_array(i)) for i in model.graph.initializer
              if i.name.endswith(("_mha_ctx_probs_scale", "_mha_ctx_v_scale"))}
    probs = [v for k, v in scales.items() if k.endswith("_mha_ctx_probs_scale")]
    assert len(probs) == 4 and all(v == pytest.approx(1 / 255) for v in probs)
    assert len([k for k in scales if k.endswith("_mha_ctx_v_scale")]) == 4
    ort = pytest.importorskip("onnxruntime")
    rng = np.random.default_rng(0)
    feeds = {k: rng.random((1, 3, 64, 96), dtype=np.float32) for k in ("left", "right")}
    assert np.isfinite(ort.InferenceSession(str(out)).run(["disparity"], feeds)[0]).all()
