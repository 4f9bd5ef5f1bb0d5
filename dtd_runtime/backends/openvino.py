"""Backend ``openvino``: an exported DTD model on OpenVINO's CPU plugin (optional: ``pip install "dtd-runtime[openvino]"``).

The same ``.onnx`` file as :class:`dtd_runtime.backends.onnxruntime.OnnxBackend`, the
same checks before loading and the same ``run`` contract
(:class:`dtd_runtime.backends.base.NetworkBackend`). OpenVINO reads the com.microsoft
MultiHeadAttention / BiasGelu / Gelu nodes of the default export itself.

``precision``:

* ``"fp32"`` (default): the plugin's inference precision is pinned to f32.
  OpenVINO's own default on CPUs with AMX or AVX512-BF16 is bf16, so it is
  always set explicitly. Exact maths: the disparity matches onnxruntime to
  about 1e-4 px (benchmarks/latency.py records it).
* ``"bf16"``: matrix products, attention and element-wise ops in bfloat16 on
  AMX (the plugin chooses which ops run in bf16). Also on a static QDQ int8 file
  (``dtd-export --quantize nncf-int8``): its quantized MatMuls run in int8, the rest in bf16.
* ``"bf16-encoder"``: the graph is split where the head reads the encoder's
  two features (tensors ``encoder_coarse`` / ``encoder_fine``, named by
  dtd-export); the ViT runs in bf16, the head (mask, transformer, matching,
  propagation, refinement) in f32. Two compiled models, one call.

Both bf16 modes are approximations: measure their deviation on your data with
your weights (``dtd-bench --contract OUT.json --model M.onnx --data HELD_BACK`` scores
every mode against fp32) before using them. They are refused on CPUs
without native bf16 (where OpenVINO would emulate or silently fall back).

``cache_dir`` (default None: no cache): OpenVINO's ``CACHE_DIR``, in
``<cache_dir>/openvino/<model SHA-256 + OpenVINO version>`` (the file's own folder, so an edited
model file never meets the blob of its old content); later compiles import the blob instead of
compiling (``cache_hit``). Results are those of a fresh compile (tested); a corrupt blob is
recompiled by OpenVINO itself (tested). :mod:`dtd_runtime.model.cache`.

One compiled model per instance, ``INFERENCE_NUM_THREADS`` = ``threads``,
one stream, latency hint. ``run`` is thread-safe: each call takes an idle
infer request from a pool (one request per concurrent caller, so memory
grows with concurrency as it does with onnxruntime's per-run buffers).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dtd_runtime.backends.base import NetworkBackend, Port
from dtd_runtime.model.cache import cache_folder, cache_key, file_sha256
from dtd_runtime.model.contract import ENCODER_OUTPUTS, OUTPUT_NAMES, PRECISIONS, quantization_matches
from dtd_runtime.errors import ModelError, UsageError, require_extra

#: precision -> OpenVINO INFERENCE_PRECISION_HINT of (encoder, head); head None: one graph
PRECISION_HINTS: dict[str, tuple[str, str | None]] = dict(zip(
    PRECISIONS, (("f32", None), ("bf16", None), ("bf16", "f32")), strict=True))


#: what else a bf16 precision accepts, for its error message
STATIC_INT8_NOTE = {"bf16": " or a static QDQ int8 one (dtd-export --quantize nncf-int8)", "bf16-encoder": ""}


def static_int8(contract) -> bool:
    """True for a static QDQ int8 file (``dtd.quantization_deviation`` mode "static ...": NNCF, or
    ``dtd-export --quantize int8 --calibration-images``), whose int8 MatMuls OpenVINO keeps in int8 under
    the bf16 hint, the other ops in bf16 (timed and judged with the NNCF file: benchmarks/README.md)."""
    return contract.precision == "int8" and quantization_matches(contract.quantization_deviation or {}, {"mode": "static"})


def import_openvino() -> Any:
    """The ``openvino`` module, or UsageError saying how to install it."""
    return require_extra("openvino", "backend 'openvino'", "openvino")


def openvino_version() -> str | None:
    """Installed OpenVINO version, None without it (no import error)."""
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("openvino")
    except PackageNotFoundError:
        return None


def compile_config(hint: str, threads: int, **extra: Any) -> dict[str, Any]:
    """CPU plugin properties: inference precision ``hint`` ("f32"/"bf16"), ``threads``, one stream, latency."""
    return {"INFERENCE_PRECISION_HINT": hint, "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1,
            "INFERENCE_NUM_THREADS": int(threads), **extra}


def native_bf16(core: Any) -> bool:
    """Whether OpenVINO's CPU plugin reports native bf16 (AMX or AVX512-BF16) on this machine."""
    return "BF16" in list(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))


