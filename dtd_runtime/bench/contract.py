"""The fast mode's contract table, measured and written: ``dtd-bench --contract`` (our addition, not the authors').

:mod:`dtd_runtime.fast` reads a contract table to choose a configuration for ``precision="fast"``:
per mode its task figures (EPE and bad-3 change against fp32 on each task set), its verdict under
the limits, and the speed order per CPU class. This module writes one:

* :func:`measure_modes` runs every mode this machine can run on one model (fp32 on onnxruntime,
  the int8 file beside it, the NNCF int8 file on OpenVINO with and without the bf16 hint, OpenVINO
  fp32 / bf16-encoder / bf16 where the CPU has native bf16) over task sets with GT, all modes on the
  same pixels of each set in one :func:`dtd_runtime.evaluation.evaluate` pass, and returns a
  results record;
* :func:`build_contract` turns results records (this run's and earlier ones; the first that has a
  mode wins) and ``benchmarks/latency.py`` files per CPU class into the table, judged with
  :func:`dtd_runtime.fast.judge`; :func:`write_contract` checks it parses and writes it.

Each mode has one name everywhere (:data:`MODES`): in results records, in latency files and in
the table. Files written before that rule used other keys; :data:`LEGACY_RESULT_KEYS` and
:data:`LEGACY_LATENCY_MODES` read them.
"""

from __future__ import annotations

import glob
import json
import logging
import os
import statistics
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping, Sequence

from dtd_runtime.errors import UsageError

log = logging.getLogger(__name__)

#: mode name -> (backend, precision, model file, needs): the modes the contract can hold
MODES = {
    "onnx-fp32": ("onnx", "fp32", "fp32", []),
    "onnx-int8": ("onnx", "fp32", "int8", []),
    "onnx-nncf-int8": ("onnx", "fp32", "nncf-int8", []),
    "openvino-fp32": ("openvino", "fp32", "fp32", []),
    "openvino-bf16-encoder": ("openvino", "bf16-encoder", "fp32", ["native_bf16", "encoder_outputs"]),
    "openvino-bf16": ("openvino", "bf16", "fp32", ["native_bf16"]),
    "openvino-nncf-int8": ("openvino", "fp32", "nncf-int8", []),
    "openvino-nncf-int8-bf16": ("openvino", "bf16", "nncf-int8", ["native_bf16"]),
}
#: the fp32 reference every other mode is judged against
REFERENCE = "onnx-fp32"
#: results keys of benchmarks/standin/int8_deviation.py files written before the modes had one name
LEGACY_RESULT_KEYS = {"fp32": "onnx-fp32", "openvino_fp32": "openvino-fp32",
                      "openvino_bf16-encoder": "openvino-bf16-encoder", "openvino_bf16": "openvino-bf16",
                      "nncf_openvino": "openvino-nncf-int8", "nncf_openvino-bf16": "openvino-nncf-int8-bf16",
                      "nncf_onnx": "onnx-nncf-int8", "int8_dynamic_encoder": "onnx-int8"}
#: benchmarks/latency.py mode names of files written before the modes had one name
LEGACY_LATENCY_MODES = {"ov-bf16": "openvino-bf16", "ov-bf16-encoder": "openvino-bf16-encoder",
                        "ort-int8-mha": "onnx-int8", "ov-fp32": "openvino-fp32", "ort-fp32-mha": "onnx-fp32",
                        "ov-int8": "openvino-nncf-int8", "ov-int8-bf16": "openvino-nncf-int8-bf16"}


def mode_name(key: str) -> str | None:
    """The mode of a results key or latency mode, old names included; None for anything else."""
    if key in MODES:
        return key
    if key in LEGACY_RESULT_KEYS:
        return LEGACY_RESULT_KEYS[key]
    if key in LEGACY_LATENCY_MODES:
        return LEGACY_LATENCY_MODES[key]
    if key.startswith("int8_"):  # an old int8_<mode>_<scope> variant of int8_deviation
        _, mode, scope = key.split("_", 2)
        return f"onnx-int8-{mode}-{scope}"
    if key.startswith("onnx-int8-"):  # an int8 file on onnxruntime named by its options (int8_deviation)
        return key
    return None


