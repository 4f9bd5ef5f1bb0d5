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
  AMX (the plugin's choice of ops; reductions and TopK stay f32). This is an
  approximation: measure its deviation on your data with your weights
  (``python -m benchmarks.int8_deviation --variants openvino:bf16``) before
  using it. Refused on CPUs without native bf16 (where OpenVINO would emulate
  or silently fall back).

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

#: precision name -> OpenVINO INFERENCE_PRECISION_HINT
PRECISIONS = {"fp32": "f32", "bf16": "bf16"}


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


def native_bf16(core: Any) -> bool:
    """Whether OpenVINO's CPU plugin reports native bf16 (AMX or AVX512-BF16) on this machine."""
    return "BF16" in list(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))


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
        if precision == "bf16" and self.contract.precision != "fp32":
            raise UsageError(f"precision='bf16' needs an fp32 model; {p} is {self.contract.precision}")
        ov = import_openvino()
        core = ov.Core()
        if precision == "bf16" and not native_bf16(core):
            caps = list(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
            raise UsageError(f"precision='bf16': this CPU has no native bf16 (OpenVINO capabilities {caps})")
        config = {"INFERENCE_PRECISION_HINT": PRECISIONS[precision], "PERFORMANCE_HINT": "LATENCY",
                  "NUM_STREAMS": 1, "INFERENCE_NUM_THREADS": int(threads)}
        try:
            self.compiled = core.compile_model(str(p), "CPU", config)
        except Exception as exc:  # OpenVINO raises RuntimeError subclasses of its own
            raise ModelError(f"model {str(path)!r}: OpenVINO cannot load it ({_first_line(exc)})") from None
        self._check_graph(ov.Type.f32)
        self._idle: list[Any] = []
        self._lock = threading.Lock()

    def _check_graph(self, f32: Any) -> None:
        inputs = {next(iter(i.get_names())): i for i in self.compiled.inputs}
        outputs = {n for o in self.compiled.outputs for n in o.get_names()}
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
            request = self._idle.pop() if self._idle else self.compiled.create_infer_request()
        try:
            request.infer(feeds)
            return [np.array(request.get_tensor(name).data, copy=True) for name in OUTPUT_NAMES]
        except Exception as exc:  # OpenVINO's own exception types
            raise ModelError(f"{self.path}: inference failed ({_first_line(exc)})") from None
        finally:
            with self._lock:
                self._idle.append(request)
