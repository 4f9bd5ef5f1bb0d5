"""Depth metrics of the paper: Eigen errors, unweighted and depth-weighted (numpy only).

Conventions (as in the authors' ``evaluation/eval_depth_weighted.py``):

- a GT pixel is valid where ``min_depth < gt < max_depth`` (defaults 1e-3 and 50 m);
- predictions are first resized (bilinear, half-pixel centres, values not rescaled) to the GT
  resolution, then clipped to ``[min_depth, max_depth]``; no median scaling, no crop;
- an invalid prediction (0, negative, NaN or inf depth) counts as infinitely far, i.e. it is
  clipped to ``max_depth``, as a disparity of 0 is in the authors' code (``fill_invalid=True``
  fills such holes along rows first, see :func:`fill_invalid`); the share of valid predicted
  pixels is reported as the coverage;
- metrics, in this order: abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3 (:data:`METRIC_NAMES`).

Disparity metrics (:data:`DISPARITY_METRIC_NAMES`), for images whose GT is a disparity map:

- on disparity in pixels at the GT resolution (a prediction of another size is resized bilinearly,
  values scaled by the width ratio, by the caller: :func:`disparity_at`);
- over the GT-valid pixels, where the GT disparity is finite and > 0 (all of them: the depth range
  does not apply), the same pixels for every method;
- an invalid predicted disparity (0, negative, NaN, inf) counts as disparity 0, the disparity of
  an infinitely far point, as an invalid depth counts as ``max_depth`` (with ``fill_invalid`` the
  holes are filled along rows first, with the smaller neighbouring disparity, i.e. the farther);
- ``epe``: mean |d_pred - d_gt| in px; ``bad1`` / ``bad3``: percent of the pixels with an error
  above 1 / 3 px; per image, then the mean over the images that have a disparity GT.

Aggregations:

- **unweighted**: the metrics per image over all its valid pixels, then the mean over images;
- **weighted**: ``bins`` equal depth bins over ``[0, max_depth)``; per image and bin the metrics
  over that bin's pixels, then either

  - ``dataset-bins`` (the authors' released code, which produced the paper's tables): each bin
    averaged over the images where it is non-empty, then the mean over bins, or
  - ``per-image`` (the formula printed in the paper): per image the mean over its non-empty bins,
    then the mean over images.

  A bin empty in every image is left out of both and listed in :attr:`MethodResult.empty_bins`.

:class:`DepthEvaluator` accumulates several methods over one pass, so every method is scored on
exactly the same GT pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Mapping, Sequence

import numpy as np

from dtd_runtime.errors import InputError, UsageError
from dtd_runtime.io.image import resize_bilinear
from dtd_runtime.evaluation.robotcar import AUTHORS_SCALE_FACTOR  # the authors' depth = 23.998 / (disp + 1e-6)

#: order of the metrics in every array this module returns
METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
#: disparity metrics (px, %, %), see the module docstring; all lower is better
DISPARITY_METRIC_NAMES = ("epe", "bad1", "bad3")
#: weighted aggregations, see the module docstring
AGGREGATIONS = ("dataset-bins", "per-image")
#: the epsilon the authors add to the disparity before inverting it
AUTHORS_DISP_EPS = 1e-6


@dataclass(frozen=True)
class EvalSettings:
    """Depth range and bin count; validated on construction (raises :class:`UsageError`)."""

    min_depth: float = 1e-3  # metres; GT must be strictly above (authors' MIN_DEPTH)
    max_depth: float = 50.0  # metres; GT must be strictly below (authors' MAX_DEPTH)
    bins: int = 10  # equal bins over [0, max_depth): 5 m each by default, as in the paper
    fill_invalid: bool = False  # False: invalid predictions score as max_depth (authors); True: see fill_invalid()

    def __post_init__(self) -> None:
        for name in ("min_depth", "max_depth"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise UsageError(f"{name} must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise UsageError(f"{name} must be finite, got {value!r}")
        if not self.min_depth > 0:
            raise UsageError(f"min_depth must be > 0 (log metrics), got {self.min_depth!r}")
        if not self.max_depth > self.min_depth:
            raise UsageError(
                f"max_depth must be greater than min_depth, got max_depth={self.max_depth!r} <= min_depth={self.min_depth!r}"
            )
        if isinstance(self.bins, bool) or not isinstance(self.bins, (int, np.integer)) or self.bins < 1:
            raise UsageError(f"bins must be an integer >= 1, got {self.bins!r}")

    @property
    def bin_edges(self) -> np.ndarray:
        """Edges of the bins, float64 of shape (bins + 1,): 0, w, 2w, ..., max_depth."""
        return np.linspace(0.0, float(self.max_depth), int(self.bins) + 1)


def _matching_pixels(gt: np.ndarray, pred: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Both as flat float64 arrays; :class:`InputError` when their sizes differ or they are empty."""
    gt = np.asarray(gt, dtype=np.float64).ravel()
    pred = np.asarray(pred, dtype=np.float64).ravel()
    if gt.shape != pred.shape:
        raise InputError(f"{what}: gt has {gt.size} values, pred has {pred.size}; expected the same count")
    if gt.size == 0:
        raise InputError(f"{what}: no pixels to score (expected at least one)")
    return gt, pred


