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