def mode_entry(key: str) -> dict | None:
    """The contract entry skeleton of one results key (None for the noise floor and unknown keys)."""
    name = mode_name(key)
    if name is None:
        return None
    if name in MODES:
        backend, precision, model_file, needs = MODES[name]
        entry = {"name": name, "backend": backend, "precision": precision, "model_file": model_file,
                 "needs": list(needs)}
        if name == REFERENCE:
            entry["reference"] = True
        if name == "onnx-int8" and key.startswith("int8_"):
            entry["quantization"] = {"mode": "dynamic", "scope": "encoder"}
        return entry
    entry = {"name": name, "backend": "onnx", "precision": "fp32", "model_file": "int8", "needs": []}
    if key.startswith("int8_"):  # onnx-int8-<mode>-<scope>
        _, mode, scope = key.split("_", 2)
        entry["quantization"] = {"mode": mode, "scope": scope}
    return entry  # a variant named by its options: its results record says how it was quantized


def task_label(folder: str) -> str:
    """Contract name of a task set: "real" for the shared real pairs (``.../stereo``), "held-back" for a
    held-back set (a folder named ``heldback*``), else the folder's name."""
    name = Path(folder).name
    if name == "stereo":
        return "real"
    return "held-back" if name.startswith("heldback") else name


def file_quantization(path: str | os.PathLike) -> dict:
    """What the fast mode requires of an int8 file: its ``dtd.quantization_deviation`` mode's first word
    and, for an NNCF file, the whole tool line (another preset or scope is another configuration); for
    an export.quantize file its scope and the options it records with other than their default values
    (:data:`~dtd_runtime.model.contract.QUANTIZATION_OPTIONS`: the defaults go unnamed, so the entry
    of a default file also matches one written before the options existed)."""
    from dtd_runtime.model.contract import QUANTIZATION_OPTIONS, parse_contract
    from dtd_runtime.model.file import read_model_file

    q = parse_contract(read_model_file(path, 1)[1], source=str(path)).quantization_deviation
    mode = str(q.get("mode", "")).replace(":", " ").split(" ")[0]
    if "tool" in q:  # an NNCF file (export.nncf_quantize)
        return {"mode": mode, "tool": str(q["tool"])}
    options = {k: str(q[k]) for k, default in QUANTIZATION_OPTIONS.items() if str(q.get(k, default)) != default}
    return {"mode": mode, "scope": str(q.get("scope", "")), **options}  # export.quantize: dynamic or static


# ---------------------------------------------------------------- measuring
def mode_methods(model: str | os.PathLike, *, threads: int = 2, capabilities: Any = None) -> list[dict]:
    """The modes of :data:`MODES` to measure for ``model``, in table order: each ``{"mode", "method"}``
    (a :class:`~dtd_runtime.evaluation.Method` named by the mode) or ``{"mode", "not_run"}`` (why not)."""
    from dtd_runtime.backends import available_backends
    from dtd_runtime.backends.capabilities import cpu_capabilities
    from dtd_runtime.evaluation import Method
    from dtd_runtime.model.siblings import int8_path

    caps = capabilities or cpu_capabilities()
    has_ov = "openvino" in available_backends()
    rows = []
    for name, (backend, precision, model_file, needs) in MODES.items():
        path = Path(model) if model_file == "fp32" else int8_path(model, model_file)
        if backend == "openvino" and not has_ov:
            rows.append({"mode": name, "not_run": "OpenVINO not installed (extra [openvino])"})
        elif not path.is_file():
            rows.append({"mode": name, "not_run": f"no {path.name} beside the model (dtd-export --quantize {model_file})"})
        elif "native_bf16" in needs and not caps.native_bf16:
            rows.append({"mode": name, "not_run": f"no native bf16 on this CPU ({caps.cpu_class}): OpenVINO would "
                                                  "compile the bf16 hint to f32 and repeat the fp32 figures"})
        else:
            rows.append({"mode": name, "method": Method.from_model(path, threads=threads, name=name, backend=backend,
                                                                   precision=precision)})
    return rows


