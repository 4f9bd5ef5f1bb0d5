"""Rewrite the generated tables of benchmarks/README.md, README.md and docs/ from the result JSON.

    python -m benchmarks.report [--check]

Each table sits between ``<!-- BEGIN generated:NAME -->`` and ``<!-- END generated:NAME -->``
and is rendered from the newest ``benchmarks/results/*.json`` of its kind (the newest date in
the file names), with the renderer of the script that wrote it where it has one
(``benchmarks.latency.render_table``, ``benchmarks.sgm_accuracy.markdown``,
``benchmarks.parity_table.render_table``); a machine's tables read the files with its tag (``MACHINES``,
the one place that names machines). Text outside the markers is left alone.
``--check`` rewrites nothing and exits 1 when a table is out of date.
"""

from __future__ import annotations

import argparse
import functools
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


#: The machines of benchmarks/README.md's sections: section -> the tag in the result file names
#: (``<name>_<tag>_..._<date>.json``, the machine table at the top of benchmarks/README.md). The
#: renderers below take the tag; TABLES, at the end, says which section each region renders. A new
#: machine is a row here and its regions in TABLES and the README.
MACHINES = {
    "intel": "intel-xeon-processor-2c",  # Intel Xeon with AMX, 2026-12-13 to 15; its tables stay as measured
    "amd": "amd-epyc-2c",  # AMD EPYC Zen 3 (AVX2 only), 2026-12-17: the reference machine of README.md
    "zen4": "amd-epyc-family25-avx512bf16-2c",  # AMD EPYC Zen 4 (AVX-512 BF16 and VNNI, no AMX), 2026-12-21
}


def latency(machine: str) -> str:
    """The latency runs of ``machine`` on its newest date, with the files' CPU notes (benchmarks/latency.py)."""
    from benchmarks.latency import render_table

    files = newest(f"latency_{machine}_*.json")
    if not files:
        raise FileNotFoundError(f"no latency_{machine}_*.json")
    notes = [(f.name, json.loads(f.read_text()).get("cpu_note", {}).get("note", "")) for f in files]
    return render_table(files) + "".join(f"\n\nCPU note ({name}): {note}" for name, note in notes if note)


def latency_summary(machine: str) -> str:
    """README.md's short table: the run 'all' of ``machine``: modes, p50, ratio, RSS (benchmarks/latency.py)."""
    from benchmarks.latency import LABELS, _order, mode_key

    runs = [json.loads(f.read_text()) for f in newest(f"latency_{machine}_run-all_*.json")]
    if not runs:
        raise FileNotFoundError(f"no latency_{machine}_run-all_*.json")
    r = runs[-1]
    lines = ["| mode | p50 (s) | ratio to the plain export | peak RSS (MB) |", "|---|---|---|---|"]
    for kind in sorted(r["modes"], key=_order):
        m = r["modes"][kind]
        lines.append(f"| {LABELS.get(mode_key(kind), kind)} | {m['p50']:.2f} | {m['ratio_to_ort_fp32']:.2f} | "
                     f"{m['peak_rss_mb']:.0f} |")
    return "\n".join(lines)


def stages(machine: str) -> str:
    """onnxruntime profiler time per stage, unfused and fused fp32 (benchmarks/profiling/stages.py)."""
    unfused, fused = _load(f"stages_{machine}_fp32-unfused_*.json"), _load(f"stages_{machine}_fp32_*.json")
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


def stages_openvino(machine: str) -> str:
    """OpenVINO per-node counters per stage, fp32 and bf16 (benchmarks/profiling/stages.py --backend openvino)."""
    f32, bf16 = _load(f"stages_{machine}_openvino-fp32_*.json"), _load(f"stages_{machine}_openvino-bf16_*.json")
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


def ceiling(machine: str) -> str:
    """Best isolated kernel time per stage (python -m benchmarks.profiling.ceiling)."""
    c = _load(f"ceiling_{machine}_*.json")
    torch = "torch_total_seconds" in c  # --torch: the same kernels as torch's ATen ops, a column apart
    lines = ["| stage | GFLOP | best kernels (ms) | GFLOP/s |" + (" torch's kernels (ms) |" if torch else ""),
             "|---|---|---|---|" + ("---|" if torch else "")]
    for r in c["stages"]:
        lines.append(f"| {r['stage']} | {r['gflop']:.1f} | {r['seconds'] * 1e3:.0f} | {r['gflops_per_s']:.0f} |"
                     + (f" {r['torch_seconds'] * 1e3:.0f} |" if torch else ""))
    lines.append(f"| total (lower bound) | {c['total_gflop']:.1f} | {c['total_seconds'] * 1e3:.0f} | "
                 f"{c['total_gflops_per_s']:.0f} |" + (f" {c['torch_total_seconds'] * 1e3:.0f} |" if torch else ""))
    return "\n".join(lines)


