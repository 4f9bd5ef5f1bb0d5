"""Run an exported DTD ONNX model with onnxruntime (the graph contract is in :mod:`dtd_runtime.contract`).

Loading refuses, with :class:`ModelError`: a missing or empty file, a file
that is not ONNX or is truncated (onnxruntime's parse error), a model without
the DTD metadata contract (or from an incompatible package version), inputs
other than ``left``/``right`` of shape (1, 3, H, W) or outputs lacking
``disparity``/``mask``, and external-data tensors whose ``location`` is
absolute or escapes the model's folder. The last check is done here, without
the ``onnx`` package, by walking the protobuf wire format of the model's
graph (initializers, sparse initializers and subgraphs of node attributes);
onnxruntime >= 1.19 also refuses such paths itself, older versions did not.

One ``InferenceSession`` per instance, ``intra_op_num_threads`` set
explicitly, ``inter_op_num_threads = 1``; ``run`` is thread-safe.
"""

from __future__ import annotations

import numbers
import os
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np
import onnxruntime as ort

from dtd_runtime.contract import INPUT_NAMES, OUTPUT_NAMES, ModelContract, parse_contract
from dtd_runtime.errors import ModelError, UsageError
from dtd_runtime.io import checked_path

# ---- minimal protobuf walker (ModelProto -> graph -> tensors' external_data) --
_MODEL_GRAPH, _MODEL_METADATA_PROPS = 7, 14
_GRAPH_NODE, _GRAPH_INITIALIZER, _GRAPH_SPARSE_INITIALIZER = 1, 5, 15
_NODE_ATTRIBUTE = 5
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


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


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


def read_model_file(path: str | os.PathLike, threads: int) -> tuple[Path, bytes]:
    """Checked path and bytes of a model file: exists, non-empty, external data inside its folder.

    Shared by the onnxruntime and OpenVINO backends; raises ModelError / UsageError.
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
    return p, data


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


class OnnxBackend:
    """An exported DTD model; see the module docstring for what loading checks."""

    def __init__(self, path: str | os.PathLike, *, threads: int = 2) -> None:
        p, data = read_model_file(path, threads)
        self.path = p
        del data
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(p), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own pybind exception types
            raise ModelError(f"model {str(path)!r}: not a loadable ONNX model ({_first_line(exc)})") from None
        self.contract: ModelContract = parse_contract(self.session.get_modelmeta().custom_metadata_map, source=str(path))
        self._check_graph()

    def _check_graph(self) -> None:
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name for o in self.session.get_outputs()}
        if set(inputs) != set(INPUT_NAMES):
            raise ModelError(f"{self.path}: inputs {sorted(inputs)}, expected {list(INPUT_NAMES)}")
        missing = [n for n in OUTPUT_NAMES if n not in outputs]
        if missing:
            raise ModelError(f"{self.path}: outputs {sorted(outputs)} lack {', '.join(missing)}")
        want = (1, 3, self.contract.input_height, self.contract.input_width)
        for name, info in inputs.items():
            shape = list(info.shape)
            if info.type != "tensor(float)" or len(shape) != 4 or any(
                    isinstance(s, int) and s != w for s, w in zip(shape, want)):
                raise ModelError(f"{self.path}: input {name!r} is {info.type} of shape {shape}, expected float32 {list(want)}")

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
            return self.session.run(list(OUTPUT_NAMES), feeds)
        except Exception as exc:  # onnxruntime's own exception types
            raise ModelError(f"{self.path}: inference failed ({_first_line(exc)})") from None
