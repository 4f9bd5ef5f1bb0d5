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


def _record(modes: dict, not_run: dict | None = None) -> dict:
    return {"machine": {"cpu": "X", "onnxruntime": "1", "openvino": None, "date": "2026-01-01T00"}, "label": "c",
            "threads": 2, "input": "1x3x64x96", "pair": "synthetic", "runs": 1, "command": "c", "modes": modes,
            "not_run": not_run or {}}


def _mode(p50: float, cold: float, **extra) -> dict:
    return {"p50": p50, "p90": p50, "min": p50, "ratio_to_ort_fp32": p50, "cold_start_s": cold, "peak_rss_mb": 5,
            **extra}


def test_torch_compile_is_a_mode_and_its_compile_time_stays_out_of_the_row(tmp_path):
    assert "torch-compile" in latency.LABELS and latency.mode_key("torch-compile") == "torch-compile"
    assert latency.ORDER.index("torch-fp32") < latency.ORDER.index("torch-compile") < latency.ORDER.index("sgbm")
    path = tmp_path / "latency_m_run-c_2026-01-01.json"
    path.write_text(json.dumps(_record({"onnx-fp32-plain": _mode(1.0, 2.0),
                                        "torch-compile": _mode(0.5, 3.0, compile_s=123.4)})))
    table = latency.render_table([path])
    row = next(line for line in table.splitlines() if line.startswith(f"| {latency.LABELS['torch-compile']} |"))
    assert "| 0.500 | 0.500 | 0.500 | 0.50 | 3.0 |" in row and "123" not in row
    assert f"Compile time, not in p50 or cold start: {latency.LABELS['torch-compile']} 123.4 s" in table
    path.write_text(json.dumps(_record({"onnx-fp32-plain": _mode(1.0, 2.0)})))
    assert "Compile time" not in latency.render_table([path])  # tables of runs without it stay as they were


def test_time_over_torch_compile_is_taken_round_by_round(tmp_path):
    """Rounds 2 s / 1 s and 4 s / 8 s: ratios 2 and 0.5 (median 1.25), where the p50s (3 s, 4.5 s) give 0.67."""
    assert latency.paired_ratio([2.0, 4.0], [1.0, 8.0]) == {"median": 1.25, "min": 0.5, "max": 2.0}
    path = tmp_path / "latency_m_run-c_2026-01-01.json"
    path.write_text(json.dumps(_record({"onnx-fp32-plain": _mode(1.0, 2.0, paired_vs_torch_compile={"median": 0.9, "min": 0.8, "max": 1.1}),
                                        "torch-compile": _mode(0.5, 3.0, paired_vs_torch_compile={"median": 1, "min": 1, "max": 1})})))
    table = latency.render_table([path])
    assert (f"Time over torch.compile's in the same round, median (min-max) of the rounds: "
            f"{latency.LABELS['onnx-fp32-plain']} 0.90 (0.80-1.10).") in table


def test_rows_name_the_lookup_rewrites_only_in_runs_that_had_them(tmp_path):
    path = tmp_path / "latency_m_run-c_2026-01-01.json"
    modes = {"onnx-fp32-plain": _mode(1.0, 2.0), "onnx-fp32": _mode(0.9, 2.0), "onnx-fp32-no-lookup": _mode(0.95, 2.0)}
    path.write_text(json.dumps(_record(modes) | {"fused_ops": {"attention": 12, "gelu": 24}}))  # before the rewrites
    table = latency.render_table([path])
    assert "| onnxruntime fp32, fused attention + GELU |" in table and "lookups |" not in table.replace("exported |", "")
    path.write_text(json.dumps(_record(modes) | {"fused_ops": {"attention": 12, "gelu": 24, "grid_sample": 1, "gather": 3}}))
    table = latency.render_table([path])
    assert "| onnxruntime fp32, fused attention + GELU + lookups |" in table
    assert f"| {latency.LABELS['onnx-fp32-no-lookup']} |" in table


