"""``precision="fast"``: the fastest configuration this CPU runs that meets the accuracy contract.

    engine = StereoDepth("dtd.onnx", precision="fast")       # or --precision fast on dtd-infer/-bench/-eval
    engine.fast_choice.summary()                              # what it chose, why, and its contract figures
    choice = resolve_fast("dtd.onnx")                         # the same choice, without loading anything

:func:`resolve_fast` takes the CPU class of
:func:`dtd_runtime.backends.capabilities.cpu_capabilities` and walks that class's speed order in
the contract table (:mod:`dtd_runtime.fast.table`): the first mode that passes the contract and
runs here (its backend installed, the CPU has what it needs, its model file exists: the model
itself, or for an int8 ``model_file`` the file beside it (:data:`dtd_runtime.model.siblings.MODEL_FILES`:
``<name>.int8.onnx`` that ``dtd-export --quantize int8`` writes, ``<name>.nncf_int8.onnx`` of
``dtd-export --quantize nncf-int8``), quantized the way the contract measured and from the same
weights) is chosen, and one INFO line says what and why. :func:`new_fast_backend` loads what it
chose. Users measure their own model and pass the table (``fast_contract=``, ``--fast-contract``).
"""


from __future__ import annotations

import logging
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from dtd_runtime.backends import NETWORK_BACKENDS as _BACKENDS
from dtd_runtime.backends import new_backend
from dtd_runtime.backends import capabilities as cpu
from dtd_runtime.backends.capabilities import CpuCapabilities
from dtd_runtime.errors import DTDError, UsageError
from dtd_runtime.fast.table import FastContract, FastMode, input_pixels, load_contract, shipped_contracts
from dtd_runtime.model.contract import (ENCODER_OUTPUTS, ModelContract, parse_contract, quantization_differences,
                                        quantization_matches)
from dtd_runtime.model.siblings import int8_path

if TYPE_CHECKING:
    from dtd_runtime.backends.base import NetworkBackend

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FastChoice:
    """What ``precision="fast"`` resolved to on this machine, why, and the contract figures behind it."""

    mode: str
    backend: str
    precision: str  # one of PRECISIONS, what new_backend gets
    model: str  # the file that runs (the model given, or its int8 version)
    model_precision: str  # what runs: the precision, or "int8" for an int8 file ("int8+bf16" with the bf16 hint)
    requested_model: str
    cpu_class: str
    cpu: str  # CpuCapabilities.describe()
    order_class: str  # the speed order used (the CPU class or "default")
    order_basis: str  # "measured" / "assumed", and the source
    figures: str  # FastMode.figures()
    task: Mapping[str, Mapping[str, float]]
    deviation_px: float | None
    limits: Mapping[str, float]
    measurement: Mapping[str, Any]
    contract: str  # path of the contract table
    #: (mode, why not) for each faster mode of the order that was not chosen
    skipped: tuple[tuple[str, str], ...] = ()
    #: the input size the verdicts were measured at, and the model's when they differ ("" when they match)
    measured_input: str = ""
    size_note: str = ""

    @property
    def label(self) -> str:
        """``'onnx int8'``, ``'openvino bf16-encoder'``: the backend and what runs (int8 for an int8 file)."""
        return f"{self.backend} {self.model_precision}"

    def summary(self) -> str:
        """One line: the configuration, the CPU, the faster modes skipped and why, the contract figures."""
        line = (f"fast = {self.label} on {Path(self.model).name} (mode {self.mode}; CPU {self.cpu}; "
                f"speed order {self.order_class}, {self.order_basis.split(' ')[0]}")
        if self.skipped:
            line += "; faster modes skipped: " + ", ".join(f"{m}: {why}" for m, why in self.skipped)
        src = self.measurement
        where = ", ".join(str(src[k]).split(" ")[0] if k == "weights" else str(src[k])[:10] if k == "date" else str(src[k])
                          for k in ("weights", "input", "machine", "date") if src.get(k))
        line += f"); contract: {self.figures}" + (f" (measured: {where})" if where else "")
        return line + (f"; {self.size_note}" if self.size_note else "")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["skipped"] = [list(s) for s in self.skipped]
        return d


def _model_contract(path: Path) -> ModelContract:
    from dtd_runtime.model.file import read_model_file

    p, meta = read_model_file(path, 1)
    return parse_contract(meta, source=str(p))


def _int8_file(mode: FastMode, model: Path, own: ModelContract) -> tuple[Path | None, str]:
    """(the int8 file to run, "") or (None, why not): the model itself if int8, else the file beside it."""
    path = model if own.precision == "int8" else int8_path(model, mode.model_file)
    if own.precision != "int8":
        if not path.is_file():
            return None, f"no {path.name} beside the model (dtd-export --quantize {mode.model_file})"
        try:
            q = _model_contract(path)
        except DTDError as exc:
            return None, f"{path.name} unusable: {exc}"
        if q.precision != "int8":
            return None, f"{path.name} is {q.precision}, not int8"
        if (q.input_height, q.input_width) != (own.input_height, own.input_width):
            return None, f"{path.name} is {q.input_height}x{q.input_width}, the model {own.input_height}x{own.input_width}"
        if q.source_sha256 and own.source_sha256 and q.source_sha256 != own.source_sha256:
            return None, f"{path.name} comes from other weights (source_sha256 differs)"
    else:
        q = own
    want = mode.quantization or {}
    if not quantization_matches(q.quantization_deviation, want):
        have, measured = quantization_differences(q.quantization_deviation, want)
        return None, f"{path.name} is quantized {have}, the contract measured {measured}"
    return path, ""