def measure_modes(model: str | os.PathLike, task_sets: Sequence[str | os.PathLike], *, threads: int = 2,
                  runs: int = 3, warmup: int = 1, command: str = "", capabilities: Any = None) -> dict:
    """A results record of every runnable mode of ``model`` on each task set (folders with GT, as for
    ``dtd-eval --data``): per mode and set EPE (px), bad-1, bad-3 (%) and their change against fp32, and
    the p50 of ``runs`` timed ``StereoDepth.predict`` calls at the network size (``latency_p50_s``),
    the modes timed in turn so that drift hits them alike."""
    import onnxruntime

    from dtd_runtime.bench.latency import machine_slug
    from dtd_runtime.evaluation import evaluate
    from dtd_runtime.model.contract import parse_contract
    from dtd_runtime.model.file import read_model_file

    if not task_sets:
        raise UsageError("--contract needs at least one --data folder with ground truth (a held-back set of yours)")
    rows = mode_methods(model, threads=threads, capabilities=capabilities)
    if "method" not in rows[0]:
        raise UsageError(f"--model {str(model)!r}: {rows[0]['not_run']}")
    meta = parse_contract(read_model_file(model, 1)[1], source=str(model))
    result: dict = {"machine": machine_slug(), "date": datetime.now(timezone.utc).replace(microsecond=0).isoformat(),
                    "weights": meta.weights, "input": f"{meta.input_height}x{meta.input_width}", "command": command,
                    "onnxruntime": onnxruntime.__version__, "threads": threads, "model": str(model),
                    "not_run": {r["mode"]: r["not_run"] for r in rows if "not_run" in r}, "models": {}}
    methods = [r["method"] for r in rows if "method" in r]
    caps = capabilities or _capabilities()
    result["cpu"] = {"model": _cpu_model(), "class": caps.cpu_class}
    for m in methods:
        result["models"][m.name] = {"file": str(m.model)}
        if MODES[m.name][2] != "fp32":
            result["models"][m.name]["quantization"] = file_quantization(m.model)
    for folder in task_sets:
        log.info("scoring %d modes on %s", len(methods), folder)
        report = evaluate(methods, folder, aggregation="dataset-bins").report
        figures = {}
        for m in report.methods:
            d = m.disparity or {}
            if d.get("epe") is None:
                raise UsageError(f"--data {str(folder)!r}: no case with a disparity GT to measure the modes on")
            figures[m.method] = {"epe_px": float(d["epe"]), "bad1_pct": float(d["bad1"]), "bad3_pct": float(d["bad3"])}
        base = figures[REFERENCE]
        for name, f in figures.items():
            rec: dict = {"mean": f}
            if name != REFERENCE:
                rec["change_vs_fp32"] = {"epe_px": f["epe_px"] - base["epe_px"],
                                         "epe_relative": f["epe_px"] / base["epe_px"] - 1.0,
                                         "bad3_points": f["bad3_pct"] - base["bad3_pct"]}
            result["models"][name].setdefault("task", {})[str(folder)] = rec
    if runs > 0:
        from dtd_runtime.bench.latency import benchmark

        for m in methods:
            report = benchmark(str(m.model), backend=m.backend, threads=threads, runs=runs, warmup=warmup,
                               precision=m.precision)
            result["models"][m.name]["latency_p50_s"] = report.predict.p50
        result["latency"] = {"runs": runs, "warmup": warmup, "threads": threads, "input": result["input"]}
    return result


def _capabilities() -> Any:
    from dtd_runtime.backends.capabilities import cpu_capabilities

    return cpu_capabilities()


def _cpu_model() -> str:
    from dtd_runtime.bench.latency import cpu_model

    return cpu_model()