def test_no_cxx_compiler_lists_torch_compile_as_not_run(tmp_path, monkeypatch):
    monkeypatch.setenv("CXX", "no-such-compiler-dtd")
    assert "no-such-compiler-dtd" in latency.compiler_missing()
    model = write_model(tmp_path / "plain.onnx", 48, 96, kind="absdiff", scale=10.0)
    assert latency.main(["--model", str(model), "--modes", "onnx-fp32", "--runs", "1", "--warmup", "0", "--threads", "1",
                         "--label", "t", "--out", str(tmp_path)]) == 0
    (path,) = tmp_path.glob("latency_*_run-t_*.json")
    r = json.loads(path.read_text())
    assert r["input"] == "1x3x48x96" and r["pair"] == "synthetic"  # the feeds follow the model's size
    assert "no C++ compiler 'no-such-compiler-dtd'" in r["not_run"]["torch-compile"]
    assert f"| {latency.LABELS['torch-compile']} | not run |" in latency.render_table([path])


def test_compile_time_counts_the_calls_that_compile():
    torch = pytest.importorskip("torch")
    torch._dynamo.reset()
    f = torch.compile(lambda x: x * 2 + 1, backend="eager")  # dynamo's graph count, without inductor's build
    shapes = iter([(2, 3), (4, 3), (4, 3), (4, 3)])  # a new shape: dynamo recompiles (dynamic) on the second call
    calls = []

    def fn():
        calls.append(1)
        return f(torch.ones(next(shapes)))

    compile_s, first_s, out = latency.compiled_first_call(fn)
    assert len(calls) == 3 and compile_s > 0 and first_s > 0 and out.shape == (4, 3)
    with pytest.raises(latency.ModeUnavailable, match="still compiled new graphs on call 1"):
        latency.compiled_first_call(lambda: f(torch.ones(7, 3, 2)), max_calls=1)


def test_a_compile_failure_is_mode_unavailable():
    torch = pytest.importorskip("torch")

    def broken(gm, example_inputs):
        raise RuntimeError("no compiler here")

    torch._dynamo.reset()
    f = torch.compile(lambda x: x + 1, backend=broken)
    with pytest.raises(latency.ModeUnavailable, match="torch.compile failed: RuntimeError: no compiler here"):
        latency.compiled_first_call(lambda: f(torch.ones(2)))


def _tiny_torch_run(tmp_path, modes: str) -> dict:
    """latency.py on a tiny random network (64x96) for the torch modes, against an absdiff baseline."""
    pytest.importorskip("torch")
    from dtd_testing.onnx_tiny import save_tiny_checkpoint

    dino, ckpt = save_tiny_checkpoint(tmp_path)
    model = write_model(tmp_path / "plain.onnx", 64, 96, kind="absdiff", scale=10.0)
    assert latency.main(["--model", str(model), "--dino", str(dino), "--checkpoint", str(ckpt), "--modes", modes,
                         "--runs", "2", "--warmup", "0", "--threads", "1", "--label", "t", "--out", str(tmp_path)]) == 0
    (path,) = tmp_path.glob("latency_*_run-t_*.json")
    return json.loads(path.read_text()) | {"path": str(path)}


@pytest.mark.slow
def test_torch_compile_row_of_a_tiny_network(tmp_path):
    """A real inductor compile (tiny network): a few minutes on two shared cores."""
    if latency.compiler_missing():
        pytest.skip(latency.compiler_missing())
    r = _tiny_torch_run(tmp_path, "torch-fp32,torch-compile")
    eager, compiled = r["modes"]["torch-fp32"], r["modes"]["torch-compile"]
    assert "compile_s" not in eager and compiled["compile_s"] > 0 and len(compiled["times"]) == 2
    assert compiled["cold_start_s"] < compiled["load_s"] + compiled["compile_s"]  # compiling is not cold start
    # the same network: the same deviation from the absdiff baseline, to fp32 rounding
    assert abs(compiled["vs_ort_fp32_mean_px"] - eager["vs_ort_fp32_mean_px"]) < 1e-3 * max(1.0, eager["vs_ort_fp32_mean_px"])
    assert "Compile time, not in p50 or cold start" in latency.render_table([r["path"]])


@pytest.mark.slow
def test_a_compile_that_fails_in_the_worker_is_not_run(tmp_path, monkeypatch):
    monkeypatch.setenv("CXX", "false")  # on PATH, so the check passes; inductor's build then fails
    r = _tiny_torch_run(tmp_path, "torch-compile")
    assert set(r["modes"]) == {"onnx-fp32-plain"} and r["not_run"]["torch-compile"].startswith("torch.compile failed")
