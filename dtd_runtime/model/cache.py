"""The compiled-model cache folder that ``cache_dir=`` names (both network backends).

A vehicle restarts its stack; the cache saves the runtime's graph preparation on every start
after the first. What is cached, per backend:

* ``onnx`` (onnxruntime): the graph after onnxruntime's optimisations (the session's
  ``optimized_model_filepath``), written once as ``ort-<key>.onnx`` and later loaded with graph
  optimisations off, so they are not applied twice. ``<key>`` hashes the model file's SHA-256,
  the onnxruntime version, the optimisation level, the providers and this CPU (model name and
  instruction-set flags: onnxruntime's layout optimisations are specific to the CPU they ran on),
  so a changed model, runtime or machine never reads another's entry.
* ``openvino``: OpenVINO's own ``CACHE_DIR`` (compiled blobs in ``<cache_dir>/openvino``).

An entry that cannot be loaded (truncated, corrupt, from a crashed write) is deleted and
rebuilt from the model file, with one warning in the log; an unwritable folder means no cache
(one warning), never a failed load. Entries are written to a temporary name and renamed, so a
concurrent or interrupted writer never leaves a half-written entry under the final name.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
from pathlib import Path
from typing import Any

from dtd_runtime.errors import UsageError
from dtd_runtime.io.files import checked_path

log = logging.getLogger(__name__)


def cache_folder(cache_dir: str | os.PathLike | None, sub: str = "") -> Path | None:
    """The folder ``cache_dir`` / ``sub``, created if missing; None for no cache.

    UsageError if ``cache_dir`` is not a path or names an existing non-folder; None (and a
    warning) if the folder cannot be created.
    """
    if cache_dir is None:
        return None
    root = checked_path(cache_dir, "cache_dir", UsageError)
    if root.exists() and not root.is_dir():
        raise UsageError(f"cache_dir {str(cache_dir)!r} is not a folder")
    folder = root / sub if sub else root
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        log.warning("cache_dir %s cannot be created (%s); running without the model cache",
                    folder, exc.strerror or exc)
        return None
    if not os.access(folder, os.W_OK | os.X_OK):
        log.warning("cache_dir %s is not writable; running without the model cache", folder)
        return None
    return folder


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of the file at ``path``."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def cpu_signature() -> str:
    """This CPU as the cache key sees it: architecture, model name and instruction-set flags."""
    model = flags = ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if not model and line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                elif not flags and line.startswith(("flags", "Features")):
                    flags = " ".join(sorted(line.split(":", 1)[1].split()))
                if model and flags:
                    break
    except OSError:
        pass
    return f"{platform.machine()}|{model or platform.processor()}|{flags}"


def cache_key(*parts: Any) -> str:
    """Short hex digest of ``parts`` (JSON-serialisable): the name of one cache entry."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:32]


def discard(entry: Path, why: str) -> None:
    """Delete a cache entry that cannot be used (logged once); a missing entry is fine."""
    log.warning("model cache entry %s is unusable (%s); rebuilding it from the model file", entry, why)
    try:
        entry.unlink(missing_ok=True)
    except OSError as exc:
        log.warning("cannot delete %s (%s)", entry, exc.strerror or exc)
