"""benchmarks/mode_table.py: every mode of one model scored on the same GT pixels, one table."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dtd_runtime.backends import available_backends
from dtd_runtime.backends.capabilities import CpuCapabilities
from dtd_testing.onnx_tiny import export_tiny_model

REPO = Path(__file__).resolve().parents[2]
AVX2 = CpuCapabilities(model="simulated AVX2 CPU", flags=frozenset({"avx2"}), openvino=("FP32", "INT8"))
AMX = CpuCapabilities(model="simulated AMX CPU", flags=frozenset({"avx2", "avx512f", "amx_bf16", "amx_int8"}),
                      openvino=("FP32", "BF16", "INT8"))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from export.synthetic import SyntheticStereo, write_cases

    folder = tmp_path_factory.mktemp("modes")
    model = export_tiny_model(folder, height=64, width=96, quantize=True)
    write_cases(folder / "cases", SyntheticStereo(2, 96, 160, seed=3, max_disp=10.0, quantize=True), 100.0, 0.5)
    return model, folder / "cases"


@pytest.mark.parametrize("caps, bf16_runs", [(AVX2, False), (AMX, True)])
def test_rows_follow_the_cpu(tiny, caps, bf16_runs):
    pytest.importorskip("openvino")
    from benchmarks.mode_table import plan_rows

    rows = {r["row"]: r for r in plan_rows(tiny[0], capabilities=caps)}
    for name in ("OpenVINO bf16-encoder", "OpenVINO bf16"):
        assert ("method" in rows[name]) == bf16_runs
        if not bf16_runs:
            assert "no native bf16" in rows[name]["not_run"]
    for name in ("onnxruntime fp32", "onnxruntime int8", "OpenVINO fp32", "OpenCV SGM"):
        assert "method" in rows[name], name
    assert rows["onnxruntime int8"]["method"].model.name == "dtd_tiny.int8.onnx"
    assert sum(name.startswith("fast = ") for name in rows) == 1


def test_int8_row_says_why_when_the_file_is_missing(tmp_path, tiny):
    from benchmarks.mode_table import plan_rows

    lone = tmp_path / "lone.onnx"
    lone.write_bytes(tiny[0].read_bytes())
    rows = {r["row"]: r for r in plan_rows(lone, capabilities=AVX2)}
    assert "lone.int8.onnx" in rows["onnxruntime int8"]["not_run"]
    if "openvino" in available_backends():
        assert "lone.nncf_int8.onnx" in rows["OpenVINO int8 (NNCF)"]["not_run"]
        assert "lone.nncf_int8.onnx" in rows["OpenVINO int8 (NNCF) + bf16"]["not_run"]
        (tmp_path / "lone.nncf_int8.onnx").write_bytes(tiny[0].with_name("dtd_tiny.int8.onnx").read_bytes())
        rows = {r["row"]: r for r in plan_rows(lone, capabilities=AVX2)}
        assert rows["OpenVINO int8 (NNCF)"]["method"].backend == "openvino"
        assert "no native bf16" in rows["OpenVINO int8 (NNCF) + bf16"]["not_run"]
        rows = {r["row"]: r for r in plan_rows(lone, capabilities=AMX)}
        both = rows["OpenVINO int8 (NNCF) + bf16"]["method"]
        assert (both.model.name, both.backend, both.precision) == ("lone.nncf_int8.onnx", "openvino", "bf16")


def test_every_row_on_the_same_pixels(tmp_path, tiny):
    model, cases = tiny
    out = tmp_path / "modes.json"
    # a child process, like the other OpenVINO benchmark tests (no runtime state leaks into pytest)
    done = subprocess.run([sys.executable, "-m", "benchmarks.mode_table", "--model", str(model), "--data", str(cases),
                           "--untrained", str(model), "--threads", "1", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads(out.read_text())
    figures = r["task_sets"]["cases"]["figures"]
    ran = [row["row"] for row in r["rows"] if "not_run" not in row]
    assert set(figures) == set(ran) and "OpenCV SGM" in ran and "untrained head (same architecture)" in ran
    assert {(f["images"], f["disparity_images"]) for f in figures.values()} == {(2, 2)}
    runs = {row["row"]: row["run"] for row in r["rows"] if "run" in row}
    fast_row = next(name for name in runs if name.startswith("fast = "))
    assert runs[fast_row]["fast"]["model"] == runs[fast_row]["model"]  # what fast chose, recorded with the row
    assert runs["OpenCV SGM"]["backend"] == "sgm" and runs["onnxruntime fp32"]["model"] == str(model)
    fp32 = figures["onnxruntime fp32"]
    # the same file through the same runtime: identical; int8 and SGM are other predictions
    assert figures["untrained head (same architecture)"] == fp32
    assert figures["OpenCV SGM"]["epe"] != fp32["epe"]
    for f in figures.values():
        assert 0 <= f["bad3"] <= f["bad1"] <= 100 and f["epe"] >= 0
    if "OpenVINO fp32" in figures:
        assert abs(figures["OpenVINO fp32"]["epe"] - fp32["epe"]) < 1e-2
    table = done.stdout.split("wrote ")[0].strip().splitlines()
    assert len(table) == 2 + len(r["rows"]) and all(line.startswith("|") for line in table)
