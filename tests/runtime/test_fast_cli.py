"""--precision fast on dtd-infer, dtd-bench and dtd-eval, and the contract table's generator."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dtd_runtime import fast
from dtd_runtime.cli import bench, eval as eval_cli, infer
from dtd_runtime.errors import EXIT_CODES
from tests.runtime.fast_fixtures import H, W, write_fp32, write_int8, write_table

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def setup(tmp_path, monkeypatch):
    monkeypatch.delenv("DTD_MODEL", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    model = write_fp32(tmp_path / "m.onnx")
    write_int8(tmp_path / "m.int8.onnx")
    rng = np.random.default_rng(0)
    data = tmp_path / "data"
    for i in range(2):  # cases at the network size, fx 100 px, baseline 0.5 m, GT disparity 3 px
        case = data / f"case{i}"
        case.mkdir(parents=True)
        img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        cv2.imwrite(str(case / "left.png"), img)
        cv2.imwrite(str(case / "right.png"), np.roll(img, -3, axis=1))
        (case / "calib.txt").write_text("cam0=[100 0 48; 0 100 24; 0 0 1]\ncam1=[100 0 48; 0 100 24; 0 0 1]\n"
                                        "doffs=0\nbaseline=500\n")
        cv2.imwrite(str(case / "disp_gt.png"), np.full((H, W), 3 * 256, np.uint16))
    return model, write_table(tmp_path / "contract.json"), data


def _argv(prog, model, contract, data, tmp_path):
    common = ["--model", str(model), "--precision", "fast", "--fast-contract", str(contract),
              "--cache-dir", str(tmp_path / "cache")]
    if prog == "dtd-infer":
        return infer.main, [str(data / "case0" / "left.png"), str(data / "case0" / "right.png"), *common,
                            "--out-dir", str(tmp_path / "out"), "--no-progress"]
    if prog == "dtd-bench":
        return bench.main, [*common, "--runs", "1", "--warmup", "0"]
    return eval_cli.main, ["--data", str(data), *common, "--no-progress"]


@pytest.mark.parametrize("prog", ["dtd-infer", "dtd-bench", "dtd-eval"])
def test_clis_accept_fast_and_say_the_choice(setup, tmp_path, capsys, prog):
    model, contract, data = setup
    main, argv = _argv(prog, model, contract, data, tmp_path)
    assert main(argv) == 0
    out, err = capsys.readouterr()
    choice = fast.resolve_fast(model, contract=contract)
    if prog == "dtd-bench":  # in the report: configuration, why, contract figures
        assert f"fast: mode {choice.mode} = {choice.label} on {choice.model}" in out
        assert f"contract (EPE <= +2%, bad-3 <= +0.5 points vs fp32): {choice.figures}" in out
    else:  # one line on stderr
        lines = [line for line in err.splitlines() if "precision fast" in line]
        assert lines == [f"{prog}: precision {choice.summary()}"]
    assert any((tmp_path / "cache").iterdir())  # --cache-dir reached the chosen backend


def test_eval_json_records_what_fast_chose(setup, tmp_path, capsys):
    model, contract, data = setup
    main, argv = _argv("dtd-eval", model, contract, data, tmp_path)
    out = tmp_path / "eval.json"
    assert main(argv + ["--json", str(out)]) == 0
    choice = fast.resolve_fast(model, contract=contract)
    runs = {m["method"]: m["run"] for m in json.loads(out.read_text())["methods"]}
    assert runs["m"]["fast"] == json.loads(json.dumps(choice.to_dict()))
    assert runs["m"]["model"] == choice.model and runs["m"]["precision"] == choice.precision
    from dtd_runtime.evaluation.evaluate import Method

    assert Method.sgm().describe() == {"model": None, "backend": "sgm", "precision": None, "threads": 2, "providers": None}
    assert "fast" not in Method.from_model(model).describe()


@pytest.mark.parametrize("prog", ["dtd-infer", "dtd-bench", "dtd-eval"])
@pytest.mark.parametrize("content,match", [
    ("{", "not valid JSON"), ('{"format": "x", "version": 1}', "format 'x' version 1"),
])
def test_clis_bad_contract_file_is_one_usage_line(setup, tmp_path, capsys, prog, content, match):
    model, _, data = setup
    bad = tmp_path / "bad.json"
    bad.write_text(content)
    main, argv = _argv(prog, model, bad, data, tmp_path)
    assert main(argv) == EXIT_CODES["usage"]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{prog}: error: fast contract {bad}: ") and match in err[0]


@pytest.mark.parametrize("prog,extra,match", [
    ("dtd-bench", ["--precision", "fp32", "--fast-contract", "c.json"], "--fast-contract goes with --precision fast"),
    ("dtd-bench", ["--save-choice"], "--save-choice goes with --precision fast"),
    ("dtd-infer", ["--precision", "fp32", "--fast-contract", "c.json"], "--fast-contract goes with --precision fast"),
    ("dtd-infer", ["--backend", "sgm", "--precision", "fast"], "--precision fast needs a model"),
    ("dtd-eval", ["--precision", "fast", "--providers", "cpu"], "give an explicit --precision with --providers"),
    ("dtd-eval", ["--precision", "fp32", "--fast-contract", "c.json"], "--fast-contract goes with --precision fast"),
])
def test_clis_refuse(setup, tmp_path, capsys, prog, extra, match):
    model, _, data = setup
    if prog == "dtd-bench":
        main, argv = bench.main, ["--model", str(model), *extra]
    elif prog == "dtd-infer":
        main, argv = infer.main, [str(data / "case0" / "left.png"), str(data / "case0" / "right.png"), *extra]
    else:
        main, argv = eval_cli.main, ["--data", str(data), "--model", str(model), *extra]
    assert main(argv) == EXIT_CODES["usage"]
    assert match in capsys.readouterr().err


def test_bench_json_and_saved_choice(setup, tmp_path, capsys):
    model, contract, _ = setup
    argv = ["--model", str(model), "--precision", "fast", "--fast-contract", str(contract), "--runs", "2",
            "--warmup", "0", "--json", str(tmp_path / "r.json"), "--save-choice"]
    assert bench.main(argv) == 0
    assert f"wrote {tmp_path / 'm.fast.json'}" in capsys.readouterr().out
    report = json.loads((tmp_path / "r.json").read_text())
    choice = fast.resolve_fast(model, contract=contract)
    assert report["fast"] == json.loads(json.dumps(choice.to_dict()))
    assert (report["backend"], report["precision"]) == (choice.backend, choice.model_precision)
    saved = json.loads((tmp_path / "m.fast.json").read_text())
    assert saved["fast"] == report["fast"] and saved["latency"]["predict"]["runs"] == 2
    assert saved["machine"]["slug"]
    assert bench.main([*argv[:-1], "--save-choice", str(tmp_path / "nope" / "x.json")]) == EXIT_CODES["output"]


# ------------------------------------------------------------------ the generator (dtd_runtime.bench.contract)

def _result(machine: str, bf16_epe: float, keys=("fp32", "int8_dynamic_encoder", "openvino_fp32", "openvino_bf16")):
    def task(epe_rel, bad3):
        return {"mean": {"epe_px": 3.6 * (1 + epe_rel), "bad3_pct": 34.7 + bad3, "bad1_pct": 70.0},
                "change_vs_fp32": {"epe_relative": epe_rel, "bad3_points": bad3, "epe_px": 3.6 * epe_rel}}

    models = {}
    for key in keys:
        rel = {"fp32": 0.0, "int8_dynamic_encoder": 0.0005, "openvino_fp32": 0.0, "openvino_bf16": bf16_epe}[key]
        m = {"task": {"/x/heldback96": task(rel, 0.1), "/y/stereo": task(rel / 2, 0.0)}, "deviation": {"mean_abs_px": rel}}
        if key == "fp32":
            m = {"task": {k: {"mean": v["mean"]} for k, v in m["task"].items()}}
        models[key] = m
    models["noise_0.5"] = {"deviation": {"mean_abs_px": 0.003}, "task": {"/x/heldback96": task(0.00003, 0.01)}}
    return {"machine": machine, "date": "2026-12-17T12:00:00+00:00", "weights": "standin (test)", "input": "96x160",
            "command": "python -m benchmarks.standin.int8_deviation --test", "models": models}


def _latency(tmp_path, p50s: dict) -> list[str]:
    files = []
    tmp_path.mkdir(exist_ok=True)
    for backend, p50 in p50s.items():
        f = tmp_path / f"latency_{backend}.json"
        f.write_text(json.dumps({"backend": backend, "p50": p50, "machine": {"cpu": "Test CPU", "date": "2026-12-17"},
                                 "input": "1x3x192x320"}))
        files.append(str(f))
    return files


def _latency_runs(tmp_path, runs: list[dict]) -> list[str]:
    """Per-run latency files (benchmarks/latency.py's newer format: one file, every mode under "modes")."""
    files = []
    for i, ratios in enumerate(runs):
        f = tmp_path / f"latency_run-{i}.json"
        f.write_text(json.dumps({"machine": {"cpu": "AMD (test)", "date": "2026-12-17"}, "input": "1x3x192x320",
                                 "modes": {m: {"p50": 10.0 * (i + 1) * r, "ratio_to_ort_fp32": r}
                                           for m, r in ratios.items()}}))
        files.append(str(f))
    return files


@pytest.mark.parametrize("runs,order", [
    # run 1 is twice as slow throughout (drift): the ratios within each run decide, not the raw p50s
    ([{"ort-fp32": 1.0, "ov-fp32": 0.70, "ort-int8-mha": 0.66, "ort-fp32-mha": 0.9},
      {"ort-fp32": 1.0, "ov-fp32": 0.64, "ort-int8-mha": 0.68, "ort-fp32-mha": 0.9},
      {"ort-fp32": 1.0, "ov-fp32": 0.65, "ort-int8-mha": 0.67, "ort-fp32-mha": 0.9}],
     ("openvino-fp32", "onnx-int8", "onnx-fp32")),
    ([{"ort-fp32": 1.0, "ov-fp32": 0.70, "ort-int8-mha": 0.66}], ("onnx-int8", "openvino-fp32", "onnx-fp32")),
])
def test_generator_orders_per_run_latency_files_by_their_ratios(tmp_path, runs, order):
    from dtd_runtime.bench.contract import build_contract

    t = build_contract([("r.json", _result("amd", 0.0))], {"avx2": _latency_runs(tmp_path, runs)})
    avx2 = fast.parse_contract_table(json.loads(json.dumps(t))).speed_orders["avx2"]
    assert avx2.modes == order and avx2.basis == "measured" and "ratio to ORT fp32" in avx2.source


@pytest.mark.parametrize("bf16_epe,bf16_passes", [(0.021, False), (0.019, True)])
def test_generator_writes_a_table_the_resolver_reads(tmp_path, bf16_epe, bf16_passes):
    from dtd_runtime.bench.contract import build_contract

    new = _result("amd-epyc-2c", 0.0, keys=("fp32", "int8_dynamic_encoder", "openvino_fp32"))
    old = _result("intel-xeon-2c", bf16_epe)
    latency = {"amx": _latency(tmp_path, {"ov-bf16": 0.7, "ort-int8-mha": 1.9, "ov-fp32": 2.3, "ort-fp32-mha": 2.5}),
               "avx2": _latency(tmp_path / "avx2", {"ov-fp32": 2.0, "ort-int8-mha": 2.2})}
    t = build_contract([("new.json", new), ("old.json", old)], latency)
    parsed = fast.parse_contract_table(json.loads(json.dumps(t)), "gen.json")
    assert t["precedence"] == ["amd-epyc-2c_2026-12-17", "intel-xeon-2c_2026-12-17"]
    assert parsed.modes["onnx-int8"].measurement == "amd-epyc-2c_2026-12-17"  # the first file wins
    assert parsed.modes["openvino-bf16"].measurement == "intel-xeon-2c_2026-12-17"  # only the older one has it
    assert parsed.modes["openvino-bf16"].passes is bf16_passes
    assert parsed.modes["onnx-int8"].quantization == {"mode": "dynamic", "scope": "encoder"}
    assert set(parsed.task_sets) == {"held-back", "real"}
    assert t["measurements"]["amd-epyc-2c_2026-12-17"]["noise_floor"]["deviation_px"] == 0.003
    amx, avx2 = parsed.speed_orders["amx"], parsed.speed_orders["avx2"]
    assert amx.modes == ("openvino-bf16", "onnx-int8", "openvino-fp32", "onnx-fp32") and amx.basis == "measured"
    assert avx2.modes == ("openvino-fp32", "onnx-int8", "onnx-fp32")  # the reference appended
    assert parsed.speed_orders["vnni"].basis == "assumed" and parsed.speed_orders["vnni"].modes == avx2.modes


def test_generator_knows_nncf_int8_with_bf16(tmp_path):
    """Variant nncf:openvino-bf16 becomes mode openvino-nncf-int8-bf16 (the NNCF file, bf16 hint, native bf16
    needed), and latency.py's ov-int8-bf16 places it in the speed order."""
    from dtd_runtime.bench.contract import build_contract

    r = _result("amd-epyc-2c", 0.0, keys=("fp32", "openvino_fp32"))
    r["models"]["nncf_openvino-bf16"] = {**r["models"]["openvino_fp32"],
                                         "quantization": {"mode": "static", "tool": "nncf 3.4.0 (test)"}}
    latency = {"avx512-bf16": _latency(tmp_path, {"ov-int8-bf16": 0.3, "ov-fp32": 2.0, "ort-fp32-mha": 2.3})}
    parsed = fast.parse_contract_table(json.loads(json.dumps(build_contract([("r.json", r)], latency))))
    mode = parsed.modes["openvino-nncf-int8-bf16"]
    assert (mode.backend, mode.precision, mode.model_file, mode.needs) == ("openvino", "bf16", "nncf-int8", ("native_bf16",))
    assert mode.quantization == {"mode": "static", "tool": "nncf 3.4.0 (test)"} and mode.passes
    assert parsed.speed_orders["avx512-bf16"].modes == ("openvino-nncf-int8-bf16", "openvino-fp32", "onnx-fp32")


def test_shipped_table_is_what_the_generator_makes_of_its_sources():
    """dtd_runtime/fast/fast_contract.json is not hand-edited: regenerated from the files it names, it is the same."""
    from benchmarks.standin.int8_deviation import STANDIN_NOTE
    from dtd_runtime.bench.contract import build_contract

    shipped = json.loads(fast.DEFAULT_CONTRACT.read_text())
    results = [(shipped["measurements"][m]["file"], json.loads((REPO / shipped["measurements"][m]["file"]).read_text()))
               for m in shipped["precedence"]]
    latency = {cls: [str(REPO / f) for f in o["files"]] for cls, o in shipped["speed_order"].items() if "files" in o}
    regenerated = json.loads(json.dumps(build_contract(results, latency, note=STANDIN_NOTE), sort_keys=True))
    assert regenerated == shipped
