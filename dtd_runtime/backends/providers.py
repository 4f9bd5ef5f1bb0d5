"""onnxruntime execution providers: names, options, availability, and no silent fallback.

``providers`` (``StereoDepth(model, providers=[...])``, ``--providers cuda,cpu``) is an ordered
list; each item is a short name (:data:`PROVIDER_NAMES`: cpu, cuda, tensorrt, openvino, coreml,
directml), a full onnxruntime name (``"CUDAExecutionProvider"``), or a pair (name, options),
e.g. ``("tensorrt", {"trt_fp16_enable": True, "trt_engine_cache_path": "trt-cache"})``.

Rules:

* a provider the installed onnxruntime lacks (``onnxruntime.get_available_providers()``) is a
  :class:`UsageError` that lists the available ones and names the package that has it;
* onnxruntime's own retry on the CPU provider (when a session or a run fails on an
  accelerator) is switched off; falling back is explicit: the next provider of the list
  (``cuda,cpu``) takes over only because the list says so, with a warning in the log;
* after the session is made, :func:`active_provider` compares ``session.get_providers()``
  with the request: a requested provider that onnxruntime dropped (a driver or library it
  could not load) with no later provider of the list enabled is a :class:`UsageError`.

Nodes an accelerator cannot run still go to the CPU provider inside one session (onnxruntime's
graph partitioning); "the provider that runs" is the first requested one that is enabled.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Mapping, Sequence, Union

from dtd_runtime.errors import OutputError, UsageError

log = logging.getLogger(__name__)

#: short name -> onnxruntime execution provider
PROVIDER_NAMES = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
    "directml": "DmlExecutionProvider",
}
#: provider -> the onnxruntime package that has it (each replaces the plain ``onnxruntime``)
PROVIDER_PACKAGES = {
    "CUDAExecutionProvider": "onnxruntime-gpu",
    "TensorrtExecutionProvider": "onnxruntime-gpu (with TensorRT installed)",
    "OpenVINOExecutionProvider": "onnxruntime-openvino",
    "DmlExecutionProvider": "onnxruntime-directml",
    "CoreMLExecutionProvider": "onnxruntime (the default wheel on macOS)",
}
#: the default: what the runtime used before providers existed
DEFAULT_PROVIDERS = ("CPUExecutionProvider",)

ProviderSpec = Union[str, "tuple[str, Mapping[str, Any]]"]


def short_name(provider: str) -> str:
    """``"CUDAExecutionProvider"`` -> ``"cuda"``; a provider without a short name is returned as is."""
    return next((short for short, full in PROVIDER_NAMES.items() if full == provider), provider)


def provider_name(name: str) -> str:
    """The full onnxruntime name of a short (``cuda``, any case) or full (``CUDAExecutionProvider``) name."""
    if not isinstance(name, str) or not name.strip():
        raise UsageError(f"provider {name!r}: expected a name such as {', '.join(PROVIDER_NAMES)}")
    full = PROVIDER_NAMES.get(name.strip().lower(), name.strip())
    if not full.endswith("ExecutionProvider"):
        raise UsageError(f"provider {name!r}: unknown; short names are {', '.join(PROVIDER_NAMES)}, "
                         f"or give the full onnxruntime name (e.g. CUDAExecutionProvider)")
    return full


def _option_value(value: Any) -> str:
    return str(value) if not isinstance(value, bool) else ("True" if value else "False")


def _prepare_options(provider: str, options: Mapping[str, Any]) -> dict[str, str]:
    """Options as strings (onnxruntime's form); a TensorRT engine cache folder is created if missing."""
    if not isinstance(options, Mapping) or not all(isinstance(k, str) for k in options):
        raise UsageError(f"options of provider {provider}: expected a mapping of option names to values, "
                         f"got {type(options).__name__}")
    out = {key: _option_value(value) for key, value in options.items()}
    cache = out.get("trt_engine_cache_path")
    if provider == "TensorrtExecutionProvider" and cache:
        try:
            Path(cache).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"TensorRT engine cache folder {cache!r}: {exc.strerror or exc}") from None
        out.setdefault("trt_engine_cache_enable", "True")
    return out


def resolve_providers(providers: Sequence[ProviderSpec] | None,
                      available: Sequence[str]) -> list[tuple[str, dict[str, str]]]:
    """``providers`` as (full name, options) pairs, checked against the ``available`` ones.

    None: the CPU provider. UsageError for an empty list, a bad item, a repeated provider, or one
    not in ``available`` (the message lists those and names the package to install).
    """
    if providers is None:
        providers = DEFAULT_PROVIDERS
    if isinstance(providers, (str, bytes)) or not isinstance(providers, Sequence) or not providers:
        raise UsageError(f"providers={providers!r}: expected a non-empty list such as ['cuda', 'cpu']")
    out: list[tuple[str, dict[str, str]]] = []
    for item in providers:
        if isinstance(item, tuple) and len(item) == 2:
            name, options = provider_name(item[0]), item[1]
        else:
            name, options = provider_name(item), {}
        if name in (n for n, _ in out):
            raise UsageError(f"provider {name} is listed twice")
        if name not in available:
            hint = f"; install {PROVIDER_PACKAGES[name]}" if name in PROVIDER_PACKAGES else ""
            raise UsageError(f"provider {name} is not available in this onnxruntime{hint}; "
                             f"available: {', '.join(available)}")
        out.append((name, _prepare_options(name, options)))
    return out


def active_provider(requested: Sequence[str], enabled: Sequence[str]) -> str:
    """The provider that runs: the first of ``requested`` that onnxruntime ``enabled``.

    A requested provider missing from ``enabled`` is accepted only when a later one of the list
    is enabled (the explicit fallback, logged as a warning); otherwise UsageError naming it.
    """
    for i, name in enumerate(requested):
        if name not in enabled and not any(later in enabled for later in requested[i + 1:]):
            raise UsageError(f"onnxruntime did not enable {name} (enabled: {', '.join(enabled) or 'none'}): check "
                             f"the driver and libraries it needs, or ask for a fallback explicitly, e.g. "
                             f"--providers {short_name(name)},cpu")
    dropped = [name for name in requested if name not in enabled]
    runs = next(name for name in requested if name in enabled)
    if dropped:
        log.warning("onnxruntime did not enable %s; running on %s, next in the providers requested",
                    ", ".join(dropped), runs)
    return runs


def providers_from_cli(text: str | None, *, trt_fp16: bool = False,
                       trt_cache: str | os.PathLike | None = None) -> list[ProviderSpec] | None:
    """``--providers cuda,cpu`` (+ ``--trt-fp16``, ``--trt-cache DIR``) -> a ``providers`` list; None without."""
    if text is None:
        if trt_fp16 or trt_cache is not None:
            raise UsageError("--trt-fp16 / --trt-cache need --providers with tensorrt (e.g. --providers tensorrt,cuda)")
        return None
    names = [provider_name(n) for n in text.split(",") if n.strip()]
    if not names:
        raise UsageError(f"--providers {text!r}: no provider named")
    options: dict[str, Any] = {}
    if trt_fp16:
        options["trt_fp16_enable"] = True
    if trt_cache is not None:
        options["trt_engine_cache_path"] = os.fspath(trt_cache)
    if options and "TensorrtExecutionProvider" not in names:
        raise UsageError(f"--trt-fp16 / --trt-cache need tensorrt in --providers (got {text!r})")
    return [(n, options) if n == "TensorrtExecutionProvider" and options else n for n in names]
