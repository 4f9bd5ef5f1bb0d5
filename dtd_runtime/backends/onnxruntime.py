"""Backend ``onnx``: an exported DTD model on onnxruntime, on the execution providers asked for.

Loading checks what :class:`dtd_runtime.backends.base.NetworkBackend` checks; onnxruntime's
own parse error of a file it cannot load becomes a :class:`ModelError`. ``providers``
(default: the CPU provider) follows :mod:`dtd_runtime.backends.providers`: unavailable ones
are refused, onnxruntime's silent retry on the CPU is off, and a session that fails to start
on one provider is retried on the next one of the list only (the explicit fallback).

One ``InferenceSession`` per instance, ``intra_op_num_threads`` set explicitly,
``inter_op_num_threads = 1``, sequential execution; ``run`` is thread-safe.
"""

from __future__ import annotations

import logging
import os
from typing import Sequence

import numpy as np
import onnxruntime as ort

from dtd_runtime.backends.base import NetworkBackend, Port
from dtd_runtime.backends.providers import ProviderSpec, active_provider, resolve_providers
from dtd_runtime.contract import OUTPUT_NAMES
from dtd_runtime.errors import ModelError, first_line

log = logging.getLogger(__name__)


class OnnxBackend(NetworkBackend):
    """An exported DTD model on onnxruntime; see the module docstring."""

    name = "onnx"
    load_failure = "not a loadable ONNX model"

    def __init__(self, path: str | os.PathLike, *, threads: int = 2,
                 providers: Sequence[ProviderSpec] | None = None) -> None:
        #: (provider, options) pairs asked for, in order of preference
        self.requested_providers = resolve_providers(providers, ort.get_available_providers())
        super().__init__(path, threads=threads)

    def _load(self) -> None:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        chain = list(self.requested_providers)
        while True:
            try:  # enable_fallback=0: no silent retry on the CPU provider, at creation or in run()
                self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=chain,
                                                    enable_fallback=0)
                break
            except Exception as exc:  # onnxruntime's own exception types
                if len(chain) == 1 and chain[0][0] != "CPUExecutionProvider":
                    raise ModelError(f"model {str(self.path)!r}: onnxruntime cannot start it on {chain[0][0]} "
                                     f"({first_line(exc)})") from None
                if len(chain) == 1:
                    raise
                log.warning("onnxruntime cannot start %s on %s (%s); trying %s, next in the providers requested",
                            self.path, chain[0][0], first_line(exc), chain[1][0])
                chain = chain[1:]
        #: the provider that runs the graph: the first requested one onnxruntime enabled
        self.provider = active_provider([name for name, _ in self.requested_providers], self.session.get_providers())

    def _graph_io(self) -> tuple[Sequence[Port], set[str]]:
        inputs = [Port(i.name, i.type == "tensor(float)", i.type, list(i.shape)) for i in self.session.get_inputs()]
        return inputs, {o.name for o in self.session.get_outputs()}

    def _run_graph(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.session.run(list(OUTPUT_NAMES), feeds)
