"""Backend ``onnx``: an exported DTD model on onnxruntime.

Loading checks what :class:`dtd_runtime.backends.base.NetworkBackend` checks; onnxruntime's
own parse error of a file it cannot load becomes a :class:`ModelError`.

One ``InferenceSession`` per instance, ``intra_op_num_threads`` set explicitly,
``inter_op_num_threads = 1``, sequential execution; ``run`` is thread-safe.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import onnxruntime as ort

from dtd_runtime.backends.base import NetworkBackend, Port
from dtd_runtime.contract import OUTPUT_NAMES


class OnnxBackend(NetworkBackend):
    """An exported DTD model on onnxruntime; see the module docstring."""

    name = "onnx"
    load_failure = "not a loadable ONNX model"

    def __init__(self, path: str | os.PathLike, *, threads: int = 2) -> None:
        super().__init__(path, threads=threads)

    def _load(self) -> None:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=["CPUExecutionProvider"])
        self.provider = self.session.get_providers()[0]

    def _graph_io(self) -> tuple[Sequence[Port], set[str]]:
        inputs = [Port(i.name, i.type == "tensor(float)", i.type, list(i.shape)) for i in self.session.get_inputs()]
        return inputs, {o.name for o in self.session.get_outputs()}

    def _run_graph(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.session.run(list(OUTPUT_NAMES), feeds)
