"""Reports of an evaluation: the text table, JSON, CSV and the plot (matplotlib, optional extra ``[plot]``).

- :func:`format_table`: what ``dtd-eval`` prints; with a published table of the paper
  (:mod:`dtd_runtime.evaluation.paper`, ``--paper``) its rows follow ours, in a block of their own
  labelled "published" (:func:`format_published`);
- :func:`report_dict`: every number as plain JSON types (no NaN: empty bins are null); the published
  rows, when given, under their own key ``published``;
- :func:`format_csv`: U, W and per-bin rows, with the disparity metrics on the U row;
- :func:`render_plot`: PNG bytes of (a) the share of GT pixels per depth bin and per-bin curves of
  ``abs_rel`` and ``rmse`` per method (Figure 3 of the paper); needs matplotlib (imported on use,
  drawn on its Agg canvas without pyplot): ``pip install "dtd-runtime[plot]"``;
- :func:`write_reports`: the requested files of an :class:`~dtd_runtime.evaluation.EvaluationRun`,
  each written atomically.
"""

from __future__ import annotations

import csv
import io
import json
import os
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

from dtd_runtime.errors import UsageError, require_extra
from dtd_runtime.io.files import write_bytes_atomic
from dtd_runtime.evaluation.metrics import DISPARITY_METRIC_NAMES, METRIC_NAMES, EvalSettings, EvaluationReport, MethodResult
from dtd_runtime.evaluation.paper import CITATION, PAPER_SETTINGS, PublishedTable

if TYPE_CHECKING:
    from dtd_runtime.evaluation.evaluate import EvaluationRun

METRIC_LABELS = ("AbsRel", "SqRel", "RMSE", "RMSElog", "d<1.25", "d<1.25^2", "d<1.25^3")
DISPARITY_LABELS = ("EPE", "bad-1", "bad-3")


def _bin_label(settings: EvalSettings, b: int) -> str:
    edges = settings.bin_edges
    return f"[{edges[b]:g},{edges[b + 1]:g})"


def _disparity_cells(m: MethodResult, row: str) -> str:
    """The EPE / bad-1 / bad-3 cells of a table row: on the U row only (they have no W variant)."""
    if row != "U":
        return ""
    if m.disparity is None:
        return " ".join(f"{'n/a':>8}" for _ in DISPARITY_METRIC_NAMES)
    return " ".join(f"{m.disparity[k]:8.4f}" for k in DISPARITY_METRIC_NAMES)


#: what follows a published method's name in the table
PUBLISHED_SUFFIX = " (published)"


def _metric_head(width: int) -> str:
    return f"{'':2} {'method':<{width}} | " + " ".join(f"{x:>8}" for x in METRIC_LABELS[:4]) + " | " + \
        " ".join(f"{x:>9}" for x in METRIC_LABELS[4:])


def format_table(report: EvaluationReport, published: PublishedTable | None = None) -> str:
    """The text table: one U and one W row per method, then notes (disparity metrics, empty bins, skipped);
    then, with ``published``, the paper's rows in the same columns (:func:`format_published`)."""
    s = report.settings
    width = max([len(m.method) for m in report.methods] + [6] +
                [len(r.method) + len(PUBLISHED_SUFFIX) for r in (published.rows if published else ())])
    head = _metric_head(width) + " | coverage | " + " ".join(f"{x:>8}" for x in DISPARITY_LABELS)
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
    if published is not None:
        lines += ["", format_published(published, width, report)]
    return "\n".join(lines)


def format_published(table: PublishedTable, width: int = 0, report: EvaluationReport | None = None) -> str:
    """The paper's rows of ``table`` in :func:`format_table`'s columns (method column ``width`` wide at
    least), under a line saying where they come from; "-" where the paper printed no value. With
    ``report``: a note when its settings are not the paper's (the rows then do not compare)."""
    width = max([width, 6] + [len(r.method) + len(PUBLISHED_SUFFIX) for r in table.rows])
    head = _metric_head(width)
    lines = [f"published: {table.caption} As printed in {CITATION}, not computed here.", head, "-" * len(head)]
    for r in table.rows:
        cells = [f"{'-':>{w}}" if r.values[k] is None else f"{r.values[k]:{w}.3f}"
                 for k, w in zip(METRIC_NAMES, (8, 8, 8, 8, 9, 9, 9))]
        lines.append(f"{r.metric:2} {r.method + PUBLISHED_SUFFIX:<{width}} | " + " ".join(cells[:4]) + " | " + " ".join(cells[4:]))
    if report is not None:
        s = report.settings
        ours = {"min_depth": s.min_depth, "max_depth": s.max_depth, "bins": s.bins, "aggregation": report.aggregation}
        differ = [f"{k} {ours[k]:g}" if not isinstance(ours[k], str) else f"{k} {ours[k]}"
                  for k in PAPER_SETTINGS if ours[k] != PAPER_SETTINGS[k]]
        if differ:
            lines.append(f"note: this run's {', '.join(differ)} differ from the paper's (1e-3 < depth < 50 m, 10 bins, "
                         "W by dataset-bins): the published rows do not compare with the rows above")
    return "\n".join(lines)