def split_at_encoder(ov: Any, core: Any, path: Path) -> tuple[Any, Any]:
    """(encoder, head) ``ov.Model`` s of an exported file, cut at ``ENCODER_OUTPUTS``.

    The encoder maps (left, right) to the two features; the head takes (left, right, features)
    to the graph's outputs. ModelError if the file lacks the named tensors (exported before
    they were named, or not by dtd-export).
    """
    encoder = core.read_model(str(path))
    ports = {n: o for op in encoder.get_ordered_ops() for o in op.outputs() for n in o.get_names()
             if n in ENCODER_OUTPUTS}
    missing = [n for n in ENCODER_OUTPUTS if n not in ports]
    if missing:
        raise ModelError(f"{path}: no tensor {', '.join(missing)}; precision 'bf16-encoder' needs a model "
                         f"exported by this dtd-export (it names the encoder outputs)")
    head = encoder.clone()  # read the file once; the head is cut from a copy
    encoder = ov.Model([ports[n] for n in ENCODER_OUTPUTS], encoder.get_parameters(), "dtd_encoder")
    params = []
    for op in head.get_ordered_ops():
        for out in op.outputs():
            name = next((n for n in out.get_names() if n in ENCODER_OUTPUTS), None)
            if name is None:
                continue
            param = ov.op.Parameter(out.get_element_type(), out.get_partial_shape())
            param.output(0).set_names({name})
            param.set_friendly_name(name)
            for target in list(out.get_target_inputs()):
                target.replace_source_output(param.output(0))
            params.append(param)
    head = ov.Model(head.outputs, [*head.get_parameters(), *params], "dtd_head")
    return encoder, head


class OpenVinoBackend(NetworkBackend):
    """An exported DTD model on OpenVINO's CPU plugin; see the module docstring."""

    name = "openvino"
    load_failure = "OpenVINO cannot load it"

    def __init__(self, path: str | os.PathLike, *, threads: int = 2, precision: str = "fp32",
                 cache_dir: str | os.PathLike | None = None) -> None:
        if precision not in PRECISION_HINTS:
            raise UsageError(f"precision={precision!r}, expected one of {', '.join(map(repr, PRECISION_HINTS))}")
        self._idle: list[Any] = []
        self._lock = threading.Lock()
        self._cache_root = cache_folder(cache_dir, "openvino")
        #: the CACHE_DIR used ("" without a cache); ``cache_hit``: every compiled model came from it
        self.cache_entry = ""
        self.cache_hit = False
        super().__init__(path, threads=threads, precision=precision)

    def _load(self) -> None:
        enc_hint, head_hint = PRECISION_HINTS[self.precision]
        uses_bf16 = "bf16" in (enc_hint, head_hint)
        if uses_bf16 and self.contract.precision != "fp32" and not (self.precision == "bf16" and static_int8(self.contract)):
            raise UsageError(f"precision={self.precision!r} needs an fp32 model{STATIC_INT8_NOTE[self.precision]}; "
                             f"{self.path} is {self.contract.precision}")
        ov = import_openvino()
        core = ov.Core()
        if uses_bf16 and not native_bf16(core):
            caps = list(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
            raise UsageError(f"precision={self.precision!r}: this CPU has no native bf16 (OpenVINO capabilities {caps})")
        self._f32 = ov.Type.f32
        extra = {}
        if self._cache_root is not None:
            folder = self._cache_root / cache_key(file_sha256(self.path), ov.get_version())
            folder.mkdir(exist_ok=True)
            self.cache_entry = str(folder)
            extra["CACHE_DIR"] = self.cache_entry
        if head_hint is None:
            self.compiled = core.compile_model(str(self.path), "CPU", compile_config(enc_hint, self.threads, **extra))
            self.head = None
        else:
            encoder, head = split_at_encoder(ov, core, self.path)
            self.compiled = core.compile_model(encoder, "CPU", compile_config(enc_hint, self.threads, **extra))
            self.head = core.compile_model(head, "CPU", compile_config(head_hint, self.threads, **extra))
        if extra:
            self.cache_hit = all(bool(m.get_property("LOADED_FROM_CACHE")) for m in (self.compiled, self.head) if m)

    def _graph_io(self) -> tuple[Sequence[Port], set[str]]:
        inputs = []
        for port in self.compiled.inputs:
            dims = [d.get_length() if d.is_static else None for d in port.get_partial_shape()]
            inputs.append(Port(next(iter(port.get_names())), port.get_element_type() == self._f32,
                               str(port.get_element_type()), dims))
        outputs = (self.head or self.compiled).outputs
        return inputs, {n for o in outputs for n in o.get_names()}

    def _new_request(self) -> Any:
        if self.head is None:
            return self.compiled.create_infer_request()
        return self.compiled.create_infer_request(), self.head.create_infer_request()

    def _run_graph(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        with self._lock:
            request = self._idle.pop() if self._idle else self._new_request()
        try:
            if self.head is None:
                request.infer(feeds)
                return [np.array(request.get_tensor(name).data, copy=True) for name in OUTPUT_NAMES]
            enc, head = request
            enc.infer(feeds)
            head.infer({**feeds, **{name: enc.get_tensor(name).data for name in ENCODER_OUTPUTS}})
            return [np.array(head.get_tensor(name).data, copy=True) for name in OUTPUT_NAMES]
        finally:
            with self._lock:
                self._idle.append(request)
