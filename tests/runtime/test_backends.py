"""The backend registry, the shared NetworkBackend checks, and errors.first_line."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from dtd_testing.onnx_models import write_model
from dtd_runtime.backends import (BACKENDS, NETWORK_BACKENDS, available_backends, new_backend,
                                  resolve_precision)
from dtd_runtime.backends.base import NetworkBackend, Port
from dtd_runtime.backends.onnxruntime import OnnxBackend
from dtd_runtime.model.contract import PRECISIONS, REQUESTED_PRECISIONS
from dtd_runtime.errors import ModelError, UsageError, first_line


def test_registry_names_what_the_clis_accept():
    from dtd_runtime.cli import bench, infer

    assert tuple(BACKENDS) == ("onnx", "openvino", "sgm") and NETWORK_BACKENDS == ("onnx", "openvino")
    for parser in (infer.build_parser(), bench.build_parser()):
        actions = {a.dest: a for a in parser._actions}
        assert tuple(actions["backend"].choices) == tuple(BACKENDS)
        assert tuple(actions["precision"].choices) == tuple(REQUESTED_PRECISIONS) == (*PRECISIONS, "fast")


def test_available_backends_follow_the_installed_packages(monkeypatch):
    has_ov = importlib.util.find_spec("openvino") is not None
    assert available_backends() == ("onnx",) + (("openvino",) if has_ov else ()) + ("sgm",)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None if name == "openvino" else real(name))
    assert available_backends() == ("onnx", "sgm")


def test_new_backend_onnx(tmp_path):
    net = new_backend("onnx", write_model(tmp_path / "m.onnx", 48, 96, kind="absdiff", scale=30.0), threads=1)
    assert isinstance(net, OnnxBackend) and isinstance(net, NetworkBackend)
    assert (net.name, net.precision, net.input_size, net.threads) == ("onnx", "fp32", (96, 48), 1)
    left = np.random.default_rng(0).random((48, 96, 3), dtype=np.float32)
    disp, valid, feature_mask = net.run(left, np.roll(left, -3, axis=1))
    assert disp.shape == valid.shape == feature_mask.shape == (48, 96) and disp.dtype == np.float32


@pytest.mark.parametrize("name,kwargs,match", [
    ("sgm", {}, "runs no model"),
    ("tensorrt", {}, r"backend='tensorrt', expected one of 'onnx', 'openvino', 'sgm'"),
    ("onnx", {"precision": "bf16"}, r"precision='bf16' needs backend='openvino'"),
    ("onnx", {"precision": "turbo"}, r"precision='turbo', expected one of 'fp32', 'bf16', 'bf16-encoder', 'fast'"),
    ("sgm", {"precision": "fast"}, r"precision='fast' picks a configuration to run a model; backend 'sgm' runs none"),
    (None, {}, r"name=None \(any backend\) only goes with precision='fast'"),
    ("onnx", {"precision": "fast", "providers": ["cpu"]}, r"precision='fast' chooses among CPU configurations"),
    ("onnx", {"threads": 0}, "threads=0"),
])
def test_new_backend_refuses(tmp_path, name, kwargs, match):
    with pytest.raises(UsageError, match=match):
        new_backend(name, write_model(tmp_path / "m.onnx"), **kwargs)


@pytest.mark.parametrize("backend,precision,ok", [
    ("onnx", "fp32", True), ("sgm", "fp32", True), ("openvino", "bf16", True), ("openvino", "bf16-encoder", True),
    ("onnx", "bf16-encoder", False), ("sgm", "bf16", False), ("openvino", "int8", False), ("openvino", None, False),
    ("onnx", "fast", True), ("openvino", "fast", True), (None, "fast", True), ("sgm", "fast", False),
])
def test_resolve_precision(backend, precision, ok):
    if ok:
        assert resolve_precision(backend, precision) == precision
    else:
        with pytest.raises(UsageError, match="precision="):
            resolve_precision(backend, precision)


class _Fake(NetworkBackend):
    """A backend whose graph is whatever the test says: exercises the shared checks without a runtime."""

    name = "fake"

    def __init__(self, path, ports, outputs, fail=None):
        self._ports, self._outputs, self._fail = ports, outputs, fail
        super().__init__(path, threads=1)

    def _load(self):
        if self._fail is not None:
            raise self._fail

    def _graph_io(self):
        return self._ports, self._outputs

    def _run_graph(self, feeds):
        raise RuntimeError("device lost\nsecond line")


GOOD = [Port("left", True, "f32", [1, 3, 48, 96]), Port("right", True, "f32", [1, 3, None, "W"])]


@pytest.mark.parametrize("ports,outputs,fail,match", [
    (GOOD[:1], {"disparity", "mask"}, None, r"inputs \['left'\], expected \['left', 'right'\]"),
    (GOOD, {"disparity"}, None, r"outputs \['disparity'\] lack mask"),
    ([GOOD[0], Port("right", False, "f16", [1, 3, 48, 96])], {"disparity", "mask"}, None, "'right' is f16"),
    ([GOOD[0], Port("right", True, "f32", [1, 3, 64, 96])], {"disparity", "mask"}, None,
     r"expected float32 \[1, 3, 48, 96\]"),
    (GOOD, {"disparity", "mask"}, RuntimeError("bad graph\nmore"), r"m.onnx': cannot load it \(bad graph\)$"),
])
def test_shared_graph_checks(tmp_path, ports, outputs, fail, match):
    with pytest.raises(ModelError, match=match):
        _Fake(write_model(tmp_path / "m.onnx"), ports, outputs, fail)


def test_shared_run_graph_error_is_one_line(tmp_path):
    net = _Fake(write_model(tmp_path / "m.onnx"), GOOD, {"disparity", "mask", "extra"})
    assert net.input_size == (96, 48) and net.precision == "fp32" and net.provider == ""
    with pytest.raises(ModelError, match=r"inference failed \(device lost\)$"):
        net.run_graph({})


class _Silent(Exception):
    def __str__(self) -> str:
        return ""


@pytest.mark.parametrize("exc,limit,want", [
    (ValueError("one"), None, "one"),
    (ValueError("\n\n  first  \nsecond"), None, "first"),
    (_Silent(), None, "_Silent"),
    (RuntimeError("x" * 50), 10, "x" * 10),
])
def test_first_line(exc, limit, want):
    assert first_line(exc, limit) == want
