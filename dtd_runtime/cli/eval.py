"""``dtd-eval``: the paper's unweighted (U) and depth-weighted (W) metrics over a dataset.

Methods (any number, scored in one pass on identical GT pixels):

- ``--model M.onnx`` (repeatable) and ``--backend sgm``: run :class:`dtd_runtime.stereo.StereoDepth`;
- ``--pred DIR``: precomputed ``*_depth.npy`` (metres) or ``*_disparity.npy`` (pixels) per case;
- ``--pred preds.npy --gt gt.npy``: the authors' format, disparities [N, h, w] in their units
  (depth = ``--scale-factor`` / (disp + 1e-6), default 23.998) and GT depths [N, H, W]; no ``--data``.

Disparity metrics (EPE px, bad-1 %, bad-3 %; :data:`dtd_runtime.metrics.DISPARITY_METRIC_NAMES`) are
scored beside the depth metrics wherever the GT is a disparity map (``n/a`` otherwise).

Outputs: the table on stdout, ``--json``, ``--csv``, ``--plot`` (PNG: GT histogram over the bins and
per-bin error curves per method). Errors are one line on stderr with the exit code of their class
(:mod:`dtd_runtime.errors`); ``--debug`` adds tracebacks.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from dtd_runtime.cli.common import ArgumentParser, run_cli
from dtd_runtime.errors import DTDError, InputError, ModelError, OutputError, UsageError
from dtd_runtime.geometry import depth_to_disparity, disparity_to_depth
from dtd_runtime.gt import Case, case_focal_baseline, check_npy_header, discover, load_gt_maps
from dtd_runtime.io import write_bytes_atomic
from dtd_runtime.metrics import (
    AGGREGATIONS,
    AUTHORS_SCALE_FACTOR,
    DISPARITY_METRIC_NAMES,
    METRIC_NAMES,
    DepthEvaluator,
    EvalSettings,
    EvaluationReport,
    authors_disparity_to_depth,
    disparity_at,
    resize_bilinear,
)

LOG = logging.getLogger("dtd_runtime.cli.eval")
METRIC_LABELS = ("AbsRel", "SqRel", "RMSE", "RMSElog", "d<1.25", "d<1.25^2", "d<1.25^3")
DISPARITY_LABELS = ("EPE", "bad-1", "bad-3")


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="dtd-eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", action="append", default=[], metavar="M.onnx", help="ONNX model to run (repeatable)")
    p.add_argument("--backend", choices=["sgm"], action="append", default=[], help="classical backend to run")
    p.add_argument("--pred", action="append", default=[], metavar="PATH",
                   help="folder of *_depth.npy / *_disparity.npy (with --data), or the authors' disparities .npy (with --gt); repeatable")
    p.add_argument("--gt", metavar="GT.npy", help="GT depths [N, H, W] (.npy): the authors' format, or the RobotCar layout's GT file")
    p.add_argument("--data", metavar="DIR", help="dataset folder: cases, KITTI or RobotCar layout (auto-detected)")
    p.add_argument("--split", metavar="FILE", help="RobotCar split file (rows 'timestamp chunk'); default *_test.txt in --data")
    p.add_argument("--scale-factor", type=float, default=AUTHORS_SCALE_FACTOR,
                   help="authors' format: depth = s / (disp + 1e-6) (default %(default)s)")
    p.add_argument("--aggregation", choices=AGGREGATIONS, default="dataset-bins",
                   help="weighted aggregation: dataset-bins (authors' code, paper tables) or per-image (paper's formula)")
    p.add_argument("--bins", type=int, default=10, help="depth bins over [0, max-depth) (default %(default)s)")
    p.add_argument("--min-depth", type=float, default=1e-3, help="metres, GT must be above (default %(default)s)")
    p.add_argument("--max-depth", type=float, default=50.0, help="metres, GT must be below (default %(default)s)")
    p.add_argument("--fill-invalid", action="store_true",
                   help="fill invalid predicted pixels along rows (KITTI devkit style) instead of scoring them as max-depth")
    p.add_argument("--threads", type=int, default=2, help="CPU threads for --model / --backend (default %(default)s)")
    p.add_argument("--json", metavar="OUT.json", help="write every number as JSON")
    p.add_argument("--csv", metavar="OUT.csv", help="write the U/W rows and the per-bin rows as CSV")
    p.add_argument("--plot", metavar="OUT.png", help="write the GT histogram and per-bin error curves (PNG)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--debug", action="store_true", help="tracebacks and debug logging")
    return p


# --------------------------------------------------------------------------- progress


def _progress(total: int, enabled: bool):
    """The shared :mod:`dtd_runtime.progress` bar when present, else a minimal one; drawn only on a TTY."""
    try:
        from dtd_runtime.progress import Progress
    except ImportError:
        return _MiniProgress(total, enabled and sys.stderr.isatty())
    return Progress(total, "dtd-eval", enabled=None if enabled else False)


class _MiniProgress:
    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled, self.done = max(total, 1), enabled, 0

    def update(self, n: int = 1) -> None:
        self.done += n
        if self.enabled:
            filled = 30 * self.done // self.total
            sys.stderr.write(f"\rdtd-eval [{'#' * filled}{'.' * (30 - filled)}] {self.done}/{self.total}")
            sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


# --------------------------------------------------------------------------- methods


def _unique_names(names: Sequence[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}#{seen[n]}")
    return out


def _load_array(path: Path, what: str, mmap: bool = False) -> np.ndarray:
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


def _find_prediction(folder: Path, case: Case) -> tuple[Path, str] | None:
    """A case's prediction in a dtd-infer output folder: (path, "depth" | "disparity")."""
    for kind in ("depth", "disparity"):
        for candidate in (folder / f"{case.name}_{kind}.npy", folder / case.name / f"{case.left.stem}_{kind}.npy",
                          folder / case.name / f"{kind}.npy"):
            if candidate.is_file():
                return candidate, kind
    return None


