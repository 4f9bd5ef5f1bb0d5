"""dtd-eval end to end: authors' format, a folder of cases with --pred, SGM, outputs and errors."""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import pytest

from dtd_runtime.cli.eval import main
from dtd_runtime.errors import EXIT_CODES, UsageError
from dtd_runtime.evaluation.metrics import DISPARITY_METRIC_NAMES, METRIC_NAMES
from tests.fixtures import require_fixture


def _case(root, name, depth, calib=True):
    folder = root / name
    folder.mkdir(parents=True)
    img = np.random.default_rng(len(name)).integers(0, 255, (*depth.shape, 3), dtype=np.uint8)
    cv2.imwrite(str(folder / "left.png"), img)
    cv2.imwrite(str(folder / "right.png"), img)
    if calib:  # fx = 100 px, baseline = 0.5 m: disparity = 50 / depth
        (folder / "calib.txt").write_text("cam0=[100 0 32; 0 100 24; 0 0 1]\ncam1=[100 0 32; 0 100 24; 0 0 1]\ndoffs=0\nbaseline=500\n")
        disp = np.where(depth > 0, 50.0 / np.maximum(depth, 1e-9), 0)
        cv2.imwrite(str(folder / "disp_gt.png"), np.round(disp * 256).astype(np.uint16))
    else:
        np.save(folder / "depth_gt.npy", depth.astype(np.float32))


@pytest.fixture()
def dataset(tmp_path):
    data, preds_good, preds_bad = tmp_path / "data", tmp_path / "good", tmp_path / "noisy"
    preds_good.mkdir()
    preds_bad.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        depth = rng.uniform(2, 45, (48, 64))
        _case(data, f"case{i}", depth, calib=i != 2)
        np.save(preds_good / f"case{i}_depth.npy", depth.astype(np.float32))
        np.save(preds_bad / f"case{i}_depth.npy", (depth * rng.uniform(0.8, 1.25, depth.shape)).astype(np.float32))
    (data / "case_nogt").mkdir()
    cv2.imwrite(str(data / "case_nogt" / "left.png"), np.zeros((8, 8), np.uint8))
    cv2.imwrite(str(data / "case_nogt" / "right.png"), np.zeros((8, 8), np.uint8))
    return data, preds_good, preds_bad


