"""Every mode of one model on the same GT pixels: the task-accuracy table (issue 16).

    python -m benchmarks.mode_table --model standin.onnx --data heldback96 --data ../shared/data/stereo \
        [--untrained untrained96.onnx] [--threads 2] [--out benchmarks/results/mode_table_<machine>_<date>.json]

Rows: the model in fp32 on onnxruntime, its int8 file beside it (``<stem>.int8.onnx``, what
``dtd-export --quantize int8`` writes), the NNCF int8 file on OpenVINO (``<stem>.nncf_int8.onnx``,
``dtd-export --quantize nncf-int8``), the same with the bf16 hint for its other ops, OpenVINO fp32, OpenVINO
``bf16-encoder`` and ``bf16``
(only on a CPU with native bf16: elsewhere OpenVINO compiles the bf16 hint to f32, so the row
would repeat fp32 and is listed as not run, with the reason), what ``precision="fast"`` resolves
to here, OpenCV SGM (the classical baseline), and optionally an untrained network of the same
architecture. Each task set (a ``--data`` folder for :func:`dtd_runtime.evaluation.evaluate`) is
scored in one pass with every row, so all rows share the GT pixels. Per row and set: EPE, bad-1
and bad-3 (disparity, px of the GT width, mean over images), AbsRel unweighted (U) and
depth-weighted (W, the authors' dataset-bins aggregation), coverage. ``python -m
benchmarks.report`` renders the newest result into README.md (region ``mode-table``).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
log = logging.getLogger("benchmarks.mode_table")

#: the columns of each task set: (key in the row's figures, header, format)
COLUMNS = (("epe", "EPE px", "{:.3f}"), ("bad1", "bad-1 %", "{:.1f}"), ("bad3", "bad-3 %", "{:.2f}"),
           ("abs_rel_u", "AbsRel U", "{:.3f}"), ("abs_rel_w", "AbsRel W", "{:.3f}"))


def plan_rows(model: Path, *, untrained: Path | None = None, threads: int = 2, capabilities=None,
              contract: str | None = None) -> list[dict]:
    """The rows to score: each ``{"row", "method"}`` (a :class:`~dtd_runtime.evaluation.Method`) or
    ``{"row", "not_run"}`` (the reason), in table order. ``capabilities``: a
    :class:`~dtd_runtime.backends.capabilities.CpuCapabilities` (default: this CPU's)."""
    from dtd_runtime.backends import available_backends
    from dtd_runtime.backends.capabilities import cpu_capabilities
    from dtd_runtime.evaluation.evaluate import Method
    from dtd_runtime.fast import int8_path, resolve_fast

    caps = capabilities or cpu_capabilities()
    has_ov = "openvino" in available_backends()
    rows = [{"row": "onnxruntime fp32", "method": Method.from_model(model, threads=threads, name="onnx-fp32")}]
    q = int8_path(model)
    rows.append({"row": "onnxruntime int8", "method": Method.from_model(q, threads=threads, name="onnx-int8")} if q.is_file()
                else {"row": "onnxruntime int8", "not_run": f"no {q.name} beside the model (dtd-export --quantize int8)"})
    nncf = int8_path(model, "nncf-int8")
    if not has_ov or not nncf.is_file():
        rows.append({"row": "OpenVINO int8 (NNCF)", "not_run": "OpenVINO not installed (extra [openvino])" if not has_ov
                     else f"no {nncf.name} beside the model (dtd-export --quantize nncf-int8)"})
    else:
        rows.append({"row": "OpenVINO int8 (NNCF)", "method": Method.from_model(nncf, threads=threads, name="openvino-nncf-int8",
                                                                               backend="openvino")})
    row = "OpenVINO int8 (NNCF) + bf16"
    if not has_ov or not nncf.is_file():
        rows.append({"row": row, "not_run": rows[-1]["not_run"]})
    elif not caps.native_bf16:
        rows.append({"row": row, "not_run": f"no native bf16 on this CPU ({caps.cpu_class})"})
    else:
        rows.append({"row": row, "method": Method.from_model(nncf, threads=threads, name="openvino-nncf-int8-bf16",
                                                             backend="openvino", precision="bf16")})
    for precision in ("fp32", "bf16-encoder", "bf16"):
        row = f"OpenVINO {precision}"
        if not has_ov:
            rows.append({"row": row, "not_run": "OpenVINO not installed (extra [openvino])"})
        elif precision != "fp32" and not caps.native_bf16:
            rows.append({"row": row, "not_run": f"no native bf16 on this CPU ({caps.cpu_class}): OpenVINO would "
                                                f"compile the bf16 hint to f32 and repeat the fp32 row"})
        else:
            rows.append({"row": row, "method": Method.from_model(model, threads=threads, name=f"openvino-{precision}",
                                                                 backend="openvino", precision=precision)})
    choice = resolve_fast(model, contract=contract)
    rows.append({"row": f"fast = {choice.label}",
                 "method": Method.from_model(choice.model, threads=threads, name="fast", backend=choice.backend,
                                             precision=choice.precision, fast=choice.to_dict())})
    rows.append({"row": "OpenCV SGM", "method": Method.sgm(threads=threads)})
    if untrained is not None:
        rows.append({"row": "untrained head (same architecture)",
                     "method": Method.from_model(untrained, threads=threads, name="untrained")})
    return rows


def score(rows: list[dict], data: Path) -> dict[str, dict]:
    """Every runnable row on the task set ``data`` in one pass: row name -> its figures."""
    from dtd_runtime.evaluation.evaluate import evaluate

    methods = [r["method"] for r in rows if "method" in r]
    result = evaluate(methods, data, aggregation="dataset-bins")
    by_name = {m.method: m for m in result.report.methods}
    out = {}
    for r in rows:
        if "method" not in r:
            continue
        m = by_name[r["method"].name]
        d = m.disparity or {}
        out[r["row"]] = {"epe": d.get("epe"), "bad1": d.get("bad1"), "bad3": d.get("bad3"),
                         "abs_rel_u": m.unweighted["abs_rel"], "abs_rel_w": m.weighted["abs_rel"],
                         "coverage": m.coverage, "images": m.images, "disparity_images": m.disparity_images}
    out["_skipped"] = [list(s) for s in result.report.skipped]
    return out


def markdown(result: dict) -> str:
    """The README table: one line per row, the task sets side by side; not-run rows say why."""
    sets = list(result["task_sets"])
    head = ["mode"] + [f"{s} {h}" for s in sets for _, h, _ in COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in result["rows"]:
        if "not_run" in r:
            lines.append(f"| {r['row']} | not run: {r['not_run']} |" + " |" * (len(head) - 2))
            continue
        cells = []
        for s in sets:
            fig = result["task_sets"][s]["figures"][r["row"]]
            cells += ["-" if fig[k] is None else fmt.format(fig[k]) for k, _, fmt in COLUMNS]
        lines.append(f"| {r['row']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, required=True, help="exported fp32 model (the stand-in)")
    p.add_argument("--data", type=Path, action="append", required=True,
                   help="task set with GT (dtd-eval --data folder); repeatable, one table column group each")
    p.add_argument("--untrained", type=Path, help="an untrained export of the same architecture (an extra row)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--fast-contract", help="contract table for the fast row (default: the package's)")
    p.add_argument("--out", type=Path, help="results JSON (default benchmarks/results/mode_table_<machine>_<date>.json)")
    return p


def main(argv: list[str] | None = None) -> int:
    import onnxruntime

    from dtd_runtime.backends.capabilities import cpu_capabilities
    from dtd_runtime.bench.latency import machine_slug

    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    for path in [args.model] + ([args.untrained] if args.untrained else []):
        if not path.is_file():
            print(f"mode_table: error: no such model file: {path}", file=sys.stderr)
            return 2
    rows = plan_rows(args.model, untrained=args.untrained, threads=args.threads, contract=args.fast_contract)
    now = datetime.now(timezone.utc)
    result = {"benchmark": "mode_table", "date": now.isoformat(timespec="seconds"), "machine": machine_slug(),
              "platform": platform.platform(), "cpu_count": os.cpu_count(), "cpu": cpu_capabilities().to_dict(),
              "onnxruntime": onnxruntime.__version__, "threads": args.threads,
              "command": "python -m benchmarks.mode_table " + " ".join(argv if argv is not None else sys.argv[1:]),
              "model": str(args.model),
              "rows": [{"row": r["row"], "not_run": r["not_run"]} if "not_run" in r
                       else {"row": r["row"], "name": r["method"].name, "run": r["method"].describe()} for r in rows],
              "task_sets": {}}
    for data in args.data:
        log.info("scoring %d rows on %s", sum("method" in r for r in rows), data)
        figures = score(rows, data)
        result["task_sets"][data.name] = {"path": str(data), "skipped": figures.pop("_skipped"), "figures": figures}
    out = args.out or REPO / "benchmarks" / "results" / f"mode_table_{machine_slug()}_{now:%Y-%m-%d}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(markdown(result))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
