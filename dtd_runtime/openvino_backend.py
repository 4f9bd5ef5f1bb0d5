"""Run an exported DTD ONNX model with OpenVINO's CPU plugin (optional: ``pip install "dtd-runtime[openvino]"``).

The same ``.onnx`` file as :class:`dtd_runtime.onnx_backend.OnnxBackend`, the
same checks before loading (file, external-data locations, the metadata
contract, read here from the protobuf without onnxruntime), the same
``run`` contract. OpenVINO reads the com.microsoft MultiHeadAttention /
BiasGelu / Gelu nodes of the default export itself.

``precision``:

* ``"fp32"`` (default): the plugin's inference precision is pinned to f32.
  OpenVINO's own default on CPUs with AMX or AVX512-BF16 is bf16, so it is
  always set explicitly. Exact maths: the disparity matches onnxruntime to
  about 1e-4 px (benchmarks/latency.py records it).
* ``"bf16"``: matrix products, attention and element-wise ops in bfloat16 on
  AMX (the plugin chooses which ops run in bf16).
* ``"bf16-encoder"``: the graph is split where the head reads the encoder's
  two features (tensors ``encoder_coarse`` / ``encoder_fine``, named by
  dtd-export); the ViT runs in bf16, the head (mask, transformer, matching,
  propagation, refinement) in f32. Two compiled models, one call.

Both bf16 modes are approximations: measure their deviation on your data with
your weights (``python -m benchmarks.int8_deviation --variants
noise:0.5,openvino:bf16-encoder``) before using them. They are refused on CPUs
without native bf16 (where OpenVINO would emulate or silently fall back).

One compiled model per instance, ``INFERENCE_NUM_THREADS`` = ``threads``,
one stream, latency hint. ``run`` is thread-safe: each call takes an idle
infer request from a pool (one request per concurrent caller, so memory
grows with concurrency as it does with onnxruntime's per-run buffers).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

from dtd_runtime.contract import INPUT_NAMES, OUTPUT_NAMES, ModelContract, parse_contract
from dtd_runtime.errors import ModelError, UsageError
from dtd_runtime.onnx_backend import _first_line, model_metadata, network_feeds, network_outputs, read_model_file

#: precision name -> OpenVINO INFERENCE_PRECISION_HINT of (encoder, head); head None: one graph
PRECISIONS: dict[str, tuple[str, str | None]] = {"fp32": ("f32", None), "bf16": ("bf16", None),
                                                 "bf16-encoder": ("bf16", "f32")}
#: the encoder features where the head reads them, named so by dtd-export (export.optimize.ENCODER_OUTPUTS)
ENCODER_OUTPUTS = ("encoder_coarse", "encoder_fine")


def import_openvino() -> Any:
    """The ``openvino`` module, or UsageError saying how to install it."""
    try:
        import openvino
    except ImportError as exc:
        raise UsageError(f"backend 'openvino' needs the openvino package ({exc}); "
                         "install it with: pip install 'dtd-runtime[openvino]'") from None
    return openvino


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


class OpenVinoBackend:
    """An exported DTD model on OpenVINO's CPU plugin; see the module docstring."""

    def __init__(self, path: str | os.PathLike, *, threads: int = 2, precision: str = "fp32") -> None:
        if precision not in PRECISIONS:
            raise UsageError(f"precision={precision!r}, expected one of {', '.join(map(repr, PRECISIONS))}")
        p, data = read_model_file(path, threads)
        self.path: Path = p
        self.precision = precision
        try:
            meta = model_metadata(data)
        except ValueError as exc:
            raise ModelError(f"{p}: not a valid ONNX file ({exc})") from None
        del data
        self.contract: ModelContract = parse_contract(meta, source=str(path))
        enc_hint, head_hint = PRECISIONS[precision]
        uses_bf16 = "bf16" in (enc_hint, head_hint)
        if uses_bf16 and self.contract.precision != "fp32":
            raise UsageError(f"precision={precision!r} needs an fp32 model; {p} is {self.contract.precision}")
        ov = import_openvino()
        core = ov.Core()
        if uses_bf16 and not native_bf16(core):
            caps = list(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
            raise UsageError(f"precision={precision!r}: this CPU has no native bf16 (OpenVINO capabilities {caps})")

        try:
            if head_hint is None:
                self.compiled = core.compile_model(str(p), "CPU", compile_config(enc_hint, threads))
                self.head = None
            else:
                encoder, head = split_at_encoder(ov, core, p)
                self.compiled = core.compile_model(encoder, "CPU", compile_config(enc_hint, threads))
                self.head = core.compile_model(head, "CPU", compile_config(head_hint, threads))
        except ModelError:
            raise
        except Exception as exc:  # OpenVINO raises RuntimeError subclasses of its own
            raise ModelError(f"model {str(path)!r}: OpenVINO cannot load it ({_first_line(exc)})") from None
        self._check_graph(ov.Type.f32, self.compiled.inputs, self.head.outputs if self.head else self.compiled.outputs)
        self._idle: list[Any] = []
        self._lock = threading.Lock()

    def _check_graph(self, f32: Any, input_ports: Any, output_ports: Any) -> None:
        inputs = {next(iter(i.get_names())): i for i in input_ports}
        outputs = {n for o in output_ports for n in o.get_names()}
        if set(inputs) != set(INPUT_NAMES):
            raise ModelError(f"{self.path}: inputs {sorted(inputs)}, expected {list(INPUT_NAMES)}")
        missing = [n for n in OUTPUT_NAMES if n not in outputs]
        if missing:
            raise ModelError(f"{self.path}: outputs {sorted(outputs)} lack {', '.join(missing)}")
        want = [1, 3, self.contract.input_height, self.contract.input_width]
        for name, port in inputs.items():
            shape = port.get_partial_shape()
            dims = [d.get_length() if d.is_static else None for d in shape]
            if port.get_element_type() != f32 or len(dims) != 4 or any(
                    d is not None and d != w for d, w in zip(dims, want)):
                raise ModelError(f"{self.path}: input {name!r} is {port.get_element_type()} of shape {dims}, "
                                 f"expected float32 {want}")

    def _new_request(self) -> Any:
        if self.head is None:
            return self.compiled.create_infer_request()
        return self.compiled.create_infer_request(), self.head.create_infer_request()

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) of the network input."""
        return self.contract.input_width, self.contract.input_height

    def run(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Run on float32 RGB [0, 1] images of shape (H, W, 3) at the network input size.

        Returns what :meth:`dtd_runtime.onnx_backend.OnnxBackend.run` returns: (disparity
        float32 (H, W) in pixels of the network input, positive, left-referenced, 0 where
        invalid; valid bool (H, W); feature_mask bool (H, W)).
        """
        disp, mask = self.run_graph(network_feeds(left, right))
        return network_outputs(self.path, disp, mask, *left.shape[:2])

    def run_graph(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Bare inference: ``feeds`` {"left", "right"} of shape (1, 3, H, W) -> [disparity, mask], each (1, 1, H, W)."""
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
        except Exception as exc:  # OpenVINO's own exception types
            raise ModelError(f"{self.path}: inference failed ({_first_line(exc)})") from None
        finally:
            with self._lock:
                self._idle.append(request)
