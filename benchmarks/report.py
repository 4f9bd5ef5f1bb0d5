"""Rewrite the generated tables of benchmarks/README.md (and models/README.md) from the result JSON.

    python -m benchmarks.report [--check]

Each table sits between ``<!-- BEGIN generated:NAME -->`` and ``<!-- END generated:NAME -->``
and is rendered from the newest ``benchmarks/results/*.json`` of its kind (the newest date in
the file names), with the renderer of the script that wrote it where it has one
(``benchmarks.latency.render_table``, ``benchmarks.sgm_accuracy.markdown``,
``benchmarks.parity_table.render_table``). Text outside the markers is left alone.
``--check`` rewrites nothing and exits 1 when a table is out of date.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
METRICS = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"]


def newest(pattern: str) -> list[Path]:
    """The files matching ``pattern`` in results/ that carry the newest date (YYYY-MM-DD) in their name."""
    files = sorted(RESULTS.glob(pattern))
    dates = {p: m.group(0) for p in files if (m := re.search(r"\d{4}-\d{2}-\d{2}", p.name))}
    if not dates:
        return files[-1:]
    last = max(dates.values())
    return [p for p in files if dates.get(p) == last]


def _load(pattern: str) -> dict:
    files = newest(pattern)
    if not files:
        raise FileNotFoundError(f"no {RESULTS / pattern}")
    return json.loads(files[-1].read_text())


def latency() -> str:
    from benchmarks.latency import render_table

    return render_table(newest("latency_*.json"))


def stages() -> str:
    """onnxruntime profiler time per stage, unfused and fused fp32 (benchmarks/stages.py)."""
    unfused, fused = _load("stages_*_fp32-unfused_*.json"), _load("stages_*_fp32_*.json")
    peak = fused["peak_gflops"]
    lines = ["| stage | unfused fp32 (ms) | fused fp32 (ms) | share | GFLOP | GFLOP/s (fused) | "
             f"of {peak:.0f} GFLOP/s peak |", "|---|---|---|---|---|---|---|"]
    slow = {r["stage"]: r for r in unfused["stages"]}
    for r in fused["stages"]:
        lines.append(f"| {r['stage']} | {slow[r['stage']]['seconds'] * 1e3:.0f} | {r['seconds'] * 1e3:.0f} | "
                     f"{r['share']:.1%} | {r['gflop']:.1f} | {r['gflops_per_s']:.0f} | {r['gflops_per_s'] / peak:.0%} |")
    t_slow, t = (sum(r["seconds"] for r in d["stages"]) for d in (unfused, fused))
    gflop = sum(r["gflop"] for r in fused["stages"])
    lines.append(f"| total kernel time | {t_slow * 1e3:.0f} | {t * 1e3:.0f} | | {gflop:.0f} | {gflop / t:.0f} | "
                 f"{gflop / t / peak:.0%} |")
    return "\n".join(lines)


def stages_openvino() -> str:
    """OpenVINO per-node counters per stage, fp32 and bf16 (benchmarks/stages.py --backend openvino)."""
    f32, bf16 = _load("stages_*_openvino-fp32_*.json"), _load("stages_*_openvino-bf16_*.json")
    peak = f32["peak_gflops"]

    def rate(r):  # GFLOP/s only where the stage has FLOPs and OpenVINO reports its own time
        return r["gflops_per_s"] if r["gflop"] >= 1 and r["seconds"] >= 2e-3 else None

    lines = [f"| stage | OpenVINO fp32 (ms) | GFLOP/s | of {peak:.0f} GFLOP/s fp32 peak | OpenVINO bf16 (ms) | GFLOP/s |",
             "|---|---|---|---|---|---|"]
    half = {r["stage"]: r for r in bf16["stages"]}
    for r in f32["stages"]:
        b = half[r["stage"]]
        a, c = rate(r), rate(b)
        lines.append(f"| {r['stage']} | {r['seconds'] * 1e3:.0f} | {'-' if a is None else f'{a:.0f}'} | "
                     f"{'-' if a is None else f'{a / peak:.0%}'} | {b['seconds'] * 1e3:.0f} | "
                     f"{'-' if c is None else f'{c:.0f}'} |")
    gflop = sum(r["gflop"] for r in f32["stages"])
    t, tb = (sum(r["seconds"] for r in d["stages"]) for d in (f32, bf16))
    lines.append(f"| total | {t * 1e3:.0f} | {gflop / t:.0f} | {gflop / t / peak:.0%} | {tb * 1e3:.0f} | {gflop / tb:.0f} |")
    return "\n".join(lines)


def ceiling() -> str:
    """Best isolated kernel time per stage (python -m benchmarks.ceiling)."""
    c = _load("ceiling_*.json")
    lines = ["| stage | GFLOP | best kernels (ms) | GFLOP/s |", "|---|---|---|---|"]
    for r in c["stages"]:
        lines.append(f"| {r['stage']} | {r['gflop']:.1f} | {r['seconds'] * 1e3:.0f} | {r['gflops_per_s']:.0f} |")
    lines.append(f"| total (lower bound) | {c['total_gflop']:.1f} | {c['total_seconds'] * 1e3:.0f} | "
                 f"{c['total_gflops_per_s']:.0f} |")
    return "\n".join(lines)


def eval_sgm() -> str:
    """dtd-eval --backend sgm on the shared pairs, invalid pixels as 50 m and filled (eval_sgm.sh)."""
    lines = ["| SGM invalid pixels | | AbsRel | SqRel | RMSE | RMSElog | δ<1.25 | δ<1.25² | δ<1.25³ | coverage |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for label, name in (("scored as 50 m (authors')", "eval_sgm.json"), ("filled along rows", "eval_sgm_filled.json")):
        m = json.loads((RESULTS / name).read_text())["methods"][0]
        rows = [("U", m["unweighted"], f"{m['coverage']:.1%}")]
        rows += [(f"W ({agg})", m["weighted_by_aggregation"][agg], "") for agg in ("dataset-bins", "per-image")]
        for k, (kind, values, coverage) in enumerate(rows):
            cells = " | ".join(f"{values[n]:.4f}" for n in METRICS)
            lines.append(f"| {label if k == 0 else ''} | {kind} | {cells} | {coverage} |")
    return "\n".join(lines)


def sgm_accuracy() -> str:
    from benchmarks.sgm_accuracy import markdown

    return markdown(_load("sgm_accuracy_*.json")["cases"])


def parity() -> str:
    from benchmarks.parity_table import render_table

    return render_table(_load("parity_*.json"))


TABLES: dict[Path, dict[str, Callable[[], str]]] = {
    HERE / "README.md": {"latency": latency, "stages": stages, "stages-openvino": stages_openvino,
                         "ceiling": ceiling, "eval-sgm": eval_sgm, "sgm-accuracy": sgm_accuracy},
    HERE.parent / "models" / "README.md": {"parity": parity},
}


def rewrite(text: str, name: str, table: str) -> str:
    """``text`` with the region NAME replaced by ``table``; KeyError when the markers are missing."""
    pattern = re.compile(rf"(<!-- BEGIN generated:{re.escape(name)} -->\n).*?(\n<!-- END generated:{re.escape(name)} -->)",
                         re.S)
    if not pattern.search(text):
        raise KeyError(f"no generated:{name} region")
    return pattern.sub(lambda m: m.group(1) + table + m.group(2), text, count=1)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="exit 1 if a table is out of date; write nothing")
    args = p.parse_args(argv)
    from dtd_runtime.io import write_bytes_atomic

    stale = []
    for path, tables in TABLES.items():
        old = path.read_text()
        new = old
        for name, render in tables.items():
            new = rewrite(new, name, render())
        if new != old:
            stale.append(path)
            if not args.check:
                write_bytes_atomic(path, new.encode())
    for path in stale:
        print(f"{'out of date' if args.check else 'rewritten'}: {path.relative_to(HERE.parent)}", file=sys.stderr)
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    raise SystemExit(main())