def _prediction_maps(path: Path, kind: str, case: Case, gt_shape: tuple[int, int], need_disparity: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Depth (m, at its own size or the GT's) and, when ``need_disparity``, disparity (px at the GT size)."""
    arr = _load_array(path, "prediction")
    arr = arr[0] if arr.ndim == 3 and arr.shape[0] == 1 else arr
    if arr.ndim != 2:
        raise InputError(f"{path}: prediction must be a 2-D map, got shape {arr.shape}")
    arr = arr.astype(np.float32)
    if kind == "depth":  # depth resized (values kept) to the GT size, then d = fx * B / Z - doffs
        disp = depth_to_disparity(resize_bilinear(arr, gt_shape), *case_focal_baseline(case)) if need_disparity else None
        return arr, disp
    # disparity in pixels of its own width: rescale values to the GT width before converting
    disp = disparity_at(arr, gt_shape)
    return disparity_to_depth(disp, *case_focal_baseline(case)), disp


class _Runner:
    """Runs one model / backend, one StereoDepth per distinct calibration."""

    def __init__(self, model: str | None, backend: str | None, threads: int) -> None:
        from dtd_runtime.stereo import StereoDepth  # lazy: only this path needs the runtime

        self._cls, self.model, self.backend, self.threads = StereoDepth, model, backend, threads
        self._engines: dict = {}
        if model is not None and not Path(model).is_file():
            raise UsageError(f"--model {model!r}: no such file")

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
            self._engines[key] = self._cls(model=self.model, backend=self.backend, calibration=make(), threads=self.threads)
        return self._engines[key].predict(left, right)


def _read_pair(case: Case) -> tuple[np.ndarray, np.ndarray]:
    from dtd_runtime.image import read_image

    left, right = read_image(case.left), read_image(case.right)
    if case.keep_rows < 1.0:  # RobotCar: the bonnet fills the bottom fifth (authors: (4 * H) // 5)
        rows = (4 * left.shape[0]) // 5 if case.keep_rows == 0.8 else int(left.shape[0] * case.keep_rows)
        left, right = left[:rows], right[:rows]
    return left, right


# --------------------------------------------------------------------------- evaluation


def evaluate_authors_files(pred_paths: Sequence[str], gt_path: str, settings: EvalSettings, scale_factor: float,
                           show_progress: bool) -> DepthEvaluator:
    gts = _load_array(Path(gt_path), "GT depths", mmap=True)
    if gts.ndim != 3:
        raise InputError(f"{gt_path}: GT depths must be [N, H, W], got shape {gts.shape}")
    names = _unique_names([Path(p).stem for p in pred_paths])
    preds = {}
    for name, path in zip(names, pred_paths):
        arr = _load_array(Path(path), "predictions", mmap=True)
        arr = arr[:, 0] if arr.ndim == 4 and arr.shape[1] == 1 else arr  # [N, 1, h, w] as test.py saves
        if arr.ndim != 3:
            raise InputError(f"{path}: predictions must be disparities [N, h, w], got shape {arr.shape}")
        if arr.shape[0] != gts.shape[0]:
            raise InputError(f"{path}: {arr.shape[0]} predictions but {gts.shape[0]} GT depth maps in {gt_path}; expected the same count")
        preds[name] = arr
    evaluator = DepthEvaluator(names, settings)
    bar = _progress(gts.shape[0], show_progress)
    for i in range(gts.shape[0]):
        gt = np.asarray(gts[i], dtype=np.float32)
        evaluator.add(gt, {n: authors_disparity_to_depth(np.asarray(a[i]), gt.shape, scale_factor) for n, a in preds.items()}, name=str(i))
        bar.update(1)
    bar.close()
    return evaluator


def evaluate_dataset(args: argparse.Namespace, settings: EvalSettings) -> DepthEvaluator:
    dataset = discover(args.data, gt_file=args.gt, split_file=args.split)
    sources: list[tuple[str, object]] = []
    for model in args.model:
        sources.append((Path(model).stem, ("model", model)))
    for backend in args.backend:
        sources.append((backend, ("backend", backend)))
    for pred in args.pred:
        if not Path(pred).is_dir():
            raise UsageError(f"--pred {pred!r} with --data must be a folder of *_depth.npy / *_disparity.npy")
        sources.append((Path(pred).name, ("pred", Path(pred))))
    if not sources:
        raise UsageError("nothing to evaluate: give --model, --backend sgm or --pred")
    names = _unique_names([n for n, _ in sources])
    runners = {}
    for name, (kind, value) in zip(names, [s for _, s in sources]):
        if kind == "model":
            runners[name] = _Runner(value, None, args.threads)
        elif kind == "backend":
            runners[name] = _Runner(None, value, args.threads)
    evaluator = DepthEvaluator(names, settings)
    for name, reason in dataset.skipped:
        evaluator.skip(name, reason)
    bar = _progress(len(dataset.cases), not args.no_progress)
    for case in dataset.cases:
        try:
            gt, gt_disp = load_gt_maps(case)
            preds, disps = {}, {}
            pair = None
            for name, (kind, value) in zip(names, [s for _, s in sources]):
                if kind == "pred":
                    found = _find_prediction(value, case)
                    if found is None:
                        raise InputError(f"no prediction for it in {value}")
                    preds[name], disps[name] = _prediction_maps(found[0], found[1], case, gt.shape, gt_disp is not None)
                else:
                    pair = pair or _read_pair(case)
                    result = runners[name].predict(case, *pair)
                    preds[name] = np.asarray(result.depth, dtype=np.float32)
                    if gt_disp is not None:
                        disps[name] = disparity_at(result.disparity, gt.shape)  # px of the GT width
            evaluator.add(gt, preds, name=case.name, gt_disparity=gt_disp, disparities=disps if gt_disp is not None else None)
        except DTDError as exc:
            if isinstance(exc, (UsageError, ModelError)):
                raise  # not a property of this case
            prefix = f"case {case.name!r}: "
            reason = str(exc)[len(prefix):] if str(exc).startswith(prefix) else str(exc)
            LOG.warning("skipping case %s: %s", case.name, reason)
            evaluator.skip(case.name, reason)
        bar.update(1)
    bar.close()
    return evaluator


# --------------------------------------------------------------------------- outputs


def _bin_label(settings: EvalSettings, b: int) -> str:
    edges = settings.bin_edges
    return f"[{edges[b]:g},{edges[b + 1]:g})"


def _disparity_cells(m, row: str) -> str:
    """The EPE / bad-1 / bad-3 cells of a table row: on the U row only (they have no W variant)."""
    if row != "U":
        return ""
    if m.disparity is None:
        return " ".join(f"{'n/a':>8}" for _ in DISPARITY_METRIC_NAMES)
    return " ".join(f"{m.disparity[k]:8.4f}" for k in DISPARITY_METRIC_NAMES)


def format_table(report: EvaluationReport) -> str:
    s = report.settings
    width = max([len(m.method) for m in report.methods] + [6])
    head = f"{'':2} {'method':<{width}} | " + " ".join(f"{x:>8}" for x in METRIC_LABELS[:4]) + " | " + \
        " ".join(f"{x:>9}" for x in METRIC_LABELS[4:]) + " | coverage | " + " ".join(f"{x:>8}" for x in DISPARITY_LABELS)
    lines = [
        f"dtd-eval: {report.images} images, GT depth in ({s.min_depth:g}, {s.max_depth:g}) m, "
        f"{s.bins} bins of {s.max_depth / s.bins:g} m, W aggregation: {report.aggregation}, invalid predictions: "
        f"{'filled along rows' if s.fill_invalid else 'scored as max depth'}",
        head,
        "-" * len(head),
    ]
    for row in ("U", "W"):
        for m in report.methods:
            values = m.unweighted if row == "U" else m.weighted
            lines.append(f"{row:2} {m.method:<{width}} | " + " ".join(f"{values[k]:8.4f}" for k in METRIC_NAMES[:4]) + " | " +
                         " ".join(f"{values[k]:9.4f}" for k in METRIC_NAMES[4:]) + (f" | {m.coverage:8.1%} | " + _disparity_cells(m, row)).rstrip())
    lines.append(f"EPE (px), bad-1, bad-3 (% of pixels off by > 1 / > 3 px): disparity at the GT resolution, "
                 f"{report.methods[0].disparity_images} of {report.images} images with a disparity GT, invalid predictions as disparity 0")
    empty = report.methods[0].empty_bins
    if empty:
        lines.append("empty bins, left out of W: " + ", ".join(_bin_label(s, b) for b in empty))
    if report.skipped:
        lines.append(f"skipped: {len(report.skipped)} (" + "; ".join(n for n, _ in report.skipped) + ")")
    return "\n".join(lines)


def report_dict(report: EvaluationReport, other: EvaluationReport | None = None) -> dict:
    """Every number of the report as plain JSON types (no NaN: empty bins are null)."""
    s = report.settings
    by_method = {m.method: m for m in other.methods} if other is not None else {}
    methods = []
    for m in report.methods:
        weighted_by = {report.aggregation: m.weighted}
        if m.method in by_method:
            weighted_by[other.aggregation] = by_method[m.method].weighted
        per_image_disparity = dict(m.per_image_disparity)
        methods.append({
            "method": m.method,
            "images": m.images,
            "coverage": m.coverage,
            "unweighted": m.unweighted,
            "weighted": m.weighted,
            "weighted_by_aggregation": weighted_by,
            "bins": [{"bin": b, "range_m": [float(s.bin_edges[b]), float(s.bin_edges[b + 1])],
                      "metrics": m.bin_means.get(b)} for b in range(s.bins)],
            "empty_bins": list(m.empty_bins),
            "disparity": m.disparity,
            "disparity_images": m.disparity_images,
            "per_image": [{"image": n, **v, **per_image_disparity.get(n, {})} for n, v in m.per_image],
        })
    return {
        "metrics": list(METRIC_NAMES),
        "disparity_metrics": list(DISPARITY_METRIC_NAMES),
        "settings": {"min_depth": s.min_depth, "max_depth": s.max_depth, "bins": s.bins, "fill_invalid": s.fill_invalid,
                     "bin_edges": [float(e) for e in s.bin_edges]},
        "aggregation": report.aggregation,
        "images": report.images,
        "gt_histogram": [int(c) for c in report.gt_histogram],
        "skipped": [{"image": n, "reason": r} for n, r in report.skipped],
        "methods": methods,
    }


def format_csv(report: EvaluationReport) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["method", "row", "aggregation", "gt_pixels", *METRIC_NAMES, *DISPARITY_METRIC_NAMES])
    for m in report.methods:
        disparity = [f"{m.disparity[k]:.9g}" if m.disparity else "" for k in DISPARITY_METRIC_NAMES]  # U row only
        writer.writerow([m.method, "U", "", int(report.gt_histogram.sum()), *(f"{m.unweighted[k]:.9g}" for k in METRIC_NAMES), *disparity])
        blank = [""] * len(DISPARITY_METRIC_NAMES)
        writer.writerow([m.method, "W", report.aggregation, int(report.gt_histogram.sum()), *(f"{m.weighted[k]:.9g}" for k in METRIC_NAMES), *blank])
        for b, values in sorted(m.bin_means.items()):
            writer.writerow([m.method, f"bin{_bin_label(report.settings, b)}", "", int(report.gt_histogram[b]),
                             *(f"{values[k]:.9g}" for k in METRIC_NAMES), *blank])
    return buf.getvalue()


_COLORS = ((200, 80, 30), (40, 40, 220), (30, 160, 30), (160, 40, 160), (20, 150, 200), (90, 90, 90))  # BGR


def _axes(img: np.ndarray, box: tuple[int, int, int, int], title: str, ymax: float, ylabel: str, xlabels: list[str]) -> None:
    x0, y0, x1, y1 = box
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    cv2.putText(img, title, (x0, y0 - 12), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    for i in range(5):
        v = ymax * i / 4
        y = int(y1 - (y1 - y0) * i / 4)
        cv2.line(img, (x0 - 4, y), (x0, y), (0, 0, 0), 1)
        if i:
            cv2.line(img, (x0 + 1, y), (x1 - 1, y), (225, 225, 225), 1)
        cv2.putText(img, f"{v:.3g}", (x0 - 48, y + 4), font, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (x0 - 48, y0 - 30 + 14), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    n = len(xlabels)
    for b, label in enumerate(xlabels):
        x = int(x0 + (x1 - x0) * (b + 0.5) / n)
        cv2.putText(img, label, (x - 14, y1 + 16 + 12 * (b % 2)), font, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "GT depth bin (m)", ((x0 + x1) // 2 - 55, y1 + 44), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)


def render_plot(report: EvaluationReport, metrics: Sequence[str] = ("abs_rel", "rmse")) -> np.ndarray:
    """BGR uint8 figure: (a) share of GT pixels per depth bin, then one panel of per-bin curves per
    metric in ``metrics``, one line per method (empty bins have no point)."""
    s = report.settings
    panels = 1 + len(metrics)
    pw, ph, margin = 380, 300, 70
    img = np.full((ph + 2 * margin + 20, panels * (pw + margin) + margin, 3), 255, np.uint8)
    labels = [f"{s.bin_edges[b]:g}-{s.bin_edges[b + 1]:g}" for b in range(s.bins)]
    share = report.gt_histogram / max(1, int(report.gt_histogram.sum()))
    top = margin
    box = (margin, top, margin + pw, top + ph)
    ymax = float(share.max()) * 1.1 or 1.0
    _axes(img, box, "(a) GT pixels per depth bin", ymax * 100, "%", labels)
    for b in range(s.bins):
        bx0 = int(box[0] + pw * (b + 0.15) / s.bins)
        bx1 = int(box[0] + pw * (b + 0.85) / s.bins)
        by = int(box[3] - ph * share[b] / ymax)
        cv2.rectangle(img, (bx0, by), (bx1, box[3] - 1), (180, 130, 70), -1)
    for p, metric in enumerate(metrics, start=1):
        x0 = margin + p * (pw + margin)
        box = (x0, top, x0 + pw, top + ph)
        values = [v[metric] for m in report.methods for v in m.bin_means.values()]
        ymax = max(values) * 1.1 if values and max(values) > 0 else 1.0
        _axes(img, box, f"({chr(ord('a') + p)}) {metric} per depth bin", ymax, metric, labels)
        for k, m in enumerate(report.methods):
            color = _COLORS[k % len(_COLORS)]
            pts = [(int(x0 + pw * (b + 0.5) / s.bins), int(box[3] - ph * m.bin_means[b][metric] / ymax)) if b in m.bin_means else None
                   for b in range(s.bins)]
            for a, c in zip(pts, pts[1:]):
                if a is not None and c is not None:
                    cv2.line(img, a, c, color, 2, cv2.LINE_AA)
            for pt in pts:
                if pt is not None:
                    cv2.circle(img, pt, 4, color, -1, cv2.LINE_AA)
            cv2.putText(img, m.method, (x0 + 8, top + 18 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
    return img


def write_outputs(args: argparse.Namespace, report: EvaluationReport, other: EvaluationReport) -> None:
    outputs = []
    if args.json:
        outputs.append((args.json, json.dumps(report_dict(report, other), indent=1, allow_nan=False).encode() + b"\n"))
    if args.csv:
        outputs.append((args.csv, format_csv(report).encode()))
    if args.plot:
        if not str(args.plot).lower().endswith(".png"):
            raise UsageError(f"--plot {args.plot!r}: expected a .png path")
        ok, png = cv2.imencode(".png", render_plot(report))
        if not ok:
            raise OutputError(f"{args.plot}: PNG encoding failed")
        outputs.append((args.plot, png.tobytes()))
    for path, data in outputs:
        write_bytes_atomic(path, data)


def run(args: argparse.Namespace) -> int:
    settings = EvalSettings(min_depth=args.min_depth, max_depth=args.max_depth, bins=args.bins, fill_invalid=args.fill_invalid)
    if args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}")
    pred_files = [p for p in args.pred if not Path(p).is_dir()]
    if pred_files and args.data is None:
        if args.gt is None:
            raise UsageError("--pred FILE.npy (the authors' format) needs --gt GT.npy")
        if args.model or args.backend or len(pred_files) != len(args.pred):
            raise UsageError("the authors' format (--pred FILE.npy --gt GT.npy) takes only .npy predictions, no --model/--backend/folders")
        evaluator = evaluate_authors_files(pred_files, args.gt, settings, args.scale_factor, not args.no_progress)
    elif args.data is None:
        raise UsageError("give --data DIR (with --model, --backend sgm or --pred DIR), or --pred preds.npy --gt gt.npy")
    else:
        evaluator = evaluate_dataset(args, settings)
    report = evaluator.report(args.aggregation)
    other = evaluator.report(next(a for a in AGGREGATIONS if a != args.aggregation))
    print(format_table(report))
    write_outputs(args, report, other)
    return 0


def _run_timed(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    code = run(args)
    LOG.debug("done in %.1f s", time.perf_counter() - started)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("dtd-eval", build_parser(), _run_timed, argv, log_format="dtd-eval: %(levelname)s: %(message)s")


if __name__ == "__main__":
    sys.exit(main())
