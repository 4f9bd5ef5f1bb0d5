"""Backend ``onnx``: an exported DTD model on onnxruntime, on the execution providers asked for.

Loading checks what :class:`dtd_runtime.backends.base.NetworkBackend` checks; onnxruntime's
own parse error of a file it cannot load becomes a :class:`ModelError`. ``providers``
(default: the CPU provider) follows :mod:`dtd_runtime.backends.providers`: unavailable ones
are refused, onnxruntime's silent retry on the CPU is off, and a session that fails to start
on one provider is retried on the next one of the list only (the explicit fallback).

One ``InferenceSession`` per instance, ``intra_op_num_threads`` set explicitly,
``inter_op_num_threads = 1``, sequential execution; ``run`` is thread-safe.

``cache_dir`` (default None: no cache): with the CPU provider alone, the graph after
onnxruntime's optimisations is saved there once (``ort-<key>.onnx``, key: model SHA-256,
onnxruntime version, optimisation level, providers, CPU; :mod:`dtd_runtime.model.cache`)
and later sessions load it with graph optimisations off, which shortens session start. The
results are those of the uncached session (tested). An unusable entry is rebuilt. With other
providers the cache is not used (their own caches, e.g. ``--trt-cache``, apply).
"""

from __future__ import annotations

import logging
import os
from typing import Sequence

import numpy as np
import onnxruntime as ort

from dtd_runtime.backends.base import NetworkBackend, Port
from dtd_runtime.model.cache import cache_folder, cache_key, cpu_signature, discard, file_sha256
from dtd_runtime.backends.providers import ProviderSpec, active_provider, resolve_providers
from dtd_runtime.model.contract import OUTPUT_NAMES
from dtd_runtime.errors import ModelError, first_line

log = logging.getLogger(__name__)


class OnnxBackend(NetworkBackend):
    """An exported DTD model on onnxruntime; see the module docstring."""

    name = "onnx"
    load_failure = "not a loadable ONNX model"

    def __init__(self, path: str | os.PathLike, *, threads: int = 2,
                 providers: Sequence[ProviderSpec] | None = None,
                 cache_dir: str | os.PathLike | None = None) -> None:
        #: (provider, options) pairs asked for, in order of preference
        self.requested_providers = resolve_providers(providers, ort.get_available_providers())
        self.cache_dir = cache_folder(cache_dir)
        #: the cache entry loaded or written ("" without a cache); ``cache_hit``: loaded, not rebuilt
        self.cache_entry = ""
        self.cache_hit = False
        super().__init__(path, threads=threads)

    def _options(self) -> ort.SessionOptions:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        return opts

    def _load(self) -> None:
        opts = self._options()
        chain = list(self.requested_providers)
        if self.cache_dir is not None and [name for name, _ in chain] == ["CPUExecutionProvider"]:
            self._load_cached(opts, chain)
            return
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

    def _load_cached(self, opts: ort.SessionOptions, chain: list) -> None:
        """The CPU session through the cache: load the saved optimised graph, else build and save it."""
        key = cache_key(file_sha256(self.path), ort.__version__, int(opts.graph_optimization_level), chain,
                        cpu_signature())
        entry = self.cache_dir / f"ort-{key}.onnx"
        self.cache_entry = str(entry)
        if entry.is_file():
            cached = self._options()
            cached.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # applied already
            try:
                self.session = ort.InferenceSession(str(entry), sess_options=cached, providers=chain,
                                                    enable_fallback=0)
                self.cache_hit = True
                self.provider = "CPUExecutionProvider"
                return
            except Exception as exc:  # onnxruntime's own exception types
                discard(entry, first_line(exc))
        tmp = entry.with_name(f".{entry.name}.{os.getpid()}.tmp")
        opts.optimized_model_filepath = str(tmp)
        self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=chain, enable_fallback=0)
        self.provider = "CPUExecutionProvider"
        try:
            os.replace(tmp, entry)
        except OSError as exc:  # no entry this time; the session itself is fine
            log.warning("cannot write the model cache entry %s (%s)", entry, exc.strerror or exc)
            tmp.unlink(missing_ok=True)

    def _graph_io(self) -> tuple[Sequence[Port], set[str]]:
        inputs = [Port(i.name, i.type == "tensor(float)", i.type, list(i.shape)) for i in self.session.get_inputs()]
        return inputs, {o.name for o in self.session.get_outputs()}

    def _run_graph(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.session.run(list(OUTPUT_NAMES), feeds)
