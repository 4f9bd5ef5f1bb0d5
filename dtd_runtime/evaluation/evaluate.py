"""Scoring stereo methods over an evaluation dataset: the library behind ``dtd-eval`` (no argparse).

    from dtd_runtime.evaluation.evaluate import Method, evaluate
    result = evaluate([Method.sgm(), Method.from_predictions("out/")], "data/", max_depth=50.0)
    result.report.methods[0].unweighted["abs_rel"], result.report.methods[0].disparity

Methods (:class:`Method`), all scored in one pass on identical GT pixels:

- an exported DTD model (``.onnx``) or the SGM backend, run by :class:`dtd_runtime.stereo.StereoDepth`
  (one instance per distinct calibration);
- a folder of precomputed predictions per case: ``<case>_depth.npy`` (metres) or
  ``<case>_disparity.npy`` (px, positive, left-referenced, of the prediction's own width), also
  ``<case>/<left stem>_<kind>.npy`` and ``<case>/<kind>.npy`` (MS2 cases are ``<seq>/<id>``: what
  ``dtd-infer sync_data/<seq> --out-dir DIR/<seq>`` writes; a whole-frame prediction is centre-cropped
  like the GT, :func:`prediction_maps`).

:func:`evaluate_authors_files` scores the authors' format instead: disparities [N, h, w] in their
units (depth = ``scale_factor`` / (disp + 1e-6)) against GT depths [N, H, W].

Depth metrics, disparity metrics and their conventions: :mod:`dtd_runtime.evaluation.metrics`. Datasets:
:mod:`dtd_runtime.evaluation.datasets`. Tables, CSV, JSON and the plot: :mod:`dtd_runtime.evaluation.reporting`.
A case that cannot be scored (bad file, no prediction, failed prediction) is skipped with a logged
warning and listed in the report; a :class:`UsageError` or :class:`ModelError` stops everything.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from dtd_runtime.evaluation.datasets import Case, Dataset, case_focal_baseline, crop_maps, discover, load_gt_maps
from dtd_runtime.errors import DTDError, InputError, ModelError, UsageError
from dtd_runtime.geometry import depth_to_disparity, disparity_to_depth
from dtd_runtime.io.gt import check_npy_header
from dtd_runtime.io.image import read_image, resize_bilinear
from dtd_runtime.evaluation.metrics import (AGGREGATIONS, AUTHORS_SCALE_FACTOR, DepthEvaluator, EvalSettings, EvaluationReport,
                                 authors_disparity_to_depth, disparity_at)
from dtd_runtime.io.progress import progress_bar
from dtd_runtime.evaluation.robotcar import KEEP_FRACTION, keep_top_rows

LOG = logging.getLogger(__name__)
#: label of the progress bar
PROGRESS_LABEL = "dtd-eval"


@dataclass(frozen=True)
class Method:
    """One method to score: ``predictions`` (a folder of ``*_depth.npy`` / ``*_disparity.npy``), or a
    run of :class:`~dtd_runtime.stereo.StereoDepth` with ``model`` (an exported DTD ``.onnx``) and/or
    ``backend`` (``"sgm"``, or a network backend name for the model), checked by StereoDepth."""

    name: str
    model: str | os.PathLike | None = None
    backend: str | None = None
    predictions: str | os.PathLike | None = None
    threads: int = 2  # CPU threads of a model / backend
    #: onnxruntime execution providers of a model (StereoDepth's ``providers``); None: the CPU provider
    providers: tuple | None = None
    #: StereoDepth's ``precision`` (one of dtd_runtime.model.contract.PRECISIONS; dtd-eval resolves "fast" first)
    precision: str = "fp32"
    #: StereoDepth's ``cache_dir``: the runtime's compiled-model cache folder
    cache_dir: str | os.PathLike | None = None
    #: what ``precision="fast"`` resolved to when this method is its result
    #: (:meth:`dtd_runtime.fast.FastChoice.to_dict`); recorded in the report, not used to run
    fast: Mapping | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        runs = self.model is not None or self.backend is not None
        if runs == (self.predictions is not None):
            raise UsageError(f"method {self.name!r}: give exactly one of predictions or model/backend")

    @classmethod
    def from_model(cls, path: str | os.PathLike, *, threads: int = 2, name: str | None = None,
                   providers: Sequence | None = None, backend: str | None = None, precision: str = "fp32",
                   cache_dir: str | os.PathLike | None = None, fast: Mapping | None = None) -> "Method":
        return cls(name or Path(path).stem, model=path, backend=backend, threads=threads,
                   providers=None if providers is None else tuple(providers), precision=precision, cache_dir=cache_dir,
                   fast=fast)

    @classmethod
    def sgm(cls, *, threads: int = 2, name: str = "sgm") -> "Method":
        return cls(name, backend="sgm", threads=threads)

    @classmethod
    def from_predictions(cls, folder: str | os.PathLike, *, name: str | None = None) -> "Method":
        return cls(name or Path(folder).name, predictions=folder)

    def describe(self) -> dict:
        """What ran, as plain JSON types: the files, backend, precision, threads (and the fast choice)."""
        if self.predictions is not None:
            return {"predictions": str(self.predictions)}
        d = {"model": None if self.model is None else str(self.model), "backend": self.backend or "onnx",
             "precision": self.precision, "threads": self.threads,
             "providers": None if self.providers is None else [str(p) for p in self.providers]}
        if self.model is None:
            d.update(precision=None, providers=None)  # a classical backend (SGM) has neither
        if self.fast is not None:
            d["fast"] = dict(self.fast)
        return d


@dataclass(frozen=True)
class EvaluationRun:
    """What :func:`evaluate` returns: one pass over a dataset, as an :class:`EvaluationReport` per
    aggregation plus what each method ran. ``report`` is the aggregation asked for, ``other`` the
    other one (they share the U rows, bins and disparity metrics; only W differs).

    An :class:`EvaluationReport` is the scores of one aggregation; this is the run that made them.
    (Formerly ``EvaluationResult``; that name still imports.)"""

    aggregation: str
    reports: Mapping[str, EvaluationReport]
    #: method name -> :meth:`Method.describe` (what ran), for the JSON report
    runs: Mapping[str, Mapping] = field(default_factory=dict)

    @property
    def report(self) -> EvaluationReport:
        return self.reports[self.aggregation]

    @property
    def other(self) -> EvaluationReport:
        return next(r for a, r in self.reports.items() if a != self.aggregation)


EvaluationResult = EvaluationRun  # the former name, kept for existing code


def unique_names(names: Sequence[str]) -> list[str]:
    """``names`` with repeats numbered: ["a", "a", "b"] -> ["a", "a#2", "b"]."""
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}#{seen[n]}")
    return out


def _settings(bins: int, min_depth: float, max_depth: float, fill_invalid: bool, aggregation: str) -> EvalSettings:
    settings = EvalSettings(min_depth=min_depth, max_depth=max_depth, bins=bins, fill_invalid=fill_invalid)
    if aggregation not in AGGREGATIONS:
        raise UsageError(f"aggregation must be one of {', '.join(AGGREGATIONS)}, got {aggregation!r}")
    return settings


def _result(evaluator: DepthEvaluator, aggregation: str, methods: Sequence[Method] = ()) -> EvaluationRun:
    return EvaluationRun(aggregation, {a: evaluator.report(a) for a in AGGREGATIONS},
                         {m.name: m.describe() for m in methods})


# --------------------------------------------------------------------------- predictions


def load_array(path: Path, what: str, mmap: bool = False) -> np.ndarray:
    """A numeric ``.npy`` array, its header checked against the file size first; :class:`InputError`."""
    try:
        if not mmap:  # mmap checks the file size itself; a plain load would allocate what the header says
            with open(path, "rb") as fh:
                if fh.read(6) == b"\x93NUMPY":
                    fh.seek(0)
                    check_npy_header(fh, os.fstat(fh.fileno()).st_size, f"{what} {str(path)!r}", max_values=None)
        arr = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - numpy's header parser raises many types on corrupt files
        raise InputError(f"cannot read {what} {str(path)!r}: {exc}") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise InputError(f"{path}: {what} must be a numeric .npy array")
    return arr


def find_prediction(folder: Path, case: Case) -> tuple[Path, str] | None:
    """A case's prediction in a dtd-infer output folder: (path, "depth" | "disparity")."""
    for kind in ("depth", "disparity"):
        for candidate in (folder / f"{case.name}_{kind}.npy", folder / case.name / f"{case.left.stem}_{kind}.npy",
                          folder / case.name / f"{kind}.npy"):
            if candidate.is_file():
                return candidate, kind
    return None


