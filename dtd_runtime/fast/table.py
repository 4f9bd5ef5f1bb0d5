"""The fast mode's contract table: per mode its measured accuracy and verdict, per CPU class a speed order.

**The accuracy contract**: a mode's EPE at most 2 % above fp32's (relative) and its bad-3px at
most 0.5 points above, on the same GT pixels, on every task set of the measurement (the stand-in
model's held-back synthetic set, day and night, and the real pairs with GT). A mode that fails it
is never chosen, whatever its speed; a mode without figures is not chosen either.

**The table** (:data:`DEFAULT_CONTRACT`, ``dtd_runtime/fast/fast_contract.json``, package data)
is written from a stand-in measurement. Per mode it holds what the mode runs (backend, one of
:data:`dtd_runtime.model.contract.PRECISIONS`, which model file), what it needs (``native_bf16``:
the CPU computes in bf16; ``encoder_outputs``: the file names the encoder's outputs), its measured
figures (EPE change, bad-3 change, mean deviation from fp32) with the measurement they came from
(stand-in, input size, machine, date, command), and its verdict, which :func:`load_contract`
recomputes from the figures and the limits (a table whose verdict disagrees is refused). Per CPU
class (:data:`dtd_runtime.backends.capabilities.CPU_CLASSES`) it holds a speed order, fastest
first, with its basis (the latency files it was measured from, or "assumed" and why).

**One table per input size**: every measurement of a table is at one network input size
(:attr:`FastContract.input`, e.g. ``"192x320"``; a table mixing sizes is refused), since a mode's
error depends on it (four times the tokens per view at 192x320 as at 96x160). The package ships one
table per measured size (:data:`SHIPPED_CONTRACTS`, :func:`shipped_contracts`); ``precision="fast"``
uses the one of the model's own input size (:func:`dtd_runtime.fast.resolve_fast`).
"""


from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from dtd_runtime.backends import NETWORK_BACKENDS as _BACKENDS
from dtd_runtime.backends.capabilities import CPU_CLASSES
from dtd_runtime.errors import UsageError
from dtd_runtime.model.contract import PRECISIONS
from dtd_runtime.model.siblings import MODEL_FILES

#: the contract table shipped with the package (measured on the stand-in model at 96x160)
DEFAULT_CONTRACT = Path(__file__).with_name("fast_contract.json")
#: every table shipped with the package (package data): fast_contract.json and one fast_contract_<H>x<W>.json
#: per other measured input size
SHIPPED_CONTRACTS = tuple(sorted(Path(__file__).parent.glob("fast_contract*.json")))
CONTRACT_FORMAT = "dtd-fast-contract"
CONTRACT_FORMAT_VERSION = 1
#: the issue's limits: EPE at most 2 % above fp32 (relative), bad-3 at most 0.5 points above
DEFAULT_LIMITS = {"epe_relative_max": 0.02, "bad3_points_max": 0.5}
#: what a mode may need beyond its backend -> words for a skip reason
NEEDS = {"native_bf16": "native bf16 on this CPU", "encoder_outputs": "a model that names the encoder outputs"}
#: which model file a mode runs -> the suffix of its name beside the model ("": the model given);
#: largest contract file read, bytes
MAX_CONTRACT_BYTES = 4_000_000


class FastContractError(UsageError):
    """A fast-mode contract table that is missing, not JSON, or not a valid table (names the file and the field)."""


@dataclass(frozen=True)
class FastMode:
    """One configuration of the contract table and its measured figures."""

    name: str
    backend: str  # "onnx" or "openvino"
    precision: str  # one of dtd_runtime.model.contract.PRECISIONS
    model_file: str  # one of MODEL_FILES
    needs: tuple[str, ...] = ()
    #: for an int8 model_file: what its ``dtd.quantization_deviation`` must say (:func:`quantization_matches`),
    #: e.g. {"mode": "dynamic", "scope": "encoder"} or {"mode": "static", "tool": "nncf"}
    quantization: Mapping[str, str] | None = None
    #: the fp32 reference every change is measured against (passes by definition)
    reference: bool = False
    #: task set -> {"epe_px", "bad3_pct", "epe_relative", "bad3_points"} (changes vs fp32; absent for the reference)
    task: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    #: mean |disparity - fp32| px over the measurement's pairs; None for the reference
    deviation_px: float | None = None
    #: id of the measurement (FastContract.measurements) the figures came from
    measurement: str = ""
    passes: bool = False
    #: why it passes or fails, one phrase
    verdict: str = ""
    note: str = ""

    def figures(self) -> str:
        """The contract figures in words: ``'held-back EPE +0.05%, bad-3 +0.05 points; ...'``."""
        if self.reference:
            return "the fp32 reference"
        parts = [f"{s} EPE {100 * f['epe_relative']:+.2f}%, bad-3 {f['bad3_points']:+.2f} points"
                 for s, f in self.task.items()]
        if self.deviation_px is not None:
            parts.append(f"mean deviation {self.deviation_px:.4f} px")
        return "; ".join(parts)


