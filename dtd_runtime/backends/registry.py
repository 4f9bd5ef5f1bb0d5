"""The backend registry: which backends exist, which are installed, and one way to make one.

    from dtd_runtime.backends import new_backend, available_backends
    net = new_backend("onnx", "dtd.onnx", threads=2)           # a NetworkBackend
    net = new_backend("onnx", "dtd.onnx", providers=["cuda", "cpu"])   # onnxruntime execution providers
    disp, valid, feature_mask = net.run(left, right)           # float RGB [0, 1] at net.input_size

:data:`BACKENDS` lists every name the CLIs' ``--backend`` and ``StereoDepth(backend=...)``
accept. ``onnx`` and ``openvino`` run an exported model (:mod:`dtd_runtime.backends.onnxruntime`,
:mod:`dtd_runtime.backends.openvino`, both :class:`~dtd_runtime.backends.base.NetworkBackend`);
``sgm`` is OpenCV's semi-global matching, run by :class:`dtd_runtime.stereo.StereoDepth` itself.
A backend module is imported only when one is made, so naming them costs nothing.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

from dtd_runtime.model.contract import FAST, PRECISIONS, REQUESTED_PRECISIONS
from dtd_runtime.errors import UsageError

if TYPE_CHECKING:
    from dtd_runtime.backends.base import NetworkBackend


@dataclass(frozen=True)
class BackendInfo:
    """One entry of :data:`BACKENDS`."""

    name: str
    #: one line for ``--help``
    summary: str
    #: "module:Class" of the NetworkBackend; "" for SGM (no model)
    target: str
    #: runtime precisions it runs (names of :data:`dtd_runtime.model.contract.PRECISIONS`)
    precisions: tuple[str, ...]
    #: packages it needs at run time
    requires: tuple[str, ...]
    #: whether it takes onnxruntime execution providers (``providers=``)
    providers: bool = False


BACKENDS: dict[str, BackendInfo] = {b.name: b for b in (
    BackendInfo("onnx", "the model on onnxruntime (default with a model)",
                "dtd_runtime.backends.onnxruntime:OnnxBackend", ("fp32",), ("onnxruntime",), providers=True),
    BackendInfo("openvino", "the model on OpenVINO's CPU plugin (extra [openvino])",
                "dtd_runtime.backends.openvino:OpenVinoBackend", tuple(PRECISIONS), ("openvino",)),
    BackendInfo("sgm", "OpenCV semi-global matching, no model", "", ("fp32",), ("cv2",)),
)}
#: names of the backends that run an exported model
NETWORK_BACKENDS = tuple(name for name, b in BACKENDS.items() if b.target)


def available_backends() -> tuple[str, ...]:
    """Names of the backends whose packages are installed (found, not imported)."""
    return tuple(name for name, b in BACKENDS.items() if all(importlib.util.find_spec(r) for r in b.requires))


def backend_info(name: str) -> BackendInfo:
    """The registry entry of ``name``; UsageError naming the known ones."""
    if not isinstance(name, str) or name not in BACKENDS:
        known = ", ".join(map(repr, BACKENDS))
        raise UsageError(f"backend={name!r}, expected one of {known}")
    return BACKENDS[name]


def resolve_precision(backend: str | None, precision: str) -> str:
    """The concrete precision ``backend`` runs for the requested ``precision``; UsageError if none.

    Every construction path (``new_backend``, ``StereoDepth``, the CLIs) goes through here.
    ``"fast"`` (:data:`dtd_runtime.model.contract.SYMBOLIC_PRECISIONS`) is returned as is for a network
    backend or ``backend=None`` (any): it needs the model file and the CPU to resolve, which
    :func:`dtd_runtime.fast.new_fast_backend` does (the policy above this registry).
    """
    if precision == FAST:
        if backend is not None and backend not in NETWORK_BACKENDS:
            raise UsageError(f"precision={FAST!r} picks a configuration to run a model; backend {backend!r} runs none "
                             f"(use {' or '.join(map(repr, NETWORK_BACKENDS))}, or no backend)")
        return precision
    info = backend_info(backend or "onnx")
    backend = info.name
    if not isinstance(precision, str) or precision not in PRECISIONS:
        raise UsageError(f"precision={precision!r}, expected one of {', '.join(map(repr, REQUESTED_PRECISIONS))}")
    if precision not in info.precisions:
        which = " or ".join(repr(n) for n, b in BACKENDS.items() if precision in b.precisions)
        raise UsageError(f"precision={precision!r} needs backend={which} (backend {backend!r} has no precision "
                         f"modes: it runs what the model file holds)")
    return precision


def check_providers(backend: str, providers: Sequence[Any] | None) -> None:
    """UsageError when ``providers`` are given to a backend that takes none (all but ``onnx``)."""
    if providers is not None and not backend_info(backend).providers:
        takes = " or ".join(repr(n) for n, b in BACKENDS.items() if b.providers)
        raise UsageError(f"providers={providers!r} need backend={takes} (onnxruntime execution providers); "
                         f"backend {backend!r} takes none")


def check_fast_providers(providers: Sequence[Any] | None) -> None:
    """UsageError when execution providers come with ``precision="fast"`` (its contract was measured on the CPU)."""
    if providers is not None:
        raise UsageError(f"precision={FAST!r} chooses among CPU configurations (its contract was measured on "
                         f"the CPU); with providers={providers!r} give an explicit precision")


def backend_label(backend: str, provider: str = "") -> str:
    """What summary lines print: ``onnx (cuda)`` (backend and short provider name), or the backend alone."""
    if not provider:
        return backend
    from dtd_runtime.backends.providers import short_name

    return f"{backend} ({short_name(provider)})"


def new_backend(name: str | None, path: str | os.PathLike, *, threads: int = 2, precision: str = "fp32",
                providers: Sequence[Any] | None = None,
                cache_dir: str | os.PathLike | None = None) -> "NetworkBackend":
    """Load the exported model at ``path`` on backend ``name`` (one of :data:`NETWORK_BACKENDS`).

    ``threads``: inference threads; ``precision``: one of :data:`PRECISIONS` that the backend
    runs (:func:`resolve_precision`; ``"fast"`` is the policy's, :func:`dtd_runtime.fast.new_fast_backend`);
    ``providers``: onnxruntime execution providers, backend ``onnx`` only
    (:mod:`dtd_runtime.backends.providers`; None: the CPU provider); ``cache_dir``: the
    runtime's compiled-model cache folder (None: none). Raises UsageError for a bad argument,
    ModelError for a bad model file.
    """
    precision = resolve_precision(name, precision)
    if precision == FAST:
        check_fast_providers(providers)
        raise UsageError(f"new_backend runs an explicit precision; precision={FAST!r} is chosen by the fast policy: "
                         f"dtd_runtime.fast.new_fast_backend(path) or StereoDepth(model, precision={FAST!r})")
    if name is None:
        raise UsageError("new_backend: name=None (any backend) only goes with precision='fast'")
    info = backend_info(name)
    if not info.target:
        raise UsageError(f"backend {name!r} runs no model; use StereoDepth(backend={name!r})")
    check_providers(name, providers)
    module, cls_name = info.target.split(":")
    cls = getattr(importlib.import_module(module), cls_name)
    kwargs: dict[str, Any] = {"precision": precision} if len(info.precisions) > 1 else {}
    if info.providers:
        kwargs["providers"] = providers
    if cache_dir is not None:  # the backends' compiled-model cache (CACHE_DIR / saved optimised model)
        kwargs["cache_dir"] = cache_dir
    return cls(path, threads=threads, **kwargs)


