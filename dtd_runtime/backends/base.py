"""What every network backend shares: the file checks, the contract, the graph check and ``run``.

A backend runs an exported DTD ONNX model (graph contract in :mod:`dtd_runtime.model.contract`).
:class:`NetworkBackend` does, in this order: the file checks of
:func:`dtd_runtime.model.file.read_model_file` (missing, empty, not ONNX, truncated,
external data outside the model folder), the metadata contract (read from the protobuf, so the
same for every backend), the backend's own loading (:meth:`NetworkBackend._load`), and the check
that the loaded graph has inputs ``left``/``right`` of shape (1, 3, H, W) float32 at the
contract's size and outputs ``disparity``/``mask``. Every failure is a :class:`ModelError` (or a
:class:`UsageError` for a bad argument) naming the file.

A subclass implements :meth:`_load`, :meth:`_graph_io` and :meth:`_run_graph`; ``run`` and
``run_graph`` must be thread-safe.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, ClassVar, NamedTuple, Sequence

import numpy as np

from dtd_runtime.model.contract import INPUT_NAMES, OUTPUT_NAMES, ModelContract, parse_contract
from dtd_runtime.errors import DTDError, ModelError, first_line
from dtd_runtime.model.file import read_model_file


class Port(NamedTuple):
    """A graph input as a backend reports it."""

    name: str
    is_float32: bool
    type_name: str  # the backend's own spelling, for messages
    shape: list  # ints for static dims; None or a name for dynamic ones


def network_feeds(left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
    """Images of shape (H, W, 3) float RGB [0, 1] -> the graph's inputs, each of shape (1, 3, H, W) float32."""
    return {"left": np.ascontiguousarray(left.transpose(2, 0, 1)[None], np.float32),  # [1, 3, H, W]
            "right": np.ascontiguousarray(right.transpose(2, 0, 1)[None], np.float32)}  # [1, 3, H, W]


def network_outputs(path: Path, disp: np.ndarray, mask: np.ndarray,
                    h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The graph's ``disparity`` and ``mask`` (each of shape (1, 1, H, W)) -> what ``run`` returns."""
    if disp.size != h * w or mask.size != h * w:
        raise ModelError(f"{path}: outputs of shape {disp.shape} / {mask.shape}, expected (1, 1, {h}, {w})")
    disp = disp.reshape(h, w).astype(np.float32)  # [H, W]
    valid = np.isfinite(disp) & (disp > 0)  # [H, W]
    return np.where(valid, disp, 0).astype(np.float32), valid, mask.reshape(h, w) > 0.5


class NetworkBackend(ABC):
    """An exported DTD model loaded by one runtime; see the module docstring for what loading checks."""

    #: the registry name (:data:`dtd_runtime.backends.BACKENDS`), also ``StereoResult.backend``
    name: ClassVar[str]
    #: end of the error line when the runtime cannot load the file: "model 'm.onnx': <this> (<its first line>)"
    load_failure: ClassVar[str] = "cannot load it"
    #: the onnxruntime execution provider that runs the graph ("" for other runtimes)
    provider: str = ""
    #: with ``new_backend(..., precision="fast")``: what the fast mode chose and why
    #: (:class:`dtd_runtime.fast.FastChoice`); None for an explicit precision
    fast_choice: Any = None

    def __init__(self, path: str | os.PathLike, *, threads: int = 2, precision: str | None = None) -> None:
        p, meta = read_model_file(path, threads)
        self.path: Path = p
        self.threads = int(threads)
        self.contract: ModelContract = parse_contract(meta, source=str(path))
        #: what runs: ``precision`` (a backend's own mode, e.g. OpenVINO bf16), else the model file's
        self.precision: str = precision or self.contract.precision
        try:
            self._load()
        except DTDError:
            raise
        except Exception as exc:  # each runtime raises exception types of its own
            raise ModelError(f"model {str(path)!r}: {self.load_failure} ({first_line(exc)})") from None
        self._check_graph(*self._graph_io())

    @abstractmethod
    def _load(self) -> None:
        """Load ``self.path`` into the runtime (``self.contract`` is read already)."""

    @abstractmethod
    def _graph_io(self) -> tuple[Sequence[Port], set[str]]:
        """The loaded graph's inputs and the names of its outputs."""

    @abstractmethod
    def _run_graph(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Run the loaded graph: ``feeds`` as in :meth:`run_graph` -> [disparity, mask]."""

    def _check_graph(self, inputs: Sequence[Port], outputs: set[str]) -> None:
        by_name = {port.name: port for port in inputs}
        if set(by_name) != set(INPUT_NAMES):
            raise ModelError(f"{self.path}: inputs {sorted(by_name)}, expected {list(INPUT_NAMES)}")
        missing = [n for n in OUTPUT_NAMES if n not in outputs]
        if missing:
            raise ModelError(f"{self.path}: outputs {sorted(outputs)} lack {', '.join(missing)}")
        want = [1, 3, self.contract.input_height, self.contract.input_width]
        for port in by_name.values():
            if not port.is_float32 or len(port.shape) != 4 or any(
                    isinstance(s, int) and s != w for s, w in zip(port.shape, want)):
                raise ModelError(f"{self.path}: input {port.name!r} is {port.type_name} of shape {port.shape}, "
                                 f"expected float32 {want}")

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) of the network input."""
        return self.contract.input_width, self.contract.input_height

    def run(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Run on float32 RGB [0, 1] images of shape (H, W, 3) at the network input size.

        Returns (disparity float32 (H, W) in pixels of the network input, positive,
        left-referenced, 0 where invalid; valid bool (H, W): finite and positive;
        feature_mask bool (H, W): the network's feature-distance mask). The DTD disparity
        is dense: propagation fills the positions the feature mask rejects, so the
        feature mask does not invalidate pixels.
        """
        disp, mask = self.run_graph(network_feeds(left, right))
        return network_outputs(self.path, disp, mask, *left.shape[:2])

    def run_graph(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Bare inference: ``feeds`` {"left", "right"} of shape (1, 3, H, W) -> [disparity, mask], each (1, 1, H, W)."""
        try:
            return self._run_graph(feeds)
        except Exception as exc:  # the runtime's own exception types
            raise ModelError(f"{self.path}: inference failed ({first_line(exc)})") from None