@dataclass(frozen=True)
class SpeedOrder:
    """Modes of one CPU class, fastest first, and where that order comes from."""

    modes: tuple[str, ...]
    basis: str  # "measured" or "assumed"
    source: str = ""  # the latency files (or the reason for an assumption)
    p50_s: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class FastContract:
    """A parsed contract table (see the module docstring)."""

    path: str
    limits: Mapping[str, float]
    task_sets: Mapping[str, str]  # name -> description
    measurements: Mapping[str, Mapping[str, Any]]
    modes: Mapping[str, FastMode]
    speed_orders: Mapping[str, SpeedOrder]
    note: str = ""
    #: the network input size of its measurements ("HxW"; "" when they do not say)
    input: str = ""

    def order_for(self, cpu_class: str) -> tuple[str, SpeedOrder]:
        """(class used, its speed order): the class's own, else ``"default"``; FastContractError if neither."""
        for key in (cpu_class, "default"):
            if key in self.speed_orders:
                return key, self.speed_orders[key]
        raise FastContractError(f"fast contract {self.path}: no speed order for CPU class {cpu_class!r} "
                                f"and no 'default' order (classes listed: {', '.join(self.speed_orders)})")


def judge(mode: Mapping[str, Any], task_sets: Mapping[str, str] | list[str], limits: Mapping[str, float]) -> tuple[bool, str]:
    """(passes, why) of a mode's figures (its contract-table entry) under ``limits``, over every task set."""
    if mode.get("reference"):
        return True, "the fp32 reference"
    task = mode.get("task") or {}
    for name in task_sets:
        f = task.get(name)
        if f is None:
            return False, f"not measured on {name}"
        epe, bad3 = f.get("epe_relative"), f.get("bad3_points")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (epe, bad3)):
            return False, f"no finite EPE / bad-3 change on {name}"
        if epe > limits["epe_relative_max"]:
            return False, f"{name} EPE {100 * epe:+.2f}% > {100 * limits['epe_relative_max']:g}%"
        if bad3 > limits["bad3_points_max"]:
            return False, f"{name} bad-3 {bad3:+.2f} points > {limits['bad3_points_max']:g}"
    if not task_sets:
        return False, "no task set measured"
    return True, "within the contract on " + ", ".join(task_sets)


def _err(path: str, what: str) -> FastContractError:
    return FastContractError(f"fast contract {path}: {what}")


def _obj(value: Any, path: str, where: str) -> dict:
    if not isinstance(value, dict):
        raise _err(path, f"{where} must be a JSON object, got {type(value).__name__}")
    return value


