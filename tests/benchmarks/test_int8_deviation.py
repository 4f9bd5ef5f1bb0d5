"""benchmarks/standin/int8_deviation.py: the contract's task figures are what the runtime's evaluation measures."""

from __future__ import annotations

import numpy as np
import pytest

from dtd_testing.onnx_tiny import export_tiny_model


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from export.synthetic import SyntheticStereo, write_cases

    folder = tmp_path_factory.mktemp("deviation")
    model = export_tiny_model(folder, height=64, width=96)
    # 96x160 pairs for a 64x96 model: the runtime's resize and the disparity's rescaling both matter
    write_cases(folder / "cases", SyntheticStereo(2, 96, 160, seed=3, max_disp=10.0, quantize=True), 100.0, 0.5)
    return model, folder / "cases"


def test_task_errors_equal_the_evaluation_of_the_same_model(tiny):
    """fp32 on onnxruntime both ways: the same EPE, bad-1, bad-3 per case as dtd-eval's evaluate()."""
    from benchmarks.standin.int8_deviation import load_gt_cases, task_errors
    from dtd_runtime.evaluation.evaluate import Method, evaluate
    from export.onnx_export import ort_session

    model, cases = tiny
    loaded = load_gt_cases(cases, 64, 96)
    assert [c[1].shape for c in loaded] == [(1, 3, 64, 96)] * 2 and {c[4] for c in loaded} == {(160, 96)}
    mine = task_errors(ort_session(model, 1), loaded)
    report = evaluate([Method.from_model(model, threads=1, name="m")], cases).report
    theirs = report.methods[0].disparity
    assert len(mine["per_case"]) == report.methods[0].disparity_images == 2
    for key, ours in (("epe", "epe_px"), ("bad1", "bad1_pct"), ("bad3", "bad3_pct")):
        assert mine["mean"][ours] == pytest.approx(theirs[key], rel=1e-6, abs=1e-9), key


@pytest.mark.parametrize("value", [0.0, 2.5])
def test_task_errors_of_a_constant_disparity(tiny, value):
    """A session that outputs one disparity everywhere (network px): EPE is the mean over cases of
    |GT - value scaled to the GT width|, by hand; 0 is invalid and counts as 0."""
    from benchmarks.standin.int8_deviation import load_gt_cases, task_errors

    _, cases = tiny
    loaded = load_gt_cases(cases, 64, 96)

    class Constant:
        def run(self, names, feeds):
            return [np.full((1, 1, 64, 96), value, np.float32), np.ones((1, 1, 64, 96), np.float32)]

    got = task_errors(Constant(), loaded)
    want = []
    for _, _, _, gt, (w, _) in loaded:
        valid = np.isfinite(gt) & (gt > 0)
        pred = value * w / 96 * gt.shape[1] / w  # network px -> image px -> GT px
        want.append(np.abs(gt[valid] - pred).mean())
    assert got["mean"]["epe_px"] == pytest.approx(float(np.mean(want)), rel=1e-5)


@pytest.mark.parametrize("spec,scope,options,key", [
    ("dynamic:encoder", "encoder", {}, "int8_dynamic_encoder"),  # the contract's onnx-int8, as before
    ("dynamic:all", "all", {}, "int8_dynamic_all"),
    ("static:mlp", "mlp", {}, "int8_static_mlp"),
    ("dynamic:encoder+rr", "encoder", {"reduce_range": True}, "onnx-int8-rr"),
    ("dynamic:encoder+pc+rr", "encoder", {"reduce_range": True, "per_channel": True}, "onnx-int8-rr-pc"),
    ("dynamic:encoder+u8", "encoder", {"weight_type": "u8"}, "onnx-int8-u8"),
    ("dynamic:encoder-late+rr", "encoder-late", {"reduce_range": True}, "onnx-int8-late-rr"),
    ("dynamic:mlp+rr", "mlp", {"reduce_range": True}, "onnx-int8-mlp-rr"),
    ("dynamic:mlp", "mlp", {}, "onnx-int8-mlp"),
    ("dynamic:all+rr+pc+u8", "all", {"reduce_range": True, "per_channel": True, "weight_type": "u8"},
     "onnx-int8-dynamic-all-rr-pc-u8"),
])
def test_a_variant_names_its_scope_and_options(spec, scope, options, key):
    from benchmarks.standin.int8_deviation import parse_variant
    from dtd_runtime.bench.contract import mode_entry, mode_name

    v = parse_variant(*spec.split(":"))
    assert (v.scope, v.options, v.key) == (scope, options, key)
    entry = mode_entry(v.key)
    assert entry["name"] == mode_name(v.key) == {"int8_dynamic_encoder": "onnx-int8", "int8_dynamic_all":
                                                 "onnx-int8-dynamic-all", "int8_static_mlp": "onnx-int8-static-mlp"
                                                 }.get(key, key)
    assert (entry["backend"], entry["precision"], entry["model_file"]) == ("onnx", "fp32", "int8")


