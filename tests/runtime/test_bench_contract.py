"""dtd-bench --contract: every mode of a model measured on task sets and written as a fast contract table."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dtd_runtime import fast
from dtd_runtime.bench import contract
from dtd_runtime.cli.bench import main as bench_main
from dtd_runtime.cli.eval import main as eval_main
from dtd_runtime.errors import EXIT_CODES
from dtd_runtime.model.contract import build_metadata
from dtd_runtime.model.siblings import int8_path
from dtd_testing.onnx_models import build_model, write_model

onnx = pytest.importorskip("onnx")


def _task_set(root, name="heldback_t", cases=2):
    """Cases of a textured pair shifted by 8 px, disparity GT 8 px (Middlebury-style calib.txt)."""
    rng = np.random.default_rng(3)
    for i in range(cases):
        folder = root / name / f"c{i}"
        folder.mkdir(parents=True)
        texture = cv2.GaussianBlur(rng.integers(0, 255, (96, 400), dtype=np.uint8), (3, 3), 0)
        cv2.imwrite(str(folder / "left.png"), texture[:, :360])
        cv2.imwrite(str(folder / "right.png"), texture[:, 8:368])
        (folder / "calib.txt").write_text("cam0=[100 0 180; 0 100 48; 0 0 1]\ncam1=[100 0 180; 0 100 48; 0 0 1]\n"
                                          "doffs=0\nbaseline=500\n")
        gt = np.full((96, 360), 8 * 256, np.uint16)
        gt[:, -8:] = 0
        cv2.imwrite(str(folder / "disp_gt.png"), gt)
    return root / name


def _model_with_int8(tmp_path, int8_scale):
    model = write_model(tmp_path / "m.onnx", kind="absdiff", scale=30.0)
    q = build_model(kind="absdiff", scale=int8_scale, metadata=build_metadata(
        config={"test": True}, zeta=0.5, input_height=48, input_width=96, weights="random",
        package_version="0.1.0", precision="int8", export_date="2024-01-01",
        quantization_deviation={"mode": "dynamic: encoder weight MatMuls (test)", "scope": "encoder"}))
    onnx.save(q, str(int8_path(model)))
    return model


def _eval_epe(model, data, tmp_path, name):
    out = tmp_path / f"{name}.json"
    assert eval_main(["--data", str(data), "--model", str(model), "--json", str(out)]) == 0
    (m,) = json.loads(out.read_text())["methods"]
    return m["disparity"]["epe"], m["disparity"]["bad3"]


@pytest.mark.parametrize("int8_scale", [30.0, 45.0])
def test_contract_holds_every_runnable_mode_judged_against_fp32(tmp_path, capsys, int8_scale):
    model = _model_with_int8(tmp_path, int8_scale)
    data = _task_set(tmp_path)
    out, figures = tmp_path / "contract.json", tmp_path / "figures.json"
    code = bench_main(["--contract", str(out), "--model", str(model), "--data", str(data), "--json", str(figures),
                       "--runs", "2", "--warmup", "0"])
    assert code == 0, capsys.readouterr().err
    table = json.loads(out.read_text())
    parsed = fast.parse_contract_table(table, str(out))
    assert set(parsed.task_sets) == {"held-back"}
    assert parsed.modes["onnx-fp32"].reference
    # the figures are dtd-eval's for the same file on the same set
    epe32, bad32 = _eval_epe(model, data, tmp_path, "fp32")
    epe8, bad8 = _eval_epe(int8_path(model), data, tmp_path, "int8")
    t = table["modes"]["onnx-int8"]["task"]["held-back"]
    assert t["epe_px"] == pytest.approx(epe8) and t["bad3_pct"] == pytest.approx(bad8)
    assert t["epe_relative"] == pytest.approx(epe8 / epe32 - 1) and t["bad3_points"] == pytest.approx(bad8 - bad32)
    within = epe8 / epe32 - 1 <= fast.DEFAULT_LIMITS["epe_relative_max"] and \
        bad8 - bad32 <= fast.DEFAULT_LIMITS["bad3_points_max"]
    assert parsed.modes["onnx-int8"].passes is within
    assert within is (int8_scale == 30.0)  # the same graph passes, a 1.5x disparity does not
    assert parsed.modes["onnx-int8"].quantization == {"mode": "dynamic", "scope": "encoder"}
    # modes this machine cannot run are said, not measured
    measured = json.loads(figures.read_text())
    assert set(measured["not_run"]) | set(measured["models"]) == set(contract.MODES)
    assert "onnx-nncf-int8" in measured["not_run"]
    # this CPU's speed order is timed here, over the modes that ran
    from dtd_runtime.backends.capabilities import cpu_capabilities

    order = parsed.speed_orders[cpu_capabilities().cpu_class]
    assert order.basis == "measured" and set(order.modes) == set(measured["models"])
    # and the resolver reads the table: fast picks a mode it holds
    choice = fast.resolve_fast(model, contract=str(out))
    assert choice.mode in table["modes"]


def test_contract_from_keeps_the_modes_this_run_lacks(tmp_path, capsys):
    model = _model_with_int8(tmp_path, 30.0)
    data = _task_set(tmp_path)
    earlier = json.loads(json.dumps({"machine": "elsewhere", "date": "2026-12-01T00:00:00+00:00", "input": "48x96",
                                     "models": {"onnx-fp32": {"task": {str(data): {"mean": {"epe_px": 2.0, "bad3_pct": 10.0}}}},
                                                "openvino-bf16": {"task": {str(data): {
                                                    "mean": {"epe_px": 2.02, "bad3_pct": 10.1},
                                                    "change_vs_fp32": {"epe_relative": 0.01, "bad3_points": 0.1}}}}}}))
    (tmp_path / "earlier.json").write_text(json.dumps(earlier))
    out = tmp_path / "c.json"
    assert bench_main(["--contract", str(out), "--model", str(model), "--data", str(data),
                       "--contract-from", str(tmp_path / "earlier.json"), "--runs", "1", "--warmup", "0"]) == 0, capsys.readouterr().err
    table = json.loads(out.read_text())
    assert table["modes"]["openvino-bf16"]["measurement"] == "elsewhere_2026-12-01"
    assert table["modes"]["onnx-fp32"]["measurement"] != "elsewhere_2026-12-01"  # this run's figures win
    assert "dtd-bench --contract" in table["measurements"][table["precedence"][0]]["command"]


@pytest.mark.parametrize("argv, message", [
    (["--contract", "c.json", "--model", "MODEL"], "at least one --data"),
    (["--contract", "c.json", "--data", "DATA"], "needs --model"),
    (["--contract", "c.json", "--model", "MODEL", "--data", "DATA", "--backend", "openvino"], "no --backend"),
    (["--model", "MODEL", "--data", "DATA"], "go with --contract"),
    (["--contract", "c.json", "--model", "MODEL", "--data", "DATA", "--latency", "avx2=/nope/*.json"], "CLASS=GLOB"),
    (["--contract", "nofolder/c.json", "--model", "MODEL", "--data", "DATA"], "does not exist"),
])
def test_contract_arguments(tmp_path, capsys, monkeypatch, argv, message):
    model = write_model(tmp_path / "m.onnx")
    monkeypatch.chdir(tmp_path)
    argv = [str(model) if a == "MODEL" else str(tmp_path) if a == "DATA" else a for a in argv]
    code = bench_main(argv)
    err = capsys.readouterr().err
    assert code in (EXIT_CODES["usage"], EXIT_CODES["output"]) and message in err, err


def test_mode_names_are_one_per_mode_with_old_names_read():
    assert all(contract.mode_name(m) == m for m in contract.MODES)
    assert {contract.mode_name(k) for k in contract.LEGACY_RESULT_KEYS} <= set(contract.MODES)
    assert {contract.mode_name(k) for k in contract.LEGACY_LATENCY_MODES} <= set(contract.MODES)
    assert contract.mode_name("int8_static_all") == "onnx-int8-static-all"
    assert contract.mode_name("torch-fp32") is None