def measured_order(result: Mapping) -> dict[str, dict]:
    """{this machine's CPU class: its speed order} from the ``latency_p50_s`` of a :func:`measure_modes`
    record, fastest first ({} when nothing was timed)."""
    p50 = {name: m["latency_p50_s"] for name, m in result["models"].items() if "latency_p50_s" in m}
    if not p50 or "cpu" not in result:
        return {}
    lat = result.get("latency", {})
    return {result["cpu"]["class"]: {
        "order": sorted(p50, key=p50.get), "basis": "measured", "p50_s": p50,
        "source": f"dtd-bench --contract, {result['cpu']['model']} ({str(result.get('date', ''))[:10]}), input "
                  f"{result.get('input', '')}, p50 of {lat.get('runs')} runs, {lat.get('threads')} threads"}}


# ---------------------------------------------------------------- the table
def _measurement(file: str, result: Mapping) -> tuple[str, dict]:
    mid = f"{result.get('machine', 'unknown')}_{str(result.get('date', ''))[:10]}"
    models = result["models"]
    ref = next((k for k in models if mode_name(k) == REFERENCE), None)
    rec = {"file": file, "machine": result.get("machine", ""), "date": result.get("date", ""),
           "weights": result.get("weights", ""), "input": result.get("input", ""),
           "command": result.get("command", "(not recorded in the results file)"),
           "onnxruntime": result.get("onnxruntime", ""),
           "task_sets": {task_label(k): k for k in (models[ref].get("task", {}) if ref else {})}}
    for key, m in models.items():
        if key.startswith("noise_"):
            rec["noise_floor"] = {"input_noise": f"+-{key.split('_', 1)[1]}/255",
                                  "deviation_px": m.get("deviation", {}).get("mean_abs_px"),
                                  "task": {task_label(k): t.get("change_vs_fp32") for k, t in m.get("task", {}).items()}}
    return mid, rec


def contract_modes(file: str, result: Mapping) -> tuple[str, dict, dict]:
    """(measurement id, its record, {mode name: contract entry}) of one results record."""
    mid, rec = _measurement(file, result)
    modes = {}
    for key, m in result["models"].items():
        entry = mode_entry(key)
        if entry is None:
            continue
        name = entry.pop("name")
        if "quantization" in m:  # a given int8 file: what its metadata said
            entry["quantization"] = m["quantization"]
        task = {}
        for folder, t in m.get("task", {}).items():
            f = {"epe_px": t["mean"]["epe_px"], "bad3_pct": t["mean"]["bad3_pct"]}
            if "change_vs_fp32" in t:
                f.update(epe_relative=t["change_vs_fp32"]["epe_relative"], bad3_points=t["change_vs_fp32"]["bad3_points"])
            task[task_label(folder)] = f
        entry.update(task=task, measurement=mid)
        if "deviation" in m:
            entry["deviation_px"] = m["deviation"]["mean_abs_px"]
        modes[name] = entry
    return mid, rec, modes


def _latency_records(d: Mapping) -> dict[str, dict]:
    """{latency mode: record with p50 (and ratio_to_ort_fp32)} of one benchmarks/latency.py file: the
    per-run format (``modes``) or the older one-backend-per-file format (top-level ``backend``/``p50``)."""
    if "modes" in d:
        return {name: rec for name, rec in d["modes"].items() if isinstance(rec, dict) and "p50" in rec}
    return {d["backend"]: d} if "backend" in d and "p50" in d else {}