def test_every_scope_has_a_tag():
    from benchmarks.standin.int8_deviation import SCOPE_TAGS
    from export.quantize import SCOPES

    assert set(SCOPE_TAGS) == set(SCOPES) and len(set(SCOPE_TAGS.values())) == len(SCOPES)


@pytest.mark.parametrize("spec,match", [
    ("dynamic:late", "scope 'late'"),
    ("dynamic:encoder+r8", "option 'r8' unknown or repeated"),
    ("dynamic:encoder+rr+pc+rr", "option 'rr' unknown or repeated"),
    ("static:encoder+rr", r"\+rr is an option of dynamic int8 only"),
    ("quantized:encoder", "mode 'quantized'"),
])
def test_a_bad_variant_is_a_usage_error(spec, match):
    from benchmarks.standin.int8_deviation import parse_variant
    from dtd_runtime.errors import UsageError

    with pytest.raises(UsageError, match=match):
        parse_variant(*spec.split(":"))


def test_bad_variants_stop_before_anything_runs(tmp_path, capsys):
    from benchmarks.standin.int8_deviation import main

    for variants, match in (("dynamic:encoder+xx", "option 'xx'"), ("dynamic:encoder+rr+pc,dynamic:encoder+pc+rr",
                                                                     "names one int8 variant twice")):
        with pytest.raises(SystemExit) as exc:
            main(["--fp32", str(tmp_path / "none.onnx"), "--variants", variants])
        assert exc.value.code == 2 and match in capsys.readouterr().err


def test_the_variants_are_measured_and_written_into_the_contract(tiny, tmp_path):
    """int8_deviation on the tiny model with option variants: each quantized by export.quantize, measured
    (deviation, task errors) under its own results key, and in the table as its own int8 mode whose
    quantization entry takes its own file and none of the others; a latency file names the modes."""
    import json

    from benchmarks.standin.int8_deviation import main
    from dtd_runtime.fast import load_contract, quantization_matches
    from dtd_runtime.model.contract import parse_contract
    from export.onnx_export import read_metadata

    model, cases = tiny
    latency = tmp_path / "latency_test.json"
    latency.write_text(json.dumps({"machine": "test", "input": "64x96", "modes": {
        "onnx-fp32": {"p50": 1.0, "ratio_to_ort_fp32": 1.0}, "onnx-int8": {"p50": 0.7, "ratio_to_ort_fp32": 0.7},
        "onnx-int8-rr-pc": {"p50": 0.6, "ratio_to_ort_fp32": 0.6}, "onnx-int8-mlp-rr": {"p50": 0.8, "ratio_to_ort_fp32": 0.8}}}))
    keep, results, table = tmp_path / "keep", tmp_path / "results.json", tmp_path / "contract.json"
    assert main(["--fp32", str(model), "--size", "64", "96", "--stereo", str(cases), "--task-data", str(cases),
                 "--variants", "dynamic:encoder,dynamic:encoder+rr+pc,dynamic:mlp+rr", "--timing-runs", "0",
                 "--keep", str(keep), "--out", str(results), "--write-contract", str(table),
                 "--latency", f"avx2={latency}"]) == 0
    models = json.loads(results.read_text())["models"]
    assert {k: models[k]["quantization"] for k in models if k != "fp32"} == {
        "int8_dynamic_encoder": {"mode": "dynamic", "scope": "encoder"},
        "onnx-int8-rr-pc": {"mode": "dynamic", "scope": "encoder", "reduce_range": "true", "per_channel": "true"},
        "onnx-int8-mlp-rr": {"mode": "dynamic", "scope": "mlp", "reduce_range": "true"}}
    assert all(models[k]["deviation"]["pairs"] == 2 and str(cases) in models[k]["task"] for k in models if k != "fp32")
    contract = load_contract(table)
    files = {"onnx-int8": keep / "dtd_int8_dynamic_encoder.onnx", "onnx-int8-rr-pc": keep / "dtd_onnx-int8-rr-pc.onnx",
             "onnx-int8-mlp-rr": keep / "dtd_onnx-int8-mlp-rr.onnx"}
    assert set(contract.modes) == {"onnx-fp32", *files}
    assert contract.speed_orders["avx2"].modes == ("onnx-int8-rr-pc", "onnx-int8", "onnx-int8-mlp-rr", "onnx-fp32")
    for name, path in files.items():
        mode = contract.modes[name]
        assert (mode.backend, mode.precision, mode.model_file, mode.quantization) == (
            "onnx", "fp32", "int8", models[{"onnx-int8": "int8_dynamic_encoder"}.get(name, name)]["quantization"])
        taken = [f for f, p in files.items()
                 if quantization_matches(parse_contract(read_metadata(p)).quantization_deviation, mode.quantization)]
        assert taken == [name]
