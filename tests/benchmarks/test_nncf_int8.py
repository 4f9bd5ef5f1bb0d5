"""benchmarks/nncf_int8.py: --inspect and the softmax @ v probe (tiny exports); the recipe's claims: tests/export/test_nncf_attention.py."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from tests.export.test_quantize import qdq_graph

REPO = Path(__file__).resolve().parents[2]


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
