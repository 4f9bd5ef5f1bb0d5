"""benchmarks/latency.py: one interleaved run of several modes in their own processes, its JSON and table."""

from __future__ import annotations

import json

import pytest

from benchmarks import latency
from dtd_testing.onnx_models import write_model

pytest.importorskip("onnx")


def test_one_interleaved_run(tmp_path):
    model = write_model(tmp_path / "plain.onnx", 192, 320, kind="absdiff", scale=10.0)
    modes = ["onnx-fp32", "sgbm"]
    assert latency.main(["--model", str(model), "--modes", ",".join(modes), "--runs", "2", "--warmup", "1",
                         "--threads", "1", "--label", "t", "--out", str(tmp_path)]) == 0
    (path,) = tmp_path.glob("latency_*_run-t_*.json")
    r = json.loads(path.read_text())
    assert set(r["modes"]) == {"onnx-fp32-plain", *modes} and r["baseline"] == "onnx-fp32-plain"
    assert r["modes"]["onnx-fp32-plain"]["ratio_to_ort_fp32"] == 1.0
    for kind, m in r["modes"].items():
        assert len(m["times"]) == 2 and m["cold_start_s"] >= m["load_s"] > 0 and m["peak_rss_mb"] > 0, kind
    assert r["modes"]["onnx-fp32"]["vs_ort_fp32_max_px"] == 0  # the same graph: fusion finds nothing to fuse
    assert "vs_ort_fp32_mean_px" not in r["modes"]["sgbm"]
    table = latency.render_table([path])
    assert table.count("\n| ") == len(r["modes"]) + len(r["not_run"]) and "Run 't'" in table
    for kind in r["modes"]:
        assert latency.LABELS[kind] in table


def test_render_keeps_the_older_per_backend_files(tmp_path):
    common = {"machine": {"cpu": "X", "onnxruntime": "1", "openvino": None, "date": "2026-01-01T00"}, "threads": 2,
              "input": "1x3x192x320", "pair": "p", "command": "c"}
    for kind, p50 in (("onnx-fp32-plain", 2.0), ("sgbm", 0.1)):
        (tmp_path / f"latency_m_{kind}_2026-01-01.json").write_text(json.dumps(
            {**common, "backend": kind, "p50": p50, "p90": p50, "ratio_to_ort_fp32": p50 / 2, "peak_rss_mb": 5}))
    table = latency.render_table(sorted(tmp_path.glob("*.json")))
    assert "| onnxruntime fp32 (plain graph) | 2.000 | 2.000 | 1.00 | n/a | 5 |" in table
    assert "| OpenCV SGBM (8-path) | 0.100 | 0.100 | 0.05 | n/a | 5 |" in table