def report_dict(report: EvaluationReport, other: EvaluationReport | None = None,
                runs: Mapping[str, Mapping] | None = None, published: PublishedTable | None = None) -> dict:
    """Every number of the report as plain JSON types (no NaN: empty bins are null); ``runs``
    (``EvaluationRun.runs``): what each method ran, its ``run`` entry (with ``fast``: the
    configuration ``precision="fast"`` chose and its contract figures); ``published``: the paper's
    rows, under the key ``published`` (:meth:`~dtd_runtime.evaluation.paper.PublishedTable.to_dict`),
    never in ``methods``."""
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
        if runs and m.method in runs:
            methods[-1]["run"] = dict(runs[m.method])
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
        **({"published": published.to_dict()} if published is not None else {}),
    }


def format_csv(report: EvaluationReport) -> str:
    """CSV: per method the U row (with EPE, bad-1, bad-3 where known), the W row and one row per non-empty bin."""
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


def require_matplotlib() -> None:
    """Raise :class:`UsageError` naming the ``[plot]`` extra when matplotlib is not installed."""
    require_extra("matplotlib", "the plot (--plot)", "plot")


def render_plot(report: EvaluationReport, metrics: Sequence[str] = ("abs_rel", "rmse")) -> bytes:
    """PNG bytes: (a) share of GT pixels per depth bin, then one panel of per-bin curves per metric in
    ``metrics``, one line per method (empty bins have no point). Needs matplotlib."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    s = report.settings
    centers = (s.bin_edges[:-1] + s.bin_edges[1:]) / 2  # [bins] m
    width = float(s.bin_edges[1] - s.bin_edges[0])
    fig = Figure(figsize=(4.2 * (1 + len(metrics)), 3.8), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 1 + len(metrics), squeeze=False)[0]
    share = 100.0 * report.gt_histogram / max(1, int(report.gt_histogram.sum()))
    axes[0].bar(centers, share, width=0.7 * width, color="#4682b4")
    axes[0].set(title="(a) GT pixels per depth bin", ylabel="% of GT pixels")
    for p, metric in enumerate(metrics, start=1):
        for m in report.methods:
            values = [m.bin_means[b][metric] if b in m.bin_means else np.nan for b in range(s.bins)]
            axes[p].plot(centers, values, marker="o", label=m.method)  # NaN breaks the line at empty bins
        axes[p].set(title=f"({chr(ord('a') + p)}) {metric} per depth bin", ylabel=metric)
        axes[p].legend(fontsize="small")
    for ax in axes:
        ax.set_xticks(s.bin_edges)
        ax.set_xlabel("GT depth (m)")
        ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def check_plot_path(path: str | os.PathLike) -> None:
    """:class:`UsageError` unless ``path`` ends in .png and matplotlib is installed."""
    if not str(path).lower().endswith(".png"):
        raise UsageError(f"--plot {str(path)!r}: expected a .png path")
    require_matplotlib()


def write_reports(result: "EvaluationRun", *, json_path: str | os.PathLike | None = None,
                  csv_path: str | os.PathLike | None = None, plot_path: str | os.PathLike | None = None,
                  published: PublishedTable | None = None) -> None:
    """Write the requested reports of ``result`` (JSON with both aggregations, and ``published`` under its
    own key); each file atomically, all encoded before the first is written."""
    outputs = []
    if json_path:
        body = report_dict(result.report, result.other, result.runs, published)
        outputs.append((json_path, json.dumps(body, indent=1, allow_nan=False).encode() + b"\n"))
    if csv_path:
        outputs.append((csv_path, format_csv(result.report).encode()))
    if plot_path:
        check_plot_path(plot_path)
        outputs.append((plot_path, render_plot(result.report)))
    for path, data in outputs:
        write_bytes_atomic(path, data)