def _str_list(value: Any, path: str, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise _err(path, f"{where} must be a list of strings")
    return tuple(value)


def _number(value: Any, path: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _err(path, f"{where}={value!r} is not a finite number")
    return float(value)


def _mode(name: str, raw: Any, table: dict, path: str) -> FastMode:
    where = f"modes.{name}"
    raw = _obj(raw, path, where)
    backend, precision, model_file = raw.get("backend"), raw.get("precision"), raw.get("model_file")
    if backend not in _BACKENDS:
        raise _err(path, f"{where}.backend={backend!r}, expected one of {', '.join(map(repr, _BACKENDS))}")
    if precision not in PRECISIONS or (backend == "onnx" and precision != "fp32"):
        raise _err(path, f"{where}.precision={precision!r}, expected one of {', '.join(map(repr, PRECISIONS))} "
                         f"('fp32' only on onnx)")
    if model_file not in MODEL_FILES:
        raise _err(path, f"{where}.model_file={model_file!r}, expected one of {', '.join(map(repr, MODEL_FILES))}")
    needs = _str_list(raw.get("needs", []), path, f"{where}.needs")
    unknown = [n for n in needs if n not in NEEDS]
    if unknown:
        raise _err(path, f"{where}.needs has {unknown[0]!r}, expected among {', '.join(map(repr, NEEDS))}")
    quant = raw.get("quantization")
    if model_file != "fp32":
        quant = _obj(quant, path, f"{where}.quantization (a mode running an int8 file says how it was quantized)")
        if not isinstance(quant.get("mode"), str) or not all(isinstance(v, str) for v in quant.values()):
            raise _err(path, f"{where}.quantization needs a string 'mode' (and string values)")
    elif quant is not None:
        raise _err(path, f"{where}.quantization is only for an int8 model_file")
    task = _obj(raw.get("task", {}), path, f"{where}.task")
    for set_name, f in task.items():
        f = _obj(f, path, f"{where}.task.{set_name}")
        for key in ("epe_relative", "bad3_points"):
            if key in f:
                _number(f[key], path, f"{where}.task.{set_name}.{key}")
    deviation = raw.get("deviation_px")
    if deviation is not None:
        deviation = _number(deviation, path, f"{where}.deviation_px")
    measurement = raw.get("measurement", "")
    if measurement and measurement not in table["measurements"]:
        raise _err(path, f"{where}.measurement={measurement!r} is not among measurements")
    passes, verdict = judge(raw, list(table["task_sets"]), table["limits"])
    if "passes" in raw and raw["passes"] is not passes:
        raise _err(path, f"{where}.passes is {raw['passes']!r} but its figures say {passes} ({verdict})")
    return FastMode(name=name, backend=backend, precision=precision, model_file=model_file, needs=needs,
                    quantization=quant, reference=bool(raw.get("reference", False)), task=task,
                    deviation_px=deviation, measurement=measurement, passes=passes, verdict=verdict,
                    note=str(raw.get("note", "")))


def parse_contract_table(table: Any, path: str = "<table>") -> FastContract:
    """Validate a contract table (the JSON object) and return it parsed; FastContractError naming the field."""
    table = _obj(table, path, "the table")
    if table.get("format") != CONTRACT_FORMAT or table.get("version") != CONTRACT_FORMAT_VERSION:
        raise _err(path, f"format {table.get('format')!r} version {table.get('version')!r}, expected "
                         f"{CONTRACT_FORMAT!r} version {CONTRACT_FORMAT_VERSION} (write it with "
                         f"dtd-bench --contract)")
    limits = _obj(table.get("limits", DEFAULT_LIMITS), path, "limits")
    limits = {k: _number(limits.get(k), path, f"limits.{k}") for k in DEFAULT_LIMITS}
    task_sets = _obj(table.get("task_sets"), path, "task_sets")
    if not task_sets:
        raise _err(path, "task_sets is empty: a contract needs at least one measured task set")
    measurements = _obj(table.get("measurements", {}), path, "measurements")
    checked = {"limits": limits, "task_sets": task_sets, "measurements": measurements}
    modes = {name: _mode(name, raw, checked, path) for name, raw in _obj(table.get("modes"), path, "modes").items()}
    if not any(m.reference for m in modes.values()):
        raise _err(path, "no mode is the fp32 reference ('reference': true)")
    orders = {}
    for cls, raw in _obj(table.get("speed_order"), path, "speed_order").items():
        if cls not in CPU_CLASSES and cls != "default":
            raise _err(path, f"speed_order has CPU class {cls!r}, expected among {', '.join(CPU_CLASSES)} or 'default'")
        raw = _obj(raw, path, f"speed_order.{cls}")
        order = _str_list(raw.get("order"), path, f"speed_order.{cls}.order")
        missing = [m for m in order if m not in modes]
        if missing:
            raise _err(path, f"speed_order.{cls}.order names {missing[0]!r}, which is not among modes")
        if raw.get("basis") not in ("measured", "assumed"):
            raise _err(path, f"speed_order.{cls}.basis={raw.get('basis')!r}, expected 'measured' or 'assumed'")
        p50 = _obj(raw.get("p50_s", {}), path, f"speed_order.{cls}.p50_s")
        orders[cls] = SpeedOrder(modes=order, basis=raw["basis"], source=str(raw.get("source", "")),
                                 p50_s={k: _number(v, path, f"speed_order.{cls}.p50_s.{k}") for k, v in p50.items()})
    if not orders:
        raise _err(path, "speed_order is empty")
    used = sorted({m.measurement for m in modes.values() if m.measurement})
    inputs = sorted({str(_obj(measurements[u], path, f"measurements.{u}").get("input", "")) for u in used})
    if len(inputs) > 1:
        raise _err(path, f"its modes were measured at several input sizes ({', '.join(inputs)}): a mode's error "
                         "depends on the size, so a table holds one (write one table per size)")
    return FastContract(path=path, limits=limits, task_sets={str(k): str(v) for k, v in task_sets.items()},
                        measurements=measurements, modes=modes, speed_orders=orders, note=str(table.get("note", "")),
                        input=inputs[0] if inputs else "")


def shipped_contracts() -> dict[str, FastContract]:
    """The package's tables (:data:`SHIPPED_CONTRACTS`) by input size ("96x160", "192x320")."""
    return {t.input: t for t in map(load_contract, SHIPPED_CONTRACTS) if t.input}


def input_pixels(size: str) -> int | None:
    """Pixels of an ``"HxW"`` size, None when it is not one."""
    try:
        h, w = (int(v) for v in size.split("x"))
    except ValueError:
        return None
    return h * w if h > 0 and w > 0 else None


def load_contract(path: str | os.PathLike | None = None) -> FastContract:
    """Read a contract table (default :data:`DEFAULT_CONTRACT`); FastContractError for a missing or bad file."""
    p = Path(DEFAULT_CONTRACT if path is None else path)
    try:
        size = p.stat().st_size
        if size > MAX_CONTRACT_BYTES:
            raise _err(str(p), f"{size} bytes, more than the {MAX_CONTRACT_BYTES} a contract table may have")
        table = json.loads(p.read_bytes())
    except OSError as exc:
        raise _err(str(p), f"cannot read it ({exc.strerror or exc})") from None
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, bad UTF-8, nesting too deep
        raise _err(str(p), f"not valid JSON ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    return parse_contract_table(table, str(p))


