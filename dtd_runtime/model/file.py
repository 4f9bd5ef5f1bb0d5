"""The model file, read without onnxruntime or onnx: discovery, checks, metadata.

:func:`read_model_file` refuses, with :class:`ModelError`, a missing or empty file, a file
that is not ONNX or is truncated, and external-data tensors whose ``location`` is absolute or
escapes the model's folder. That check walks the protobuf wire format of the model's graph
(initializers, sparse initializers and subgraphs of node attributes); onnxruntime >= 1.19 also
refuses such paths itself, older versions did not, and OpenVINO reads them unchecked.
"""

from __future__ import annotations

import numbers
import os
from pathlib import Path, PurePosixPath, PureWindowsPath

from dtd_runtime.errors import ModelError, UsageError
from dtd_runtime.io.files import checked_path

# ---- minimal protobuf walker (ModelProto -> graph -> tensors' external_data) --
_MODEL_GRAPH, _MODEL_METADATA_PROPS = 7, 14
_GRAPH_NODE, _GRAPH_INITIALIZER, _GRAPH_SPARSE_INITIALIZER = 1, 5, 15
_NODE_OUTPUT, _NODE_ATTRIBUTE = 2, 5
_ATTR_T, _ATTR_G, _ATTR_TENSORS, _ATTR_GRAPHS = 5, 6, 10, 11
_SPARSE_VALUES, _SPARSE_INDICES = 1, 2
_TENSOR_EXTERNAL_DATA = 13
_ENTRY_KEY, _ENTRY_VALUE = 1, 2