def ceiling_run(machine: str) -> str:
    """The kernel ceiling with the whole graph of the same run against it, the CPU and the command."""
    c = _load(f"ceiling_{machine}_*.json")
    lines = [ceiling(machine), ""]
    for name, w in c.get("whole_graph", {}).items():
        lines.append(f"- whole graph on {name}, same run: p50 {w['p50']:.3f} s = **{w['ratio_to_ceiling']:.2f}x** "
                     f"the ceiling ({c['total_seconds']:.3f} s)")
    if "torch_total_seconds" in c:
        lines.append(f"- the runtimes' kernel ceiling is **{c['total_seconds'] / c['torch_total_seconds']:.2f}x** of "
                     f"torch's ATen kernels on the same nodes ({c['torch_total_seconds']:.3f} s)")
    gemm = c.get("reference_gemm")
    if gemm:
        lines.append(f"- reference {gemm['n']}^3 MatMul: " + ", ".join(
            f"{k} {v:.0f} GFLOP/s" for k, v in gemm["gflops_per_s"].items()))
    lines.append(f"\n{c['machine']['cpu']}, {c['machine']['date'][:10]}. Command: `{c['command']}`")
    return "\n".join(lines)


#: stages_by_run's columns: result file kind -> header
STAGE_RUNS = {"onnxruntime-int8": "ORT int8, fused (fastest)", "onnxruntime-fp32": "ORT fp32, fused",
                  "openvino-fp32": "OpenVINO fp32", "openvino-int8": "OpenVINO int8 (NNCF)"}


def stages_by_run(machine: str) -> str:
    """Time per stage of the fastest modes, one column per run: onnxruntime profiler / OpenVINO counters (stages.py)."""
    runs = {}
    for kind in STAGE_RUNS:
        try:
            runs[kind] = _load(f"stages_{machine}_{kind}_*.json")
        except FileNotFoundError:
            continue
    if not runs:
        raise FileNotFoundError(f"no stages_{machine}_*.json")
    first = next(iter(runs.values()))
    lines = ["| stage | GFLOP | " + " | ".join(f"{STAGE_RUNS[k]} (ms)" for k in runs) + " |",
             "|---|---|" + "---|" * len(runs)]
    by_stage = {k: {r["stage"]: r for r in v["stages"]} for k, v in runs.items()}
    for r in first["stages"]:
        cells = " | ".join(f"{by_stage[k][r['stage']]['seconds'] * 1e3:.0f}" for k in runs)
        lines.append(f"| {r['stage']} | {r['gflop']:.1f} | {cells} |")
    totals = {k: sum(r["seconds"] for r in v["stages"]) for k, v in runs.items()}
    gflop = sum(r["gflop"] for r in first["stages"])
    lines.append(f"| total ({gflop:.0f} GFLOP) | | " + " | ".join(
        f"{t * 1e3:.0f} ({gflop / t:.0f} GFLOP/s)" for t in totals.values()) + " |")
    lines.append(f"\n{first['machine']['cpu']}, {first['machine']['date'][:10]}, mean of {first['runs']} runs "
                 "(onnxruntime: profiler kernel time; OpenVINO: per-node counters). Commands: " +
                 "; ".join(f"`{v['command']}`" for v in runs.values()))
    return "\n".join(lines)


def coldstart(machine: str) -> str:
    """Construct-to-first-result of each backend, no cache / first start / warm cache (benchmarks/coldstart.py)."""
    c = _load(f"coldstart_{machine}_*.json")
    lines = ["| mode | model | load, no cache (s) | load, warm cache (s) | cold start, no cache (s) | "
             "first start, empty cache (s) | cold start, warm cache (s) |", "|---|---|---|---|---|---|---|"]
    for mode, r in c["modes"].items():
        lines.append(f"| {mode} | {Path(r['model']).name} | {r['none_load_s']:.2f} | {r['warm_load_s']:.2f} | "
                     f"{r['none_cold_start_s']:.2f} | {r['first_cold_start_s']:.2f} | {r['warm_cold_start_s']:.2f} |")
    lines.append(f"\nBest of the starts of each kind; {c['machine']['cpu']}, {c['machine']['date'][:10]}. "
                 f"Command: `{c['command']}`")
    return "\n".join(lines)