def test_pred_folders_table_json_csv_plot(dataset, tmp_path, capsys):
    data, good, noisy = dataset
    out_json, out_csv, out_png = tmp_path / "r.json", tmp_path / "r.csv", tmp_path / "r.png"
    code = main(["--data", str(data), "--pred", str(good), "--pred", str(noisy), "--json", str(out_json),
                 "--csv", str(out_csv), "--plot", str(out_png)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    rows = [line.split()[:2] for line in captured.out.splitlines() if line[:2] in ("U ", "W ")]
    assert rows == [["U", "good"], ["U", "noisy"], ["W", "good"], ["W", "noisy"]]
    assert "case_nogt" in captured.err and "skipped: 1" in captured.out
    report = json.loads(out_json.read_text())
    assert report["images"] == 3 and [s["image"] for s in report["skipped"]] == ["case_nogt"]
    good_m, noisy_m = report["methods"]
    assert good_m["unweighted"]["abs_rel"] < 2e-3  # GT quantised to 1/256 px
    assert good_m["unweighted"]["a1"] == 1.0
    assert 0.01 < noisy_m["unweighted"]["abs_rel"] < 0.2
    assert set(good_m["weighted_by_aggregation"]) == {"dataset-bins", "per-image"}
    assert sum(report["gt_histogram"]) == 3 * 48 * 64
    assert out_csv.read_text().splitlines()[0].split(",")[4:] == [*METRIC_NAMES, *DISPARITY_METRIC_NAMES]
    img = cv2.imread(str(out_png))
    assert img is not None and img.shape[0] > 200


def test_authors_format_matches_reference(reference_dir, tmp_path, capsys):
    ref = np.load(require_fixture(reference_dir / "metrics_reference.npz", "metrics reference"))
    np.save(tmp_path / "preds.npy", ref["pred_disps"])
    np.save(tmp_path / "gt.npy", ref["gt_depths"])
    out = tmp_path / "r.json"
    assert main(["--pred", str(tmp_path / "preds.npy"), "--gt", str(tmp_path / "gt.npy"), "--json", str(out)]) == 0
    m = json.loads(out.read_text())["methods"][0]
    np.testing.assert_allclose([m["unweighted"][k] for k in METRIC_NAMES], ref["unweighted"], rtol=1e-6)
    np.testing.assert_allclose([m["weighted"][k] for k in METRIC_NAMES], ref["weighted"], rtol=1e-6)


@pytest.mark.parametrize("argv, code, message", [
    (["--max-depth", "0.0001"], "usage", "max_depth must be greater"),
    (["--bins", "0"], "usage", "bins must be an integer >= 1"),
    (["--min-depth", "5", "--max-depth", "5"], "usage", "max_depth must be greater"),
    (["--aggregation", "median"], "usage", "invalid choice"),
    (["--bogus"], "usage", "unrecognized arguments"),
])
def test_bad_arguments(dataset, argv, code, message, capsys):
    data, good, _ = dataset
    assert main(["--data", str(data), "--pred", str(good), *argv]) == EXIT_CODES[code]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0]


def test_count_mismatch_and_missing_inputs(tmp_path, capsys):
    np.save(tmp_path / "p.npy", np.ones((3, 8, 8), np.float32))
    np.save(tmp_path / "g.npy", np.ones((2, 16, 16), np.float32))
    assert main(["--pred", str(tmp_path / "p.npy"), "--gt", str(tmp_path / "g.npy")]) == EXIT_CODES["input"]
    assert "3 predictions but 2 GT" in capsys.readouterr().err
    assert main(["--pred", str(tmp_path / "p.npy")]) == EXIT_CODES["usage"]
    assert main([]) == EXIT_CODES["usage"]
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    assert main(["--pred", str(tmp_path / "bad.npy"), "--gt", str(tmp_path / "g.npy")]) == EXIT_CODES["input"]


def test_missing_prediction_and_unknown_gt_encoding_skip_the_case(dataset, capsys):
    data, good, _ = dataset
    (good / "case1_depth.npy").unlink()
    (data / "case0" / "manifest.json").write_text(json.dumps({"ground_truth": {"format": "exr_half"},
                                                             "calibration": {"fx_px": 1.0, "baseline_m": 1.0},
                                                             "files": {"gt": {"file": "disp_gt.png"}}}))
    assert main(["--data", str(data), "--pred", str(good)]) == 0
    captured = capsys.readouterr()
    assert "case0" in captured.err and "unknown GT encoding" in captured.err
    assert "case1" in captured.err and "no prediction" in captured.err
    assert "skipped: 3" in captured.out


def test_all_cases_bad_is_an_input_error(tmp_path, capsys):
    (tmp_path / "a").mkdir()
    cv2.imwrite(str(tmp_path / "a" / "left.png"), np.zeros((8, 8), np.uint8))
    cv2.imwrite(str(tmp_path / "a" / "right.png"), np.zeros((8, 8), np.uint8))
    assert main(["--data", str(tmp_path), "--backend", "sgm"]) == EXIT_CODES["input"]
    assert "no usable evaluation case" in capsys.readouterr().err


def test_sgm_and_pred_share_one_pass(tmp_path, capsys):
    pytest.importorskip("dtd_runtime.stereo")
    rng = np.random.default_rng(3)
    data = tmp_path / "data"
    folder = data / "shifted"
    folder.mkdir(parents=True)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (96, 400), dtype=np.uint8), (3, 3), 0)
    shift = 8  # right image = left shifted by 8 px: disparity 8 everywhere (away from the border)
    left, right = texture[:, :360], texture[:, shift:shift + 360]  # right[x - 8] == left[x]
    cv2.imwrite(str(folder / "left.png"), left)
    cv2.imwrite(str(folder / "right.png"), right)
    (folder / "calib.txt").write_text("cam0=[100 0 180; 0 100 48; 0 0 1]\ncam1=[100 0 180; 0 100 48; 0 0 1]\ndoffs=0\nbaseline=500\n")
    gt = np.full((96, 360), shift * 256, np.uint16)
    gt[:, :140] = 0  # no GT left of the matcher's search range (128 px)
    gt[:, -8:] = 0
    cv2.imwrite(str(folder / "disp_gt.png"), gt)
    preds = tmp_path / "preds"
    preds.mkdir()
    np.save(preds / "shifted_disparity.npy", np.full((96, 360), float(shift), np.float32))
    out = tmp_path / "r.json"
    assert main(["--data", str(data), "--backend", "sgm", "--pred", str(preds), "--json", str(out)]) == 0, capsys.readouterr().err
    methods = {m["method"]: m for m in json.loads(out.read_text())["methods"]}
    assert methods["preds"]["unweighted"]["abs_rel"] < 1e-6
    assert methods["sgm"]["coverage"] > 0.8
    assert methods["sgm"]["unweighted"]["a1"] > 0.8