def prediction_maps(path: Path, kind: str, case: Case, gt_shape: tuple[int, int],
                    need_disparity: bool, frame_shape: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """A saved prediction as depth (m, its own size or the GT's) and, when ``need_disparity``,
    disparity (px at the GT size; a depth is resized, values kept, then d = fx * B / Z - doffs).
    With a ``case.crop`` (MS2), a prediction of the uncropped GT's ``frame_shape`` (dtd-infer on the
    whole frame) is centre-cropped like the GT; one of any other size is taken to be of the crop."""
    arr = load_array(path, "prediction")
    arr = arr[0] if arr.ndim == 3 and arr.shape[0] == 1 else arr
    if arr.ndim != 2:
        raise InputError(f"{path}: prediction must be a 2-D map, got shape {arr.shape}")
    if case.crop is not None and arr.shape == frame_shape:
        (arr,) = crop_maps(case, arr)
    arr = arr.astype(np.float32)
    if kind == "depth":
        disp = depth_to_disparity(resize_bilinear(arr, gt_shape), *case_focal_baseline(case)) if need_disparity else None
        return arr, disp
    disp = disparity_at(arr, gt_shape)  # px of its own width: values rescaled to the GT width
    return disparity_to_depth(disp, *case_focal_baseline(case)), disp


class _Runner:
    """Runs one model / backend, one StereoDepth per distinct calibration."""

    def __init__(self, method: Method) -> None:
        from dtd_runtime.stereo import StereoDepth  # lazy: only this path needs the runtime

        self._cls, self.method = StereoDepth, method
        self._engines: dict = {}
        if method.model is not None and not Path(method.model).is_file():
            raise UsageError(f"--model {str(method.model)!r}: no such file")

    def predict(self, case: Case, left: np.ndarray, right: np.ndarray):
        from dtd_runtime.calibration import StereoCalibration

        if case.focal_px is not None and case.baseline_m is not None:
            key = (case.focal_px, case.baseline_m, case.doffs_px)
            make = lambda: StereoCalibration.from_focal_baseline(case.focal_px, case.baseline_m, case.doffs_px)  # noqa: E731
        elif case.calib is not None:
            key = str(case.calib)
            make = lambda: StereoCalibration.from_file(case.calib)  # noqa: E731
        else:
            raise InputError(f"case {case.name!r}: no calibration to run a model on it")
        if key not in self._engines:
            m = self.method
            self._engines[key] = self._cls(model=m.model, backend=m.backend, calibration=make(), threads=m.threads,
                                           providers=m.providers, precision=m.precision, cache_dir=m.cache_dir)
        return self._engines[key].predict(left, right)


def read_pair(case: Case) -> tuple[np.ndarray, np.ndarray]:
    """The case's images, cropped to their top ``case.keep_rows`` (RobotCar: the authors' top 4/5) and
    to the centre ``case.crop`` (MS2: 384 x 640)."""
    left, right = read_image(case.left), read_image(case.right)
    if case.keep_rows < 1.0:
        rows = keep_top_rows(left.shape[0]) if case.keep_rows == KEEP_FRACTION else int(left.shape[0] * case.keep_rows)
        left, right = left[:rows], right[:rows]
    return crop_maps(case, left, right)


# --------------------------------------------------------------------------- evaluation


def _check_methods(methods: Sequence[Method]) -> dict[str, _Runner]:
    if not methods:
        raise UsageError("nothing to evaluate: give --model, --backend sgm or --pred")
    for m in methods:
        if m.predictions is not None and not Path(m.predictions).is_dir():
            raise UsageError(f"--pred {str(m.predictions)!r} with --data must be a folder of *_depth.npy / *_disparity.npy")
    return {m.name: _Runner(m) for m in methods if m.predictions is None}


def _score_case(case: Case, methods: Sequence[Method], runners: Mapping[str, _Runner], evaluator: DepthEvaluator) -> None:
    gt_frame, gt_disp_frame = load_gt_maps(case, crop=False)
    gt, gt_disp = crop_maps(case, gt_frame, gt_disp_frame)
    preds, disps = {}, {}
    pair = None
    for m in methods:
        if m.predictions is not None:
            found = find_prediction(Path(m.predictions), case)
            if found is None:
                raise InputError(f"no prediction for it in {m.predictions}")
            preds[m.name], disps[m.name] = prediction_maps(found[0], found[1], case, gt.shape, gt_disp is not None,
                                                           gt_frame.shape)
        else:
            pair = pair or read_pair(case)
            result = runners[m.name].predict(case, *pair)
            preds[m.name] = np.asarray(result.depth, dtype=np.float32)
            if gt_disp is not None:
                disps[m.name] = disparity_at(result.disparity, gt.shape)  # px of the GT width
    evaluator.add(gt, preds, name=case.name, gt_disparity=gt_disp, disparities=disps if gt_disp is not None else None)


def evaluate(methods: Sequence[Method], dataset: Dataset | str | os.PathLike, *, bins: int = 10,
             min_depth: float = 1e-3, max_depth: float = 50.0, fill_invalid: bool = False,
             aggregation: str = "dataset-bins", progress: bool | None = False,
             gt_file: str | os.PathLike | None = None, split_file: str | os.PathLike | None = None) -> EvaluationRun:
    """Score ``methods`` over ``dataset`` (a :class:`Dataset` or a folder for :func:`discover`, with
    ``gt_file`` / ``split_file`` for the RobotCar layout) in one pass on identical GT pixels.

    ``progress``: a bar on stderr (True), none (False), or only when stderr is a terminal (None).
    Raises :class:`UsageError` for bad settings or methods, :class:`InputError` when no case is usable.
    """
    settings = _settings(bins, min_depth, max_depth, fill_invalid, aggregation)
    if not isinstance(dataset, Dataset):
        dataset = discover(dataset, gt_file=gt_file, split_file=split_file)
    runners = _check_methods(methods)
    evaluator = DepthEvaluator([m.name for m in methods], settings)
    for name, reason in dataset.skipped:
        evaluator.skip(name, reason)
    with progress_bar(len(dataset.cases), PROGRESS_LABEL, enabled=progress) as bar:
        for case in dataset.cases:
            try:
                _score_case(case, methods, runners, evaluator)
            except (UsageError, ModelError):
                raise  # not a property of this case
            except DTDError as exc:
                prefix = f"case {case.name!r}: "
                reason = str(exc)[len(prefix):] if str(exc).startswith(prefix) else str(exc)
                LOG.warning("skipping case %s: %s", case.name, reason)
                evaluator.skip(case.name, reason)
            bar.update(1)
    return _result(evaluator, aggregation, methods)


def evaluate_authors_files(pred_paths: Sequence[str | os.PathLike], gt_path: str | os.PathLike, *, bins: int = 10,
                           min_depth: float = 1e-3, max_depth: float = 50.0, fill_invalid: bool = False,
                           aggregation: str = "dataset-bins", scale_factor: float = AUTHORS_SCALE_FACTOR,
                           progress: bool | None = False) -> EvaluationRun:
    """Score the authors' format: ``.npy`` disparities [N, h, w] (or [N, 1, h, w]) in their units, one
    file per method named by its stem, against the GT depths [N, H, W] of ``gt_path`` (memory-mapped)."""
    settings = _settings(bins, min_depth, max_depth, fill_invalid, aggregation)
    gts = load_array(Path(gt_path), "GT depths", mmap=True)
    if gts.ndim != 3:
        raise InputError(f"{gt_path}: GT depths must be [N, H, W], got shape {gts.shape}")
    names = unique_names([Path(p).stem for p in pred_paths])
    preds = {}
    for name, path in zip(names, pred_paths):
        arr = load_array(Path(path), "predictions", mmap=True)
        arr = arr[:, 0] if arr.ndim == 4 and arr.shape[1] == 1 else arr  # [N, 1, h, w] as test.py saves
        if arr.ndim != 3:
            raise InputError(f"{path}: predictions must be disparities [N, h, w], got shape {arr.shape}")
        if arr.shape[0] != gts.shape[0]:
            raise InputError(f"{path}: {arr.shape[0]} predictions but {gts.shape[0]} GT depth maps in {gt_path}; expected the same count")
        preds[name] = arr
    evaluator = DepthEvaluator(names, settings)
    with progress_bar(gts.shape[0], PROGRESS_LABEL, enabled=progress) as bar:
        for i in range(gts.shape[0]):
            gt = np.asarray(gts[i], dtype=np.float32)
            evaluator.add(gt, {n: authors_disparity_to_depth(np.asarray(a[i]), gt.shape, scale_factor) for n, a in preds.items()},
                          name=str(i))
            bar.update(1)
    return _result(evaluator, aggregation)