def _varint(buf: memoryview, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise ValueError("truncated varint")
        b = buf[i]
        value |= (b & 0x7F) << shift
        i += 1
        shift += 7
        if not b & 0x80:
            return value, i


def _fields(buf: memoryview):
    """Yield (field number, bytes) of the length-delimited fields of a message; skip the others."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            _, i = _varint(buf, i)
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        elif wire == 2:
            n, i = _varint(buf, i)
            if i + n > len(buf):
                raise ValueError("truncated field")
            yield field, buf[i:i + n]
            i += n
        else:
            raise ValueError(f"unsupported wire type {wire}")
        if i > len(buf):
            raise ValueError("truncated message")


def _tensor_locations(tensor: memoryview) -> list[str]:
    out = []
    for f, entry in _fields(tensor):
        if f == _TENSOR_EXTERNAL_DATA:
            kv = {k: bytes(v).decode("utf-8", "replace") for k, v in _fields(entry)}
            if kv.get(_ENTRY_KEY) == "location" and _ENTRY_VALUE in kv:
                out.append(kv[_ENTRY_VALUE])
    return out


def _graph_locations(graph: memoryview, depth: int = 0) -> list[str]:
    if depth > 32:
        raise ValueError("subgraphs nested too deeply")
    out: list[str] = []
    for f, sub in _fields(graph):
        if f == _GRAPH_INITIALIZER:
            out += _tensor_locations(sub)
        elif f == _GRAPH_SPARSE_INITIALIZER:
            out += [loc for g, t in _fields(sub) if g in (_SPARSE_VALUES, _SPARSE_INDICES) for loc in _tensor_locations(t)]
        elif f == _GRAPH_NODE:
            for g, attr in _fields(sub):
                if g != _NODE_ATTRIBUTE:
                    continue
                for h, val in _fields(attr):
                    if h in (_ATTR_T, _ATTR_TENSORS):
                        out += _tensor_locations(val)
                    elif h in (_ATTR_G, _ATTR_GRAPHS):
                        out += _graph_locations(val, depth + 1)
    return out


def external_data_locations(model_bytes: bytes) -> list[str]:
    """``location`` of every external-data tensor of a serialized ModelProto; ValueError if malformed."""
    buf = memoryview(model_bytes)
    out: list[str] = []
    for f, graph in _fields(buf):
        if f == _MODEL_GRAPH:
            out += _graph_locations(graph)
    return out


def model_metadata(model_bytes: bytes) -> dict[str, str]:
    """``metadata_props`` of a serialized ModelProto as a dict (read without the onnx package); ValueError if malformed."""
    out: dict[str, str] = {}
    for f, entry in _fields(memoryview(model_bytes)):
        if f == _MODEL_METADATA_PROPS:
            kv = {k: bytes(v).decode("utf-8", "replace") for k, v in _fields(entry)}
            out[kv.get(_ENTRY_KEY, "")] = kv.get(_ENTRY_VALUE, "")
    return out


def node_output_names(model_bytes: bytes) -> set[str]:
    """Names of the tensors the main graph's nodes produce (subgraphs not searched); ValueError if malformed."""
    out: set[str] = set()
    for f, graph in _fields(memoryview(model_bytes)):
        if f == _MODEL_GRAPH:
            for g, node in _fields(graph):
                if g == _GRAPH_NODE:
                    out.update(bytes(v).decode("utf-8", "replace") for h, v in _fields(node) if h == _NODE_OUTPUT)
    return out


def model_has_tensors(path: str | os.PathLike, names: tuple[str, ...] | list[str]) -> bool:
    """Whether the model file at ``path`` has nodes producing every tensor of ``names`` (e.g.
    :data:`dtd_runtime.model.contract.ENCODER_OUTPUTS`, which OpenVINO's ``bf16-encoder`` cuts at); False
    when the file cannot be read or parsed."""
    try:
        return set(names) <= node_output_names(Path(path).read_bytes())
    except (OSError, ValueError):
        return False


def _check_external_data(path: Path, data: bytes) -> None:
    try:
        locations = external_data_locations(data)
    except ValueError as exc:
        raise ModelError(f"{path}: not a valid ONNX file ({exc})") from None
    folder = path.resolve().parent
    for loc in locations:
        if PurePosixPath(loc).is_absolute() or PureWindowsPath(loc).is_absolute() or PureWindowsPath(loc).drive:
            raise ModelError(f"{path}: external data location {loc!r} is absolute; it must lie inside the model folder")
        target = (folder / loc).resolve()
        if target != folder and folder not in target.parents:
            raise ModelError(f"{path}: external data location {loc!r} points outside the model folder {str(folder)!r}")


def user_cache_model_path() -> Path:
    """``$XDG_CACHE_HOME/dtd-runtime/model.onnx``, with XDG_CACHE_HOME defaulting to ``~/.cache``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dtd-runtime" / "model.onnx"


def find_model(explicit: str | os.PathLike | None = None) -> Path | None:
    """The model to use: ``explicit``, else ``$DTD_MODEL``, else the user cache file if it exists, else None.

    An explicit path or ``$DTD_MODEL`` is returned even when missing, so that
    loading it fails loudly instead of silently falling back.
    """
    if explicit:
        return Path(explicit)
    env = os.environ.get("DTD_MODEL")
    if env:
        return Path(env)
    cached = user_cache_model_path()
    return cached if cached.is_file() else None


def read_model_file(path: str | os.PathLike, threads: int) -> tuple[Path, dict[str, str]]:
    """Checked path and ``metadata_props`` of a model file: exists, non-empty, external data inside its folder.

    ``threads`` is checked too (an integer >= 1). Raises ModelError / UsageError.
    """
    p = checked_path(path, "model", ModelError)
    if not p.is_file():
        raise ModelError(f"model {str(path)!r}: no such file" if not p.exists() else f"model {str(path)!r}: not a file")
    if not isinstance(threads, numbers.Integral) or isinstance(threads, bool) or threads < 1:
        raise UsageError(f"threads={threads!r} must be an integer >= 1")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ModelError(f"cannot read model {str(path)!r}: {exc.strerror or exc}") from None
    if not data:
        raise ModelError(f"model {str(path)!r}: file is empty")
    _check_external_data(p, data)
    try:
        return p, model_metadata(data)
    except ValueError as exc:  # a malformed metadata entry
        raise ModelError(f"{p}: not a valid ONNX file ({exc})") from None
