"""Evaluation: the paper's weighted depth metrics over a dataset folder (``dtd-eval``).

:func:`evaluate` scores one or more :class:`Method` s on the same pixels of a :class:`Dataset`
(:func:`discover` finds case folders, KITTI, RobotCar and MS2 layouts); :mod:`.metrics` holds the
metrics themselves, exact against the authors' code; :mod:`.reporting` writes tables, JSON, CSV
and plots; :mod:`.robotcar` and :mod:`.ms2` the authors' RobotCar and MS2 conventions;
:mod:`.paper` the paper's published Tables I and II (``dtd-eval --paper``).
"""

from dtd_runtime.evaluation.datasets import Case, Dataset, discover
# EvaluationResult: EvaluationRun's former name, importable but not in __all__
from dtd_runtime.evaluation.evaluate import (EvaluationResult, EvaluationRun, Method, evaluate,  # noqa: F401
                                             evaluate_authors_files)
from dtd_runtime.evaluation.metrics import (AGGREGATIONS, METRIC_NAMES, DepthEvaluator, EvalSettings,
                                            EvaluationReport, ImageScores, MethodResult, aggregate, compute_errors,
                                            evaluate_authors, score_image)

__all__ = ["AGGREGATIONS", "METRIC_NAMES", "Case", "Dataset", "DepthEvaluator", "EvalSettings", "EvaluationReport",
           "EvaluationRun", "ImageScores", "Method", "MethodResult", "aggregate", "compute_errors", "discover",
           "evaluate", "evaluate_authors", "evaluate_authors_files", "score_image"]