def prepost(machine: str) -> str:
    """StereoDepth.predict's own cost around the network (benchmarks/prepost.py)."""
    c = _load(f"prepost_{machine}_*.json")
    lines = ["| size | input | rectify (ms) | preprocess (ms) | postprocess (ms) | depth (ms) | around the network (ms) |",
             "|---|---|---|---|---|---|---|"]
    for r in c["rows"]:
        m = r["ms"]
        lines.append(f"| {r['size']} | {r['input']} | {m['rectify']:.1f} | {m['preprocess']:.1f} | "
                     f"{m['postprocess']:.1f} | {m['depth']:.1f} | {m['around_network']:.1f} |")
    lines.append(f"\nMedian of {c['runs']} calls, {c['threads']} threads; {c['machine']['cpu']}, "
                 f"{c['machine']['date'][:10]}. Command: `{c['command']}`")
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


def mode_table() -> str:
    """benchmarks/mode_table.py: every mode of the stand-in and SGM on the same GT pixels."""
    from benchmarks.mode_table import markdown

    files = newest("mode_table_*.json")
    if not files:
        raise FileNotFoundError(f"no {RESULTS / 'mode_table_*.json'}")
    result = json.loads(files[-1].read_text())
    return markdown(result) + f"\n\n(`{result['command']}`, {result['machine']}, {result['date'][:10]}: " \
                              f"`benchmarks/results/{files[-1].name}`)"


def batch_throughput(machine: str) -> str:
    """dtd-infer against dtd-batch (benchmarks/batch_throughput.py): the newest runs on ``machine``."""
    from benchmarks.batch_throughput import render

    files = newest(f"batch_throughput_{machine}_*.json")
    if not files:
        raise FileNotFoundError(f"no batch_throughput_{machine}_*.json")
    return render(files)


def ros_node(machine: str) -> str:
    """dtd-ros-node at 10 Hz (benchmarks/ros_node.py): the newest run of each engine on ``machine``."""
    from benchmarks.ros_node import render

    files = newest(f"ros_node_{machine}_*.json")
    if not files:
        raise FileNotFoundError(f"no ros_node_{machine}_*.json")
    return render(files)


def _or_missing(render: Callable[[], str]) -> Callable[[], str]:
    """``render``, or a line saying that its results are not measured yet (no result file)."""
    def wrapped() -> str:
        try:
            return render()
        except FileNotFoundError as exc:
            return f"(not measured yet: {exc})"
    return wrapped


def fast_contract() -> str:
    """The shipped fast-mode contract (dtd_runtime/fast_contract.json) as int8_deviation prints it."""
    from benchmarks.standin.int8_deviation import contract_markdown
    from dtd_runtime.fast import DEFAULT_CONTRACT

    return contract_markdown(json.loads(DEFAULT_CONTRACT.read_text()))


def shipped_contract(size: str) -> str:
    """The shipped table measured at ``size`` ("192x320", ``dtd_runtime/fast/fast_contract_<size>.json``)."""
    from benchmarks.standin.int8_deviation import contract_markdown
    from dtd_runtime.fast.table import shipped_contracts

    table = shipped_contracts().get(size)
    if table is None:
        raise FileNotFoundError(f"no shipped contract table measured at {size}")
    return contract_markdown(json.loads(Path(table.path).read_text()))


def on(render: Callable[[str], str], section: str) -> Callable[[], str]:
    """``render`` for the machine of ``section`` (a key of MACHINES)."""
    return functools.partial(render, MACHINES[section])


TABLES: dict[Path, dict[str, Callable[[], str]]] = {
    HERE / "README.md": {"ros-node": _or_missing(on(ros_node, "amd")),
                         "batch-throughput": _or_missing(on(batch_throughput, "amd")), "latency-amd": on(latency, "amd"),
                         "coldstart-amd": _or_missing(on(coldstart, "amd")), "ceiling-amd": on(ceiling_run, "amd"),
                         "stages-amd": _or_missing(on(stages_by_run, "amd")),
                         "prepost-amd": _or_missing(on(prepost, "amd")),
                         "latency-zen4": _or_missing(on(latency, "zen4")),
                         "ceiling-zen4": _or_missing(on(ceiling_run, "zen4")),
                         "prepost-zen4": _or_missing(on(prepost, "zen4")),
                         "latency": on(latency, "intel"), "stages": on(stages, "intel"),
                         "stages-openvino": on(stages_openvino, "intel"), "ceiling": on(ceiling, "intel"),
                         "eval-sgm": eval_sgm, "sgm-accuracy": sgm_accuracy},
    HERE.parent / "README.md": {"latency-summary": on(latency_summary, "amd")},
    HERE.parent / "docs" / "model.md": {"parity": parity},
    HERE.parent / "docs" / "fast-mode.md": {"fast_contract": fast_contract, "mode-table": _or_missing(mode_table),
                                           "contract-192x320": _or_missing(functools.partial(shipped_contract,
                                                                                             "192x320"))},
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
    from dtd_runtime.io.files import write_bytes_atomic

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