def _relative(path: str | os.PathLike) -> str:
    """``path`` relative to the working folder when it lies inside it (the table names files portably)."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def speed_order_from_latency(files: Sequence[str], modes: Mapping) -> dict:
    """The modes of ``modes`` ordered fastest first by benchmarks/latency.py files of one CPU class.

    Per-run files (``modes``): by the median over the runs of each mode's p50 ratio to onnxruntime fp32
    measured in the same run (runs on a shared machine drift; ratios within a run do not); one run of
    per-backend files: by p50. The fp32 reference goes last if the files lack it."""
    p50: dict[str, list[float]] = {}
    ratio: dict[str, list[float]] = {}
    machines, inputs = set(), set()
    for f in files:
        d = json.loads(Path(f).read_text())
        machine = d.get("machine", "")
        machines.add(f"{machine.get('cpu', '')} ({machine.get('date', '')[:10]})" if isinstance(machine, dict)
                     else str(machine))
        inputs.add(str(d.get("input", "")))
        for backend, rec in _latency_records(d).items():
            name = mode_name(backend)
            if name in modes:
                p50.setdefault(name, []).append(float(rec["p50"]))
                if "modes" in d and "ratio_to_ort_fp32" in rec:
                    ratio.setdefault(name, []).append(float(rec["ratio_to_ort_fp32"]))
    key = ratio if ratio and set(ratio) == set(p50) else p50
    order = sorted(p50, key=lambda n: statistics.median(key[n]))
    ref = next(n for n, m in modes.items() if m.get("reference"))
    if ref not in order:
        order.append(ref)
    out = {"order": order, "basis": "measured", "p50_s": {n: statistics.median(v) for n, v in p50.items()},
           "files": [_relative(f) for f in files],
           "source": f"benchmarks/latency.py {'median p50 ratio to ORT fp32 per run' if key is ratio else 'p50'}, "
                     f"{', '.join(sorted(machines))}, input {', '.join(sorted(inputs))}: "
                     + (", ".join(sorted(Path(f).name for f in files)) if len(files) <= 3 else
                        f"{len(files)} files, {min(Path(f).name for f in files)} ...")}
    if key is ratio:
        out["ratio_to_ort_fp32"] = {n: statistics.median(v) for n, v in ratio.items()}
    return out


def assumed_orders(orders: Mapping) -> dict:
    """Orders for the CPU classes without a measurement, marked "assumed" and said why."""
    out = dict(orders)
    if "amx" in orders and "avx512-bf16" not in orders:
        out["avx512-bf16"] = {"order": orders["amx"]["order"], "basis": "assumed",
                              "source": "not measured: native bf16 without AMX assumed to keep the AMX order"}
    cls = "avx2" if "avx2" in orders else "amx" if "amx" in orders else None
    if cls is not None:
        for missing in ("avx2", "vnni", "avx512", "baseline", "default"):
            if missing not in out:  # the bf16 modes are never reached without native bf16 anyway
                out[missing] = {"order": [m for m in orders[cls]["order"] if "bf16" not in m], "basis": "assumed",
                                "source": f"not measured: the {cls} order without its bf16 modes"}
    return out


#: the note of a table written by dtd-bench --contract
NOTE = ("Measured with dtd-bench --contract on the task sets named here; pass the file as "
        "StereoDepth(fast_contract=...) or --fast-contract.")


def build_contract(results: Sequence[tuple[str, Mapping]], latency: Mapping[str, Sequence[str]], *,
                   note: str = NOTE, measured: Mapping[str, dict] | None = None) -> dict:
    """The contract table (:mod:`dtd_runtime.fast`'s format) of results records (earlier ones win per mode),
    latency files per CPU class and ``measured`` speed orders (:func:`measured_order`; latency files of
    the same class win); verdicts computed with :func:`dtd_runtime.fast.judge`."""
    from dtd_runtime.fast import CONTRACT_FORMAT, CONTRACT_FORMAT_VERSION, DEFAULT_LIMITS, judge

    measurements, modes, task_sets = {}, {}, {}
    for file, result in results:
        mid, rec, found = contract_modes(file, result)
        if mid in measurements:
            mid = f"{mid}_{len(measurements)}"
            for entry in found.values():
                entry["measurement"] = mid
        measurements[mid] = rec
        for label, folder in rec["task_sets"].items():
            task_sets.setdefault(label, f"{folder} (first measured in {mid})")
        for name, entry in found.items():
            modes.setdefault(name, entry)
    if not any(m.get("reference") for m in modes.values()):
        raise UsageError(f"no {REFERENCE} figures in the results: the contract judges every mode against it")
    first = {"held-back": 0, "real": 1}  # a held-back set first, then the shared real pairs
    task_sets = dict(sorted(task_sets.items(), key=lambda kv: (first.get(kv[0], 2), kv[0])))
    for entry in modes.values():
        entry["task"] = {k: entry["task"][k] for k in task_sets if k in entry["task"]} | entry["task"]
    for entry in modes.values():
        entry["passes"], entry["verdict"] = judge(entry, list(task_sets), DEFAULT_LIMITS)
    orders = {cls: {**o, "order": [n for n in o["order"] if n in modes]} for cls, o in (measured or {}).items()}
    orders.update({cls: speed_order_from_latency(files, modes) for cls, files in latency.items()})
    return {"format": CONTRACT_FORMAT, "version": CONTRACT_FORMAT_VERSION, "note": note,
            "limits": dict(DEFAULT_LIMITS), "task_sets": task_sets, "measurements": measurements,
            "precedence": list(measurements), "modes": modes, "speed_order": assumed_orders(orders)}


def latency_files(args: Sequence[str]) -> dict[str, list[str]]:
    """``CLASS=GLOB[,GLOB]`` arguments -> {CPU class: the files they match}; UsageError when one matches none."""
    latency: dict[str, list[str]] = {}
    for arg in args:
        cls, _, pattern = arg.partition("=")
        files = sorted(f for p in pattern.split(",") for f in glob.glob(p))
        if not cls or not files:
            raise UsageError(f"--latency {arg!r}: expected CLASS=GLOB[,GLOB] matching benchmarks/latency.py files")
        latency[cls] = files
    return latency


def write_contract(out: str | os.PathLike, table: Mapping) -> None:
    """Check that ``table`` parses as a contract (:func:`dtd_runtime.fast.parse_contract_table`), then write it."""
    from dtd_runtime.fast import parse_contract_table
    from dtd_runtime.io.files import write_bytes_atomic

    parse_contract_table(json.loads(json.dumps(table)), str(out))
    write_bytes_atomic(Path(out), (json.dumps(table, indent=2, sort_keys=True) + "\n").encode())


def contract_markdown(table: Mapping) -> str:
    """The contract table as markdown: per mode its figures, verdict and source, then the speed order per CPU class."""
    sets = list(table["task_sets"])
    head = "| mode | runs | " + " | ".join(f"{s} EPE change | {s} bad-3 change (points)" for s in sets) + \
        " | mean deviation px | contract | measured on |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, m in table["modes"].items():
        src = table["measurements"].get(m.get("measurement", ""), {})
        cells = []
        for s in sets:
            f = m.get("task", {}).get(s, {})
            cells += (["-", "-"] if m.get("reference") or "epe_relative" not in f else
                      [f"{100 * f['epe_relative']:+.2f}%", f"{f['bad3_points']:+.2f}"])
        runs = f"{m['backend']} {m['precision'] if m['model_file'] == 'fp32' else m['model_file']}"
        if m["model_file"] != "fp32" and m["precision"] != "fp32":  # an int8 file with a bf16 hint for the rest
            runs += f" + {m['precision']}"
        dev = "-" if m.get("deviation_px") is None else f"{m['deviation_px']:.4f}"
        verdict = "reference" if m.get("reference") else ("passes" if m["passes"] else f"**fails** ({m['verdict']})")
        lines.append(f"| {name} | {runs} | " + " | ".join(cells) +
                     f" | {dev} | {verdict} | {src.get('machine', '')} {str(src.get('date', ''))[:10]} |")
    lines += ["", "| CPU class | speed order (fastest first) | basis |", "|---|---|---|"]
    for cls, o in table["speed_order"].items():
        lines.append(f"| {cls} | {' > '.join(o['order'])} | {o['basis']}: {o.get('source', '')} |")
    return "\n".join(lines)