def _runnable(mode: FastMode, model: Path, own: ModelContract, caps: CpuCapabilities) -> tuple[Path | None, str]:
    """(file to run, "") when ``mode`` runs here, else (None, why not)."""
    from dtd_runtime.backends import available_backends
    from dtd_runtime.model.file import model_has_tensors

    if mode.backend not in available_backends():
        return None, f"backend {mode.backend} not installed"
    if "native_bf16" in mode.needs and not caps.native_bf16:
        return None, "no native bf16 on this CPU"
    if mode.model_file != "fp32":
        path, why = _int8_file(mode, model, own)
        if path is None:
            return None, why
    elif own.precision != "fp32":
        return None, f"needs the fp32 model ({model.name} is {own.precision})"
    else:
        path = model
    if "encoder_outputs" in mode.needs and not model_has_tensors(path, ENCODER_OUTPUTS):
        return None, f"{path.name} does not name the encoder outputs ({', '.join(ENCODER_OUTPUTS)})"
    return path, ""


def contract_for(size: str, contract: FastContract | str | os.PathLike | None = None) -> tuple[FastContract, str]:
    """(the table whose verdicts were measured at the model's input ``size`` "HxW", "") or, when there is none,
    (the nearest size's table, a note saying so), logged as one warning. ``contract``: one table (a parsed
    table or a file), else the package's (:func:`dtd_runtime.fast.shipped_contracts`)."""
    if isinstance(contract, FastContract):
        tables = [contract]
    elif contract is not None:
        tables = [load_contract(contract)]
    else:
        tables = list(shipped_contracts().values()) or [load_contract()]
    for table in tables:
        if table.input == size:
            return table, ""
    want = input_pixels(size) or 1

    def distance(t: FastContract) -> float:  # in scale: 96x160 is as far below 192x320 as 384x640 is above
        have = input_pixels(t.input)
        return abs(math.log(have / want)) if have else math.inf

    table = min(tables, key=distance)
    note = (f"no verdicts measured at the model's input {size}: those measured at {table.input or 'an unknown size'} "
            f"decide ({table.path})")
    log.warning("precision=fast: %s", note)
    return table, note


def resolve_fast(model: str | os.PathLike, *, backend: str | None = None,
                 contract: FastContract | str | os.PathLike | None = None,
                 capabilities: CpuCapabilities | None = None) -> FastChoice:
    """The configuration ``precision="fast"`` runs for ``model`` on this CPU (see the module docstring).

    ``backend``: keep to that backend's modes (None: any); ``contract``: a parsed table or a
    contract file (default: the package's table measured at the model's input size, or the nearest
    size's with a warning, :func:`contract_for`); ``capabilities``: default
    :func:`dtd_runtime.backends.capabilities.cpu_capabilities`. Loads no model; reads the
    model's metadata (and an int8 file's beside it). Logs one INFO line. Raises
    FastContractError for a bad table, ModelError for a bad model, UsageError when no mode of
    the order both passes the contract and runs here.
    """
    if backend is not None and backend not in _BACKENDS:
        raise UsageError(f"precision='fast' runs a model on {' or '.join(map(repr, _BACKENDS))}, not backend={backend!r}")
    caps = capabilities if capabilities is not None else cpu.cpu_capabilities()
    if model is None or not isinstance(model, (str, os.PathLike)):
        raise UsageError(f"precision='fast' needs a model path (an exported DTD .onnx), got {type(model).__name__}")
    model = Path(model)
    own = _model_contract(model)
    table, size_note = contract_for(f"{own.input_height}x{own.input_width}", contract)
    order_class, order = table.order_for(caps.cpu_class)
    skipped: list[tuple[str, str]] = []
    for name in order.modes:
        mode = table.modes[name]
        if backend is not None and mode.backend != backend:
            skipped.append((name, f"not backend {backend}"))
            continue
        if not mode.passes:
            skipped.append((name, f"fails the contract: {mode.verdict}"))
            continue
        path, why = _runnable(mode, model, own, caps)
        if path is None:
            skipped.append((name, why))
            continue
        basis = order.basis + (f" ({order.source})" if order.source else "")
        choice = FastChoice(mode=name, backend=mode.backend, precision=mode.precision, model=str(path),
                            model_precision=mode.precision if mode.model_file == "fp32" else
                            "int8" if mode.precision == "fp32" else f"int8+{mode.precision}",
                            requested_model=str(model), cpu_class=caps.cpu_class, cpu=caps.describe(),
                            order_class=order_class, order_basis=basis, figures=mode.figures(), task=mode.task,
                            deviation_px=mode.deviation_px, limits=table.limits,
                            measurement=dict(table.measurements.get(mode.measurement, {})), contract=table.path,
                            skipped=tuple(skipped), measured_input=table.input, size_note=size_note)
        log.info("precision=fast: %s", choice.summary())
        return choice
    raise UsageError(f"precision='fast': no mode of the {order_class} speed order of {table.path} passes the contract "
                     f"and runs here: " + "; ".join(f"{m}: {why}" for m, why in skipped))


def new_fast_backend(model: str | os.PathLike, *, backend: str | None = None, threads: int = 2,
                     cache_dir: str | os.PathLike | None = None,
                     contract: FastContract | str | os.PathLike | None = None) -> "NetworkBackend":
    """Load what :func:`resolve_fast` chooses for ``model``: a backend whose ``fast_choice`` says what and why.

    ``backend``: keep to that backend's modes (None: any); ``threads``, ``cache_dir``: as
    :func:`dtd_runtime.backends.new_backend`; ``contract``: the table (default the package's).
    """
    choice = resolve_fast(model, backend=backend, contract=contract)
    network = new_backend(choice.backend, choice.model, threads=threads, precision=choice.precision,
                          cache_dir=cache_dir)
    network.fast_choice = choice
    return network