def test_disparity_metrics_by_hand_and_na_for_depth_gt(dataset, tmp_path, capsys):
    data, good, noisy = dataset  # case0, case1: disparity GT (fx 100 px, B 0.5 m); case2: depth GT only
    out_json, out_csv = tmp_path / "r.json", tmp_path / "r.csv"
    assert main(["--data", str(data), "--pred", str(good), "--pred", str(noisy), "--json", str(out_json), "--csv", str(out_csv)]) == 0
    table = capsys.readouterr().out
    report = json.loads(out_json.read_text())
    expected = []
    for i in range(2):  # by hand: predicted depth -> 50 / depth px, against the 1/256-quantised GT disparity
        gt = cv2.imread(str(data / f"case{i}" / "disp_gt.png"), cv2.IMREAD_UNCHANGED) / 256.0
        err = np.abs(50.0 / np.load(noisy / f"case{i}_depth.npy").astype(np.float64) - gt)
        expected.append([err.mean(), 100 * np.mean(err > 1), 100 * np.mean(err > 3)])
    good_m, noisy_m = report["methods"]
    assert good_m["disparity_images"] == noisy_m["disparity_images"] == 2
    assert good_m["disparity"]["epe"] < 1 / 512 + 1e-6 and good_m["disparity"]["bad1"] == 0
    np.testing.assert_allclose([noisy_m["disparity"][k] for k in DISPARITY_METRIC_NAMES], np.mean(expected, axis=0), rtol=1e-5)
    assert [k for k in report["methods"][1]["per_image"][0] if k in DISPARITY_METRIC_NAMES] == list(DISPARITY_METRIC_NAMES)
    assert "EPE" in table and "2 of 3 images with a disparity GT" in table
    rows = {tuple(r.split(",")[:2]): r.split(",") for r in out_csv.read_text().splitlines()}
    assert float(rows[("noisy", "U")][-3]) == pytest.approx(noisy_m["disparity"]["epe"], rel=1e-8)
    assert rows[("noisy", "W")][-3:] == ["", "", ""]

    depth_only = tmp_path / "depth_only"
    depth_only.mkdir()
    (data / "case2").rename(depth_only / "case2")
    assert main(["--data", str(depth_only), "--pred", str(good), "--json", str(out_json), "--csv", str(out_csv)]) == 0
    u_row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("U "))
    assert u_row.split()[-3:] == ["n/a", "n/a", "n/a"]
    m = json.loads(out_json.read_text())["methods"][0]
    assert m["disparity"] is None and m["disparity_images"] == 0
    assert out_csv.read_text().splitlines()[1].split(",")[-3:] == ["", "", ""]


