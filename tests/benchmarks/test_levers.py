"""benchmarks/ort_levers.py: every variant of both runtimes runs the same graph, interleaved, into one JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.runtime.test_model_cache import conv_model

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_every_variant_runs_and_is_recorded(tmp_path, runtime):
    if runtime == "openvino":
        pytest.importorskip("openvino")
    model = conv_model(tmp_path / "m.onnx")
    out = tmp_path / "levers.json"
    argv = [str(model), "--runs", "2", "--warmup", "1", "--threads", "1", "--json", str(out)]
    # in a child process: OpenVINO's CPU_DENORMALS_OPTIMIZATION variant sets flush-to-zero on the
    # calling thread, which would leak into later tests (hypothesis refuses to run under FTZ)
    argv += ["--openvino"] if runtime == "openvino" else []
    done = subprocess.run([sys.executable, "-m", "benchmarks.ort_levers", *argv], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads(out.read_text())
    assert r["runtime"] == runtime and len(r["results"]) == 7 - 2 * (runtime == "openvino")
    first = next(iter(r["results"].values()))
    assert first["ratio_to_first"] == 1.0
    for name, v in r["results"].items():
        assert len(v["times"]) == 2 and v["p50"] > 0 and v["session_start_s"] > 0, name
