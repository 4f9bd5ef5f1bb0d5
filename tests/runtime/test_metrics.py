"""Metrics: parity with the authors' evaluation, hand-computed cases, properties, bad input."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st
from hypothesis.extra.numpy import arrays

from dtd_runtime.errors import InputError, UsageError
from dtd_runtime.evaluation.metrics import (
    DISPARITY_METRIC_NAMES,
    METRIC_NAMES,
    DepthEvaluator,
    EvalSettings,
    aggregate,
    authors_disparity_to_depth,
    compute_errors,
    disparity_at,
    disparity_errors,
    evaluate_authors,
    fill_invalid,
    score_disparity,
    score_image,
)
from dtd_runtime.io.image import resize_bilinear
from tests.fixtures import require_fixture

REL = 1e-6


@pytest.fixture(scope="module")
def ref(reference_dir):
    return dict(np.load(require_fixture(reference_dir / "metrics_reference.npz", "metrics reference")))


def _vec(d: dict) -> np.ndarray:
    return np.array([d[k] for k in METRIC_NAMES])


# ----------------------------------------------------------------- parity with the authors' code


def test_parity_unweighted_weighted_per_image_and_bins(ref):
    assert float(ref["scale_factor"]) == pytest.approx(23.998)
    report = evaluate_authors(ref["pred_disps"], ref["gt_depths"], EvalSettings(float(ref["min_depth"]), float(ref["max_depth"]), 10))
    m = report.methods[0]
    np.testing.assert_allclose(_vec(m.unweighted), ref["unweighted"], rtol=REL)
    np.testing.assert_allclose(_vec(m.weighted), ref["weighted"], rtol=REL)
    np.testing.assert_allclose([_vec(v) for _, v in m.per_image], ref["per_image"], rtol=REL)
    np.testing.assert_allclose([_vec(m.bin_means[b]) for b in range(10)], ref["bin_means"], rtol=REL)
    np.testing.assert_array_equal(report.gt_histogram, ref["bin_counts"].sum(axis=0))
    np.testing.assert_allclose(report.settings.bin_edges, ref["bin_edges"])
    assert m.empty_bins == ()


def test_parity_bin_metrics_per_image(ref):
    s = EvalSettings()
    for i in range(ref["gt_depths"].shape[0]):
        gt = ref["gt_depths"][i]
        scores = score_image(gt, authors_disparity_to_depth(ref["pred_disps"][i], gt.shape), s)
        np.testing.assert_array_equal(scores.bin_counts, ref["bin_counts"][i])
        full = scores.bin_counts > 0
        np.testing.assert_array_equal(full, ref["bin_metrics"][i, :, 0] != 999)  # 999 marks empty bins
        np.testing.assert_allclose(scores.bin_metrics[full], ref["bin_metrics"][i][full], rtol=REL)


def test_per_image_aggregation_matches_the_paper_formula_on_reference(ref):
    report = evaluate_authors(ref["pred_disps"], ref["gt_depths"], aggregation="per-image")
    bm = ref["bin_metrics"]
    expected = np.mean([bm[i][bm[i, :, 0] != 999].mean(axis=0) for i in range(bm.shape[0])], axis=0)
    np.testing.assert_allclose(_vec(report.methods[0].weighted), expected, rtol=REL)


@pytest.mark.parametrize("shape", [(820, 1280), (100, 77), (192, 320), (375, 1242), (7, 3)])
def test_resize_matches_opencv_bilinear(shape):
    src = np.random.default_rng(1).uniform(0.5, 80, (192, 320)).astype(np.float32)
    expected = cv2.resize(src, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
    # OpenCV interpolates in float32: agreement to float32 rounding of the neighbours (~1e-7 x 80)
    np.testing.assert_allclose(resize_bilinear(src, shape), expected, rtol=1e-6, atol=1e-7 * 80 * 4)


# ----------------------------------------------------------------- hand-computed values


def test_compute_errors_by_hand():
    gt, pred = np.array([1.0, 2.0, 4.0]), np.array([2.0, 2.0, 2.0])
    ln2 = math.log(2)
    expected = [
        (1 + 0 + 0.5) / 3,  # abs_rel: |1-2|/1, 0, |4-2|/4
        (1 + 0 + 1) / 3,  # sq_rel: 1/1, 0, 4/4
        math.sqrt(5 / 3),  # rmse
        ln2 * math.sqrt(2 / 3),  # rmse_log
        1 / 3, 1 / 3, 1 / 3,  # max ratio 2, 1, 2: only the middle one is below 1.25**3 = 1.95
    ]
    np.testing.assert_allclose(compute_errors(gt, pred), expected, rtol=1e-12)


def _two_images():
    # bins = 2 over [0, 10): bin 0 = [0, 5), bin 1 = [5, 10)
    gt_a, pred_a = np.array([[2.0, 7.0]]), np.array([[2.0, 7.7]])  # abs_rel 0 in bin 0, 0.1 in bin 1
    gt_b, pred_b = np.array([[3.0, 3.0]]), np.array([[3.9, 3.9]])  # abs_rel 0.3 in bin 0, bin 1 empty
    return (gt_a, pred_a), (gt_b, pred_b)


@pytest.mark.parametrize("aggregation, weighted_abs_rel", [
    ("dataset-bins", ((0.0 + 0.3) / 2 + 0.1) / 2),  # bin means over non-empty images, then mean over bins
    ("per-image", ((0.0 + 0.1) / 2 + 0.3) / 2),  # per image mean over its bins, then mean over images
])
def test_aggregations_by_hand(aggregation, weighted_abs_rel):
    s = EvalSettings(1e-3, 10.0, 2)
    ev = DepthEvaluator(["m"], s)
    for gt, pred in _two_images():
        assert ev.add(gt, {"m": pred})
    m = ev.report(aggregation).methods[0]
    assert m.weighted["abs_rel"] == pytest.approx(weighted_abs_rel, rel=1e-12)
    assert m.unweighted["abs_rel"] == pytest.approx((0.05 + 0.3) / 2, rel=1e-12)
    assert m.bin_means[0]["abs_rel"] == pytest.approx(0.15, rel=1e-12)
    assert m.bin_means[1]["abs_rel"] == pytest.approx(0.1, rel=1e-12)
    assert m.empty_bins == ()


def test_bin_empty_everywhere_is_left_out_and_reported():
    s = EvalSettings(1e-3, 9.0, 3)  # bins [0,3), [3,6), [6,9)
    ev = DepthEvaluator(["m"], s)
    ev.add(np.array([[1.0, 7.0]]), {"m": np.array([[1.1, 7.0]])})
    for aggregation in ("dataset-bins", "per-image"):
        m = ev.report(aggregation).methods[0]
        assert m.empty_bins == (1,)
        assert sorted(m.bin_means) == [0, 2]
        assert all(math.isfinite(v) for v in m.weighted.values())
        assert m.weighted["abs_rel"] == pytest.approx(0.05, rel=1e-12)


def test_valid_range_clipping_and_invalid_predictions():
    s = EvalSettings(1.0, 10.0, 1)
    gt = np.array([[0.5, 2.0, 5.0, 5.0, 5.0, 12.0]])  # 0.5 and 12 are outside (1, 10): not scored
    pred = np.array([[9.0, 1e6, 0.0, np.nan, 0.01, 3.0]])  # 1e6, 0, NaN -> 10 (max); 0.01 -> 1 (min)
    scores = score_image(gt, pred, s)
    expected = compute_errors(np.array([2.0, 5, 5, 5]), np.array([10.0, 10, 10, 1]))
    np.testing.assert_allclose(scores.metrics, expected, rtol=1e-12)
    assert scores.invalid == 2 and int(scores.bin_counts.sum()) == 4


def test_fill_invalid_takes_the_farther_neighbour():
    depth = np.array([[0, 2, 0, 0, 5, 0], [0, 0, 0, 0, 0, 0], [1, np.nan, 3, -1, 0, 0]], np.float32)
    expected = np.array([[2, 2, 5, 5, 5, 5], [0, 0, 0, 0, 0, 0], [1, 3, 3, 3, 3, 3]], np.float32)
    np.testing.assert_array_equal(fill_invalid(depth), expected)


def test_methods_share_pixels_and_images_without_gt_are_skipped():
    ev = DepthEvaluator(["perfect", "holes"], EvalSettings())
    gt = np.full((4, 4), 10.0)
    holes = gt.copy()
    holes[0] = 0
    assert ev.add(gt, {"perfect": gt, "holes": holes}, name="a")
    assert not ev.add(np.zeros((4, 4)), {"perfect": gt, "holes": gt}, name="empty")
    rep = ev.report()
    perfect, with_holes = rep.methods
    assert perfect.unweighted["abs_rel"] == 0 and perfect.coverage == 1.0
    assert with_holes.coverage == pytest.approx(0.75)
    assert with_holes.unweighted["abs_rel"] == pytest.approx(0.25 * 4.0)  # 4 of 16 px at 50 m: |10-50|/10
    assert rep.images == 1 and rep.skipped == (("empty", "no valid GT pixel in the depth range"),)


def test_prediction_is_resized_to_gt():
    gt = np.full((8, 12), 4.0)
    scores = score_image(gt, np.full((4, 6), 4.0))
    assert scores.metrics[0] == 0 and int(scores.bin_counts.sum()) == 96


# ----------------------------------------------------------------- disparity metrics, by hand


def test_disparity_errors_by_hand():
    gt, pred = np.array([1.0, 2.0, 4.0, 10.0]), np.array([1.5, 4.0, 4.0, 6.0])  # errors 0.5, 2, 0, 4 px
    np.testing.assert_allclose(disparity_errors(gt, pred), [6.5 / 4, 50.0, 25.0], rtol=1e-12)


_GT_DISP = np.array([[2.0, 0.0, 5.0, 8.0], [4.0, 3.0, 2.0, 0.0]])  # 0: no GT, not scored
_PRED_DISP = np.array([[np.nan, 4.0, 2.0, -1.0], [4.0, np.inf, 2.0, 1.0]])


@pytest.mark.parametrize("fill, expected", [
    # invalid (NaN, -1, inf) -> 0: errors 2, 3, 8, 0, 3, 0 on the 6 GT-valid pixels
    (False, [16 / 6, 100 * 4 / 6, 100 * 1 / 6]),
    # filled along rows with the smaller (farther) neighbour: 4 (only right), 2 (only left), min(4, 2) = 2;
    # errors 2, 3, 6, 0, 1, 0 (1 is not > 1 px)
    (True, [12 / 6, 100 * 3 / 6, 100 * 1 / 6]),
])
def test_score_disparity_invalid_predictions(fill, expected):
    np.testing.assert_allclose(score_disparity(_GT_DISP, _PRED_DISP, fill=fill), expected, rtol=1e-12)


def test_score_disparity_without_valid_gt_and_shape_mismatch():
    assert score_disparity(np.zeros((2, 2)), np.ones((2, 2))) is None
    with pytest.raises(InputError, match="disparity_at"):
        score_disparity(np.ones((2, 2)), np.ones((4, 4)))


def test_disparity_at_scales_by_the_width_ratio():
    disp = np.array([[2.0, 4.0], [2.0, 4.0]], np.float32)
    out = disparity_at(disp, (4, 8))  # 4x the width: values x4
    np.testing.assert_allclose(out, resize_bilinear(disp, (4, 8)) * 4, rtol=1e-7)
    assert out[0, 0] == 8.0 and out[0, -1] == 16.0
    assert np.array_equal(disparity_at(disp, (2, 2)), disp)


def test_evaluator_disparity_means_over_images_with_disparity_gt():
    ev = DepthEvaluator(["a", "b"], EvalSettings(1e-3, 50.0, 1))
    gt_depth = np.full((2, 4), 10.0)
    gt_disp = _GT_DISP
    a = np.where(np.isfinite(_PRED_DISP) & (_PRED_DISP > 0), _PRED_DISP, 0)
    ev.add(gt_depth, {"a": gt_depth, "b": gt_depth}, name="x", gt_disparity=gt_disp, disparities={"a": a, "b": gt_disp + 0.5})
    ev.add(gt_depth, {"a": gt_depth, "b": gt_depth}, name="y", gt_disparity=gt_disp, disparities={"a": gt_disp, "b": gt_disp + 2.0})
    ev.add(gt_depth, {"a": gt_depth, "b": gt_depth}, name="depth-only")  # no disparity GT: depth metrics only
    m_a, m_b = ev.report().methods
    assert m_a.disparity_images == m_b.disparity_images == 2 and m_a.images == 3
    assert [m_a.disparity[k] for k in DISPARITY_METRIC_NAMES] == pytest.approx([16 / 12, 100 * 4 / 12, 100 * 1 / 12], rel=1e-12)
    assert [m_b.disparity[k] for k in DISPARITY_METRIC_NAMES] == pytest.approx([1.25, 50.0, 0.0], rel=1e-12)
    assert [n for n, _ in m_b.per_image_disparity] == ["x", "y"]
    with pytest.raises(InputError, match="expected exactly"):
        ev.add(gt_depth, {"a": gt_depth, "b": gt_depth}, gt_disparity=gt_disp, disparities={"a": gt_disp})


def test_no_disparity_gt_gives_no_disparity_metrics():
    ev = DepthEvaluator(["m"])
    ev.add(np.full((2, 2), 5.0), {"m": np.full((2, 2), 5.0)})
    m = ev.report().methods[0]
    assert m.disparity is None and m.disparity_images == 0 and m.per_image_disparity == ()


# ----------------------------------------------------------------- properties


_depths = arrays(np.float64, (6, 5), elements=st.floats(0.5, 40.0))
_factors = arrays(np.float64, (6, 5), elements=st.floats(0.5, 2.0))


@hsettings(max_examples=40, deadline=None)
@given(gt=_depths, aggregation=st.sampled_from(["dataset-bins", "per-image"]))
def test_perfect_prediction(gt, aggregation):
    ev = DepthEvaluator(["m"], EvalSettings())
    ev.add(gt, {"m": gt})
    m = ev.report(aggregation).methods[0]
    for part in (m.unweighted, m.weighted):
        assert [part[k] for k in ("abs_rel", "sq_rel", "rmse", "rmse_log")] == [0, 0, 0, 0]
        assert [part[k] for k in ("a1", "a2", "a3")] == [1, 1, 1]


@hsettings(max_examples=40, deadline=None)
@given(gt=_depths, noise=_factors, k=st.integers(-3, 3), aggregation=st.sampled_from(["dataset-bins", "per-image"]))
def test_scaling_gt_and_prediction(gt, noise, k, aggregation):
    # c = 2**k scales exactly in floating point, so ratios that sit on a threshold (1.25) stay on it
    c = 2.0**k
    pred = gt * noise
    base = DepthEvaluator(["m"], EvalSettings(1e-3, 50.0, 10))
    base.add(gt, {"m": pred})
    scaled = DepthEvaluator(["m"], EvalSettings(1e-3 * c, 50.0 * c, 10))  # the range scales with the data
    scaled.add(gt * c, {"m": pred * c})
    a, b = base.report(aggregation).methods[0], scaled.report(aggregation).methods[0]
    for part in ("unweighted", "weighted"):
        x, y = getattr(a, part), getattr(b, part)
        for k in ("abs_rel", "rmse_log", "a1", "a2", "a3"):  # relative metrics: unchanged
            assert y[k] == pytest.approx(x[k], rel=1e-9, abs=1e-12)
        for k in ("sq_rel", "rmse"):  # these carry metres: they scale with c
            assert y[k] == pytest.approx(c * x[k], rel=1e-9, abs=1e-12)


# ----------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs", [
    {"min_depth": 10.0, "max_depth": 10.0},
    {"min_depth": 10.0, "max_depth": 5.0},
    {"min_depth": 0.0},
    {"min_depth": -1.0},
    {"max_depth": float("nan")},
    {"max_depth": float("inf")},
    {"bins": 0},
    {"bins": -3},
    {"bins": 2.5},
    {"bins": True},
    {"min_depth": "1"},
])
def test_bad_settings(kwargs):
    with pytest.raises(UsageError):
        EvalSettings(**kwargs)


def test_bad_inputs():
    with pytest.raises(InputError, match="same count"):
        compute_errors(np.ones(3), np.ones(4))
    with pytest.raises(InputError, match="no pixels"):
        compute_errors(np.ones(0), np.ones(0))
    with pytest.raises(InputError, match="3 predictions but 2"):
        evaluate_authors(np.ones((3, 4, 4)), np.ones((2, 8, 8)))
    with pytest.raises(InputError, match=r"\[N, h, w\]"):
        evaluate_authors(np.ones((4, 4)), np.ones((1, 8, 8)))
    with pytest.raises(InputError, match="2-D"):
        score_image(np.ones((2, 3, 4)), np.ones((2, 3, 4)))
    with pytest.raises(UsageError):
        aggregate([], aggregation="median")
    with pytest.raises(InputError, match="no image"):
        aggregate([])
    ev = DepthEvaluator(["a", "b"])
    with pytest.raises(InputError, match="expected exactly"):
        ev.add(np.ones((2, 2)), {"a": np.ones((2, 2))})
    with pytest.raises(UsageError):
        DepthEvaluator(["a", "a"])
    with pytest.raises(UsageError):
        ev.report("bogus")