def test_disparity_prediction_at_half_width_is_rescaled(tmp_path, capsys):
    folder = tmp_path / "data" / "flat"
    folder.mkdir(parents=True)
    img = np.random.default_rng(5).integers(0, 255, (40, 64), dtype=np.uint8)
    cv2.imwrite(str(folder / "left.png"), img)
    cv2.imwrite(str(folder / "right.png"), img)
    (folder / "calib.txt").write_text("cam0=[100 0 32; 0 100 20; 0 0 1]\ncam1=[100 0 32; 0 100 20; 0 0 1]\ndoffs=0\nbaseline=500\n")
    cv2.imwrite(str(folder / "disp_gt.png"), np.full((40, 64), 10 * 256, np.uint16))
    preds = tmp_path / "preds"
    preds.mkdir()
    half = np.full((20, 32), 5.0, np.float32)  # 5 px at half width = 10 px at the GT width
    half[:, :4] = 0  # invalid: scored as disparity 0, 10 px off (and bilinear mixes one column)
    np.save(preds / "flat_disparity.npy", half)
    out = tmp_path / "r.json"
    assert main(["--data", str(tmp_path / "data"), "--pred", str(preds), "--json", str(out)]) == 0, capsys.readouterr().err
    m = json.loads(out.read_text())["methods"][0]
    gt_width_pred = cv2.resize(half, (64, 40), interpolation=cv2.INTER_LINEAR) * 2.0
    err = np.abs(gt_width_pred - 10.0)
    assert m["disparity"]["epe"] == pytest.approx(err.mean(), rel=1e-5)
    assert m["disparity"]["bad3"] == pytest.approx(100 * np.mean(err > 3), rel=1e-9)


def test_plot_without_matplotlib_is_a_usage_error_naming_the_extra(dataset, tmp_path, capsys, monkeypatch):
    data, good, _ = dataset
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
    out_json = tmp_path / "r.json"
    code = main(["--data", str(data), "--pred", str(good), "--json", str(out_json), "--plot", str(tmp_path / "r.png")])
    captured = capsys.readouterr()
    assert code == EXIT_CODES["usage"]
    assert 'pip install "dtd-runtime[plot]"' in captured.err and "Traceback" not in captured.err
    assert captured.out == "" and not out_json.exists()  # refused before evaluating, nothing written


def test_evaluate_from_python_matches_the_cli(dataset, tmp_path, capsys):
    from dtd_runtime.evaluation.evaluate import Method, evaluate
    from dtd_runtime.evaluation.reporting import format_table, render_plot, report_dict

    data, good, noisy = dataset
    result = evaluate([Method.from_predictions(good), Method.from_predictions(noisy)], data, aggregation="per-image")
    from dtd_runtime.evaluation import EvaluationReport, EvaluationResult, EvaluationRun

    assert isinstance(result, EvaluationRun) and EvaluationResult is EvaluationRun  # the former name still imports
    assert all(isinstance(r, EvaluationReport) for r in (result.report, result.other))  # one per aggregation
    assert [m.method for m in result.report.methods] == ["good", "noisy"]
    assert result.report.aggregation == "per-image" and result.other.aggregation == "dataset-bins"
    out = tmp_path / "r.json"
    assert main(["--data", str(data), "--pred", str(good), "--pred", str(noisy), "--aggregation", "per-image", "--json", str(out)]) == 0
    assert json.loads(out.read_text()) == json.loads(json.dumps(report_dict(result.report, result.other, result.runs)))
    assert format_table(result.report) in capsys.readouterr().out
    assert render_plot(result.report)[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(UsageError, match="nothing to evaluate"):
        evaluate([], data)
    for bad in ({}, {"backend": "sgm", "predictions": good}, {"model": "m.onnx", "predictions": good}):
        with pytest.raises(UsageError, match="exactly one"):
            Method("x", **bad)
