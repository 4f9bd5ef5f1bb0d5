"""``cache_dir=``: the compiled-model cache of both network backends (dtd_runtime.model.cache).

Results with the cache equal those without it, on a miss and on a hit; an unusable entry is
rebuilt, never fatal; an edited model file never meets its old entry; a bad ``cache_dir`` is a
UsageError, an unwritable one means no cache.
"""

from __future__ import annotations

import numpy as np
import pytest

from dtd_testing.onnx_models import contract_metadata, write_model
from dtd_runtime.model import cache as model_cache
from dtd_runtime.backends.onnxruntime import OnnxBackend
from dtd_runtime.errors import UsageError

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

H, W = 48, 96


def conv_model(path, seed: int = 0):
    """A contract model with Conv+Relu+Conv: onnxruntime rewrites it (Conv/activation fusion, NCHWc layout at
    level ALL), so its cached optimised graph differs from the file. disparity = |conv(conv(cat(l, r)))| + 1."""
    rng = np.random.default_rng(seed)
    w1 = numpy_helper.from_array(rng.standard_normal((8, 6, 3, 3)).astype(np.float32) * 0.3, "w1")
    b1 = numpy_helper.from_array(rng.standard_normal(8).astype(np.float32) * 0.1, "b1")
    w2 = numpy_helper.from_array(rng.standard_normal((1, 8, 1, 1)).astype(np.float32), "w2")
    one = numpy_helper.from_array(np.ones((1,), np.float32), "one")
    nodes = [helper.make_node("Concat", ["left", "right"], ["x"], axis=1),  # [1, 6, H, W]
             helper.make_node("Conv", ["x", "w1", "b1"], ["c1"], pads=[1, 1, 1, 1]),  # [1, 8, H, W]
             helper.make_node("Relu", ["c1"], ["r1"]),
             helper.make_node("Conv", ["r1", "w2"], ["c2"]),  # [1, 1, H, W]
             helper.make_node("Abs", ["c2"], ["a"]),
             helper.make_node("Add", ["a", "one"], ["disparity"]),
             helper.make_node("Sigmoid", ["c2"], ["mask"])]
    io = lambda name, c: helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, c, H, W])  # noqa: E731
    graph = helper.make_graph(nodes, "conv", [io("left", 3), io("right", 3)], [io("disparity", 1), io("mask", 1)],
                              [w1, b1, w2, one])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in contract_metadata(H, W).items():
        model.metadata_props.add(key=k, value=v)
    onnx.save(model, str(path))
    return path


def _backend(name: str):
    if name == "onnx":
        return OnnxBackend
    pytest.importorskip("openvino")
    from dtd_runtime.backends.openvino import OpenVinoBackend

    return OpenVinoBackend


def _feeds(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {k: rng.random((1, 3, H, W), dtype=np.float32) for k in ("left", "right")}


def _write(kind: str, path, seed: int = 0):
    if kind == "conv":
        return conv_model(path, seed)
    return write_model(path, H, W, kind="absdiff", scale=10.0 + seed)


BACKENDS = ["onnx", "openvino"]
KINDS = ["conv", "absdiff"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_cached_results_equal_uncached(tmp_path, backend, kind):
    cls = _backend(backend)
    path = _write(kind, tmp_path / "m.onnx")
    feeds = _feeds()
    plain = cls(path, threads=1)
    assert plain.cache_entry == "" and not plain.cache_hit
    want = plain.run_graph(feeds)
    miss = cls(path, threads=1, cache_dir=tmp_path / "cache")
    hit = cls(path, threads=1, cache_dir=tmp_path / "cache")
    assert (miss.cache_hit, hit.cache_hit) == (False, True)
    assert miss.cache_entry == hit.cache_entry and str(tmp_path / "cache") in hit.cache_entry
    for net in (miss, hit):
        for got, ref in zip(net.run_graph(feeds), want, strict=True):
            np.testing.assert_array_equal(got, ref)
    other = _feeds(1)  # a second input through the cached graph too
    np.testing.assert_array_equal(hit.run_graph(other)[0], plain.run_graph(other)[0])


def _entries(backend: str, root):
    pattern = "ort-*.onnx" if backend == "onnx" else "**/*.blob"
    return sorted(root.glob(pattern))


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_unusable_entry_is_rebuilt(tmp_path, backend, damage, caplog):
    cls = _backend(backend)
    path = conv_model(tmp_path / "m.onnx")
    want = cls(path, threads=1).run_graph(_feeds())[0]
    cls(path, threads=1, cache_dir=tmp_path / "c")
    entries = _entries(backend, tmp_path / "c")
    assert entries, "the first load wrote no cache entry"
    for entry in entries:
        data = entry.read_bytes()
        entry.write_bytes({"garbage": b"\x08garbage" * 100, "truncated": data[: len(data) // 2], "empty": b""}[damage])
    net = cls(path, threads=1, cache_dir=tmp_path / "c")
    assert not net.cache_hit
    np.testing.assert_array_equal(net.run_graph(_feeds())[0], want)
    if backend == "onnx":
        assert "unusable" in caplog.text
    again = cls(path, threads=1, cache_dir=tmp_path / "c")  # rebuilt: the next start hits it
    assert again.cache_hit
    np.testing.assert_array_equal(again.run_graph(_feeds())[0], want)


@pytest.mark.parametrize("backend", BACKENDS)
def test_edited_model_never_meets_its_old_entry(tmp_path, backend):
    cls = _backend(backend)
    path = tmp_path / "m.onnx"
    conv_model(path, seed=0)
    first = cls(path, threads=1, cache_dir=tmp_path / "c").run_graph(_feeds())[0]
    conv_model(path, seed=1)  # same path and size, other weights
    fresh = cls(path, threads=1).run_graph(_feeds())[0]
    assert not np.array_equal(first, fresh)
    net = cls(path, threads=1, cache_dir=tmp_path / "c")
    assert not net.cache_hit
    np.testing.assert_array_equal(net.run_graph(_feeds())[0], fresh)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_cache_dir(tmp_path, backend, monkeypatch):
    cls = _backend(backend)
    path = conv_model(tmp_path / "m.onnx")
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="is not a folder"):
        cls(path, threads=1, cache_dir=tmp_path / "file")
    with pytest.raises(UsageError, match="cache_dir"):
        cls(path, threads=1, cache_dir=3)
    monkeypatch.setattr(model_cache.os, "access", lambda *a: False)  # an unwritable folder: no cache, no failure
    net = cls(path, threads=1, cache_dir=tmp_path / "ro")
    assert net.cache_entry == "" and not net.cache_hit
    assert np.isfinite(net.run_graph(_feeds())[0]).all()


def test_key_names_runtime_cpu_and_content():
    assert model_cache.cache_key("a", 1) == model_cache.cache_key("a", 1)
    assert len({model_cache.cache_key(*p) for p in [("a", 1), ("a", 2), ("b", 1)]}) == 3
    assert model_cache.cpu_signature().count("|") >= 2