def compute_errors(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """The seven metrics between matching 1-D arrays of positive depths, float64 of shape (7,).

    No masking or clipping here: callers pass valid pixels only. Raises :class:`InputError` for
    empty or mismatched inputs.
    """
    gt, pred = _matching_pixels(gt, pred, "compute_errors")
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    sq = diff * diff
    log_diff = np.log(gt) - np.log(pred)
    return np.array(
        [
            np.mean(np.abs(diff) / gt),  # abs_rel
            np.mean(sq / gt),  # sq_rel
            math.sqrt(np.mean(sq)),  # rmse
            math.sqrt(np.mean(log_diff * log_diff)),  # rmse_log
            np.mean(thresh < 1.25),  # a1
            np.mean(thresh < 1.25**2),  # a2
            np.mean(thresh < 1.25**3),  # a3
        ],
        dtype=np.float64,
    )


def fill_invalid(depth: np.ndarray) -> np.ndarray:
    """Fill invalid depths (<= 0, NaN, inf) along each row with the farther of the nearest valid
    depths to the left and right (the KITTI devkit's background interpolation); rows without a
    valid pixel stay invalid. Returns float32 of the same shape (H, W)."""
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise InputError(f"fill_invalid: expected a 2-D depth map, got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    cols = np.arange(d.shape[1])
    left_idx = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)  # [H, W] nearest valid at or left of x
    right_idx = np.minimum.accumulate(np.where(valid, cols, d.shape[1])[:, ::-1], axis=1)[:, ::-1]  # [H, W]
    rows = np.arange(d.shape[0])[:, None]
    safe = np.where(valid, d, 0.0)
    from_left = np.where(left_idx >= 0, safe[rows, np.clip(left_idx, 0, None)], 0.0)
    from_right = np.where(right_idx < d.shape[1], safe[rows, np.clip(right_idx, None, d.shape[1] - 1)], 0.0)
    return np.where(valid, d, np.maximum(from_left, from_right)).astype(np.float32)


def disparity_errors(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """EPE (px), bad-1 and bad-3 (%) between matching 1-D arrays of disparities, float64 of shape (3,).

    No masking here: callers pass GT-valid pixels only, with invalid predictions already set to 0.
    Raises :class:`InputError` for empty or mismatched inputs.
    """
    gt, pred = _matching_pixels(gt, pred, "disparity_errors")
    err = np.abs(pred - gt)
    return np.array([err.mean(), 100.0 * np.mean(err > 1.0), 100.0 * np.mean(err > 3.0)], dtype=np.float64)


def disparity_at(disparity: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A disparity map (px) of shape (h, w) at ``shape`` = (H, W): bilinear (:func:`resize_bilinear`),
    values scaled by W / w so they are pixels of the new width. Returns float32 of shape (H, W)."""
    arr = np.asarray(disparity, dtype=np.float32)
    if arr.ndim == 2 and arr.shape == tuple(shape):
        return arr
    out = resize_bilinear(arr, shape)
    return out * np.float32(int(shape[1]) / arr.shape[1])


def score_disparity(gt_disparity: np.ndarray, pred_disparity: np.ndarray, *, fill: bool = False, name: str = "") -> np.ndarray | None:
    """EPE, bad-1, bad-3 (float64 (3,)) of one predicted disparity map against its GT, both px at
    the GT resolution (H, W); invalid predictions count as 0 (``fill``: filled along rows first).
    None when the GT has no valid pixel."""
    gt = _check_map(gt_disparity, "GT disparity", name).astype(np.float64)
    pred = _check_map(pred_disparity, "predicted disparity", name)
    if pred.shape != gt.shape:
        raise InputError(f"predicted disparity of {name!r}: shape {pred.shape}, expected the GT's {gt.shape} (see disparity_at)")
    mask = np.isfinite(gt) & (gt > 0)
    if not mask.any():
        return None
    pred = pred.astype(np.float64)
    invalid = ~np.isfinite(pred) | (pred <= 0)
    if fill and invalid.any():  # fill 1/d like a depth: the farther neighbour is the smaller disparity
        inverse = np.zeros_like(pred)
        inverse[~invalid] = 1.0 / pred[~invalid]
        filled = fill_invalid(inverse).astype(np.float64)  # float32 inside: filled values to ~1e-7 relative
        holes = invalid & (filled > 0)
        pred[holes] = 1.0 / filled[holes]
        invalid &= ~holes
    pred[invalid] = 0.0
    return disparity_errors(gt[mask], pred[mask])


def authors_disparity_to_depth(disparity: np.ndarray, gt_shape: tuple[int, int], scale_factor: float = AUTHORS_SCALE_FACTOR) -> np.ndarray:
    """The authors' conversion: resize their disparity (bilinear, not rescaled) to the GT size,
    then ``depth = scale_factor / (disp + 1e-6)`` in float32. Returns float32 of shape ``gt_shape``."""
    disp = resize_bilinear(np.asarray(disparity, dtype=np.float32), gt_shape)
    return (np.float32(scale_factor) / (disp + np.float32(AUTHORS_DISP_EPS))).astype(np.float32)


@dataclass(frozen=True)
class ImageScores:
    """The scores of one method on one image.

    ``metrics`` float64 (7,) over all valid pixels; ``bin_metrics`` float64 (bins, 7), rows of
    empty bins are NaN and only meaningful where ``bin_counts`` > 0; ``bin_counts`` int64 (bins,);
    ``invalid`` counts the scored pixels whose prediction was invalid (scored as ``max_depth``).
    """

    name: str
    metrics: np.ndarray
    bin_metrics: np.ndarray
    bin_counts: np.ndarray
    invalid: int = 0
    disparity: np.ndarray | None = None  # float64 (3,) of DISPARITY_METRIC_NAMES, None without a disparity GT


@dataclass(frozen=True)
class MethodResult:
    """Aggregated scores of one method. Every metric dict is keyed by :data:`METRIC_NAMES`.

    ``bin_means`` maps each non-empty bin index to its metrics averaged over the images where it
    is non-empty; ``empty_bins`` lists the bins empty in every image (left out of ``weighted``);
    ``coverage`` is the fraction of scored pixels where the prediction was valid. ``disparity``
    (keyed by :data:`DISPARITY_METRIC_NAMES`) is the mean over the ``disparity_images`` images with
    a disparity GT, None when there is none; ``per_image_disparity`` as ``per_image``.
    """

    method: str
    aggregation: str
    images: int
    unweighted: dict
    weighted: dict
    bin_means: dict
    empty_bins: tuple
    per_image: tuple  # ((image name, {metric: value}), ...)
    coverage: float = 1.0
    disparity: dict | None = None
    disparity_images: int = 0
    per_image_disparity: tuple = ()  # ((image name, {disparity metric: value}), ...)


def _as_dict(values: np.ndarray, names: Sequence[str] = METRIC_NAMES) -> dict:
    return {name: float(v) for name, v in zip(names, values)}


def score_image(gt_depth: np.ndarray, pred_depth: np.ndarray, settings: EvalSettings = EvalSettings(), *, name: str = "") -> ImageScores | None:
    """Score one predicted depth map against one GT depth map (both metres).

    ``pred_depth`` of shape (h, w) is resized to the GT shape (H, W) when they differ. Returns
    None when the image has no valid GT pixel (the authors skip such images too).
    """
    gt = _check_map(gt_depth, "GT depth", name)
    pred = _check_map(pred_depth, "predicted depth", name)
    mask = (gt > settings.min_depth) & (gt < settings.max_depth)
    return _score_masked(gt, pred, mask, settings, name)


def _check_map(array: np.ndarray, what: str, name: str) -> np.ndarray:
    arr = np.asarray(array)
    where = f" of {name!r}" if name else ""
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2 or arr.size == 0:
        raise InputError(f"{what}{where}: expected a 2-D map (H, W), got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise InputError(f"{what}{where}: expected real numbers, got dtype {arr.dtype}")
    return arr


def _score_masked(gt: np.ndarray, pred: np.ndarray, mask: np.ndarray, settings: EvalSettings, name: str) -> ImageScores | None:
    if not mask.any():
        return None
    if pred.shape != gt.shape:
        pred = resize_bilinear(pred, gt.shape)
    gt_valid = gt[mask].astype(np.float64)
    pred_valid = pred[mask].astype(np.float64)
    invalid = ~np.isfinite(pred_valid) | (pred_valid <= 0)  # of the raw prediction, for coverage
    if settings.fill_invalid and invalid.any():
        pred_valid = fill_invalid(pred)[mask].astype(np.float64)
    pred_valid[~np.isfinite(pred_valid) | (pred_valid <= 0)] = np.inf  # invalid = infinitely far, clipped to max_depth below
    pred_valid = np.clip(pred_valid, settings.min_depth, settings.max_depth)
    bins = int(settings.bins)
    bin_index = np.digitize(gt_valid, settings.bin_edges) - 1  # gt in [edge_b, edge_b+1) -> b
    np.clip(bin_index, 0, bins - 1, out=bin_index)
    counts = np.bincount(bin_index, minlength=bins).astype(np.int64)
    bin_metrics = np.full((bins, len(METRIC_NAMES)), np.nan)
    order = np.argsort(bin_index, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    for b in np.flatnonzero(counts):
        sel = order[starts[b]:starts[b + 1]]
        bin_metrics[b] = compute_errors(gt_valid[sel], pred_valid[sel])
    return ImageScores(name, compute_errors(gt_valid, pred_valid), bin_metrics, counts, int(invalid.sum()))


def aggregate(scores: Sequence[ImageScores], settings: EvalSettings = EvalSettings(), aggregation: str = "dataset-bins", *, method: str = "") -> MethodResult:
    """Aggregate per-image scores of one method into U and W metrics (see module docstring)."""
    if aggregation not in AGGREGATIONS:
        raise UsageError(f"aggregation must be one of {', '.join(AGGREGATIONS)}, got {aggregation!r}")
    if not scores:
        raise InputError(f"method {method!r}: no image with valid GT pixels to aggregate")
    bins = int(settings.bins)
    for s in scores:
        if s.bin_metrics.shape != (bins, len(METRIC_NAMES)):
            raise InputError(f"image {s.name!r}: {s.bin_metrics.shape[0]} bins, expected {bins}")
    per_image = np.stack([s.metrics for s in scores])  # [N, 7]
    bin_metrics = np.stack([s.bin_metrics for s in scores])  # [N, M, 7]
    present = np.stack([s.bin_counts for s in scores]) > 0  # [N, M]
    used = np.flatnonzero(present.any(axis=0))
    with_disparity = [s for s in scores if s.disparity is not None]
    disparity = np.stack([s.disparity for s in with_disparity]).mean(axis=0) if with_disparity else None  # [3]
    bin_means = {}
    for b in used:
        bin_means[int(b)] = bin_metrics[present[:, b], b].mean(axis=0)  # over images where b is non-empty
    if aggregation == "dataset-bins":
        weighted = np.stack([bin_means[int(b)] for b in used]).mean(axis=0)
    else:
        weighted = np.stack([bin_metrics[i, present[i]].mean(axis=0) for i in range(len(scores))]).mean(axis=0)
    return MethodResult(
        method=method,
        aggregation=aggregation,
        images=len(scores),
        unweighted=_as_dict(per_image.mean(axis=0)),
        weighted=_as_dict(weighted),
        bin_means={b: _as_dict(v) for b, v in bin_means.items()},
        empty_bins=tuple(int(b) for b in np.flatnonzero(~present.any(axis=0))),
        per_image=tuple((s.name, _as_dict(s.metrics)) for s in scores),
        coverage=1.0 - sum(s.invalid for s in scores) / max(1, sum(int(s.bin_counts.sum()) for s in scores)),
        disparity=None if disparity is None else _as_dict(disparity, DISPARITY_METRIC_NAMES),
        disparity_images=len(with_disparity),
        per_image_disparity=tuple((s.name, _as_dict(s.disparity, DISPARITY_METRIC_NAMES)) for s in with_disparity),
    )


@dataclass(frozen=True)
class EvaluationReport:
    """What :meth:`DepthEvaluator.report` returns: one :class:`MethodResult` per method, the GT
    pixel histogram over the bins (int64 (bins,)), and the images skipped with their reasons."""

    settings: EvalSettings
    aggregation: str
    methods: tuple  # (MethodResult, ...) in the order the methods were declared
    gt_histogram: np.ndarray
    images: int
    skipped: tuple  # ((image name, reason), ...)


class DepthEvaluator:
    """One pass over a dataset for several methods, scored on identical GT pixels.

    >>> ev = DepthEvaluator(["sgm", "dtd"])
    >>> ev.add(gt_depth, {"sgm": depth_a, "dtd": depth_b}, name="frame0")  # doctest: +SKIP
    >>> report = ev.report("dataset-bins")  # doctest: +SKIP

    Every call to :meth:`add` must give a prediction for every method; the valid-pixel mask comes
    from the GT alone, so no method can drop pixels another one is scored on.
    """

    def __init__(self, methods: Sequence[str], settings: EvalSettings = EvalSettings()) -> None:
        names = list(methods)
        if not names:
            raise UsageError("at least one method is needed")
        if len(set(names)) != len(names):
            raise UsageError(f"method names must be unique, got {names}")
        self.settings = settings
        self.methods = tuple(str(n) for n in names)
        self._scores = {m: [] for m in self.methods}
        self._histogram = np.zeros(int(settings.bins), dtype=np.int64)
        self._skipped: list = []

    def add(self, gt_depth: np.ndarray, predictions: Mapping[str, np.ndarray], *, name: str = "",
            gt_disparity: np.ndarray | None = None, disparities: Mapping[str, np.ndarray] | None = None) -> bool:
        """Score one image for every method; returns False (and records it) when it has no valid
        GT pixel in the depth range. With ``gt_disparity`` (px, (H, W), 0 invalid), ``disparities``
        gives every method's predicted disparity at that resolution (:func:`disparity_at`) and the
        disparity metrics are scored too. Raises :class:`InputError` when a method is missing or a
        map is malformed."""
        name = name or f"image{len(self._scores[self.methods[0]]) + len(self._skipped)}"
        self._check_methods(name, predictions)
        if gt_disparity is not None:
            self._check_methods(name, disparities or {})
        gt = _check_map(gt_depth, "GT depth", name)
        preds = {m: _check_map(predictions[m], f"prediction of {m!r}", name) for m in self.methods}
        mask = (gt > self.settings.min_depth) & (gt < self.settings.max_depth)
        if not mask.any():
            self._skipped.append((name, "no valid GT pixel in the depth range"))
            return False
        scores = {m: _score_masked(gt, preds[m], mask, self.settings, name) for m in self.methods}
        if gt_disparity is not None:
            scores = {m: replace(s, disparity=score_disparity(gt_disparity, disparities[m], fill=self.settings.fill_invalid, name=name))
                      for m, s in scores.items()}
        for m, s in scores.items():
            self._scores[m].append(s)
        self._histogram += scores[self.methods[0]].bin_counts
        return True

    def _check_methods(self, name: str, predictions: Mapping[str, np.ndarray]) -> None:
        missing = [m for m in self.methods if m not in predictions]
        extra = [m for m in predictions if m not in self._scores]
        if missing or extra:
            raise InputError(f"image {name!r}: predictions for {sorted(predictions)}, expected exactly {list(self.methods)}")

    def skip(self, name: str, reason: str) -> None:
        """Record an image that could not be scored (bad file, failed prediction, ...)."""
        self._skipped.append((str(name), str(reason)))

    def report(self, aggregation: str = "dataset-bins") -> EvaluationReport:
        """Aggregate everything added so far (the evaluator can keep accumulating)."""
        if aggregation not in AGGREGATIONS:
            raise UsageError(f"aggregation must be one of {', '.join(AGGREGATIONS)}, got {aggregation!r}")
        results = tuple(aggregate(self._scores[m], self.settings, aggregation, method=m) for m in self.methods)
        return EvaluationReport(
            settings=self.settings,
            aggregation=aggregation,
            methods=results,
            gt_histogram=self._histogram.copy(),
            images=len(self._scores[self.methods[0]]),
            skipped=tuple(self._skipped),
        )


def evaluate_authors(pred_disps: np.ndarray, gt_depths: np.ndarray, settings: EvalSettings = EvalSettings(), aggregation: str = "dataset-bins", *, scale_factor: float = AUTHORS_SCALE_FACTOR, method: str = "pred") -> EvaluationReport:
    """Score the authors' format: disparities [N, h, w] in their units and GT depths [N, H, W].

    Raises :class:`InputError` when the counts differ or an array is not 3-D.
    """
    preds = np.asarray(pred_disps) if not isinstance(pred_disps, np.ndarray) else pred_disps
    gts = np.asarray(gt_depths) if not isinstance(gt_depths, np.ndarray) else gt_depths
    if preds.ndim == 4 and preds.shape[1] == 1:
        preds = preds[:, 0]  # [N, 1, h, w] -> [N, h, w], as test.py saves them
    if preds.ndim != 3 or gts.ndim != 3:
        raise InputError(f"authors' format: expected disparities [N, h, w] and GT depths [N, H, W], got shapes {preds.shape} and {gts.shape}")
    if preds.shape[0] != gts.shape[0]:
        raise InputError(f"authors' format: {preds.shape[0]} predictions but {gts.shape[0]} GT depth maps; expected the same count")
    evaluator = DepthEvaluator([method], settings)
    for i in range(gts.shape[0]):
        gt = np.asarray(gts[i])
        evaluator.add(gt, {method: authors_disparity_to_depth(preds[i], gt.shape, scale_factor)}, name=f"{i}")
    return evaluator.report(aggregation)
