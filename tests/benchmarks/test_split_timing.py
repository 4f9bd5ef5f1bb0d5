"""benchmarks/split_timing.py: the encoder and head of an export timed alone, per OpenVINO precision."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("openvino")

from benchmarks.split_timing import main, render, time_parts  # noqa: E402
from dtd_runtime.errors import ModelError, UsageError  # noqa: E402
from tests.runtime.fast_fixtures import write_fp32  # noqa: E402


def _bf16_native() -> bool:
    import openvino

    return "BF16" in list(openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"))


def test_parts_are_timed_per_hint_and_bf16_is_skipped_without_native_bf16(tmp_path):
    model = write_fp32(tmp_path / "m.onnx", encoder_outputs=True)
    out = time_parts(model, threads=1, runs=3)
    hints = ["f32", "bf16"] if _bf16_native() else ["f32"]
    assert list(out["parts"]) == hints
    assert ("bf16" in out["skipped"]) == (not _bf16_native())
    for hint in hints:
        p = out["parts"][hint]
        assert all(p[k] > 0 for k in ("encoder", "head", "whole"))
        assert p["encoder_plus_head"] == pytest.approx(p["encoder"] + p["head"])
        assert all(len(out["samples"][hint][k]) == 3 for k in ("encoder", "head", "whole"))  # warm-up not kept
    assert render(out).count("\n") == 1 + len(hints) + len(out["skipped"])


def test_refuses_a_file_without_encoder_tensors_and_bad_arguments(tmp_path):
    plain = write_fp32(tmp_path / "plain.onnx")
    with pytest.raises(ModelError, match="encoder_coarse"):
        time_parts(plain, threads=1, runs=1, precisions=("f32",))
    with pytest.raises(UsageError, match="runs"):
        time_parts(plain, runs=0)
    with pytest.raises(UsageError, match="'f16'"):
        time_parts(plain, runs=1, precisions=("f16",))


def test_cli_writes_json(tmp_path, capsys):
    model = write_fp32(tmp_path / "m.onnx", encoder_outputs=True)
    out = tmp_path / "r.json"
    assert main([str(model), "--threads", "1", "--runs", "1", "--precisions", "f32", "--json", str(out)]) == 0
    rec = json.loads(out.read_text())
    assert rec["benchmark"] == "split_timing" and rec["runs"] == 1 and list(rec["parts"]) == ["f32"]
    assert rec["command"].startswith("python -m benchmarks.split_timing ") and "| f32 |" in capsys.readouterr().out
