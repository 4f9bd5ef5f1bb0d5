"""Constant-index lookups as row copies: the rewritten graph gives GridSample's and Gather's values."""

from __future__ import annotations

import ast
import importlib.util

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from dtd_testing.onnx_tiny import export_tiny_model
from export.optimize import fuse_contrib_ops
from export.optimize_lookup import _pixel_indices, gather_to_slices, grid_sample_to_gather


def _run(model: onnx.ModelProto, feeds: dict) -> np.ndarray:
    onnx.checker.check_model(model)
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, feeds)[0]


def _grid_sample_model(shape, grid: np.ndarray, align_corners: int) -> onnx.ModelProto:
    n, c, _, _ = shape
    out = [n, c, grid.shape[1], grid.shape[2]]
    node = helper.make_node("GridSample", ["x", "grid"], ["y"], mode="linear", padding_mode="zeros",
                            align_corners=align_corners)
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(shape))],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, out)],
                              initializer=[numpy_helper.from_array(grid.astype(np.float32), "grid")])
    return onnx.shape_inference.infer_shapes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)]))


def _window_grid(n: int, h: int, w: int, radius: int, align_corners: int) -> np.ndarray:
    """export.matching.local_match's grid: each position's own row, x offsets -R..R, some outside."""
    ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    x = xs.reshape(-1, 1) + np.arange(-radius, radius + 1)  # [HW, 2R+1]
    y = np.broadcast_to(ys.reshape(-1, 1), x.shape)
    size = np.array([w, h], np.float64)
    pix = np.stack((x, y), -1).astype(np.float64)  # [HW, 2R+1, 2]
    g = pix / (size - 1) * 2 - 1 if align_corners else (2 * pix + 1) / size - 1
    return np.broadcast_to(g, (n, *g.shape)).astype(np.float32)  # [N, HW, 2R+1, 2]


def test_pixel_indices_name_the_pixel_or_the_zero_row():
    """align_corners: -1 and 1 are the first and last pixel centres; off the image -> index H*W."""
    h, w = 3, 5
    grid = np.array([[[[-1, -1], [1, 1], [0, 0], [-1.5, 0], [1, -2]]]], np.float32)  # (x, y)
    np.testing.assert_array_equal(_pixel_indices(grid, h, w, True), [[0, 2 * w + 4, 1 * w + 2, h * w, h * w]])
    # without align_corners, pixel x sits at (2x + 1) / W - 1
    grid = np.array([[[[(2 * 3 + 1) / w - 1, (2 * 2 + 1) / h - 1]]]], np.float32)
    np.testing.assert_array_equal(_pixel_indices(grid, h, w, False), [[2 * w + 3]])


@pytest.mark.parametrize("align_corners", [0, 1])
@pytest.mark.parametrize("n", [1, 2])
def test_whole_pixel_grid_sample_becomes_a_gather(align_corners, n):
    shape = (n, 4, 3, 7)
    grid = _window_grid(n, 3, 7, radius=2, align_corners=align_corners)
    model = _grid_sample_model(shape, grid, align_corners)
    x = np.random.default_rng(0).standard_normal(shape, dtype=np.float32)
    want = _run(model, {"x": x})
    rewritten, count = grid_sample_to_gather(onnx.ModelProto.FromString(model.SerializeToString()))
    assert count == 1
    ops = [node.op_type for node in rewritten.graph.node]
    assert "GridSample" not in ops and ops.count("Gather") == 1
    got = _run(rewritten, {"x": x})
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    assert (got[..., 0] == 0).any()  # the window's left end is off the image for x < 2: the zero row


def test_fractional_or_per_batch_grids_are_left_alone():
    shape = (2, 4, 3, 7)
    grid = _window_grid(2, 3, 7, radius=1, align_corners=1)
    half = grid.copy()
    half[..., 0] += 1 / 6 / 2  # half a pixel at W = 7 with align_corners
    per_batch = grid.copy()
    per_batch[1] = per_batch[1, ::-1]
    for g in (half, per_batch):
        model, count = grid_sample_to_gather(_grid_sample_model(shape, g, 1))
        assert count == 0 and [n.op_type for n in model.graph.node] == ["GridSample"]


def _gather_model(shape, indices: np.ndarray, axis: int) -> onnx.ModelProto:
    out = list(shape[:axis % len(shape)]) + list(indices.shape) + list(shape[axis % len(shape) + 1:])
    node = helper.make_node("Gather", ["x", "idx"], ["y"], axis=axis)
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(shape))],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, out)],
                              initializer=[numpy_helper.from_array(indices.astype(np.int64), "idx")])
    return onnx.shape_inference.infer_shapes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]))


@pytest.mark.parametrize("axis", [2, -1])
def test_last_axis_gather_of_consecutive_rows_becomes_slices(axis):
    """The exporter's F.unfold rows (start k, k+1, ...); a negative index counts from the end."""
    indices = np.array([[0, 1, 2, 3], [1, 2, 3, 4], [-4, -3, -2, -1]])
    model = _gather_model((2, 3, 10), indices, axis)
    x = np.random.default_rng(1).standard_normal((2, 3, 10), dtype=np.float32)
    rewritten, count = gather_to_slices(onnx.ModelProto.FromString(model.SerializeToString()))
    assert count == 1
    ops = [n.op_type for n in rewritten.graph.node]
    assert "Gather" not in ops and ops.count("Slice") == 3
    got = _run(rewritten, {"x": x})
    np.testing.assert_array_equal(got, _run(model, {"x": x}))  # copies: bit-identical
    np.testing.assert_array_equal(got, x[..., indices % 10])


@pytest.mark.parametrize("indices,axis", [(np.array([[0, 2, 4], [1, 3, 5]]), 2),  # not consecutive
                                          (np.array([[0, 1], [1, 2]]), 1),  # not the last axis
                                          (np.array([[8, 9, 10]]), 2)])  # past the end
def test_other_gathers_are_left_alone(indices, axis):
    model, count = gather_to_slices(_gather_model((2, 3, 10), indices, axis))
    assert count == 0 and [n.op_type for n in model.graph.node] == ["Gather"]


@pytest.fixture(scope="module")
def tiny_path(tmp_path_factory):
    return export_tiny_model(tmp_path_factory.mktemp("lookup"), fuse_attention=False)


def test_tiny_export_lookups_match_the_plain_graph(tiny_path):
    """In the exported network: the 1/4 local-matching window (one GridSample; the refinement's warp,
    which follows the disparity, stays) and the convex upsampling's unfolds (three Gathers)."""
    plain = onnx.load(tiny_path)
    fused, counts = fuse_contrib_ops(onnx.load(tiny_path))
    assert counts["grid_sample"] == 1 and counts["gather"] == 3
    assert [n.op_type for n in fused.graph.node].count("GridSample") == 1
    rng = np.random.default_rng(3)
    feeds = {k: rng.random((1, 3, 64, 96), dtype=np.float32) for k in ("left", "right")}
    sess = [ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]) for m in (plain, fused)]
    (d0, m0), (d1, m1) = (s.run(["disparity", "mask"], feeds) for s in sess)
    assert np.abs(d0 - d1).max() <= 1e-3 and (m0 != m1).mean() <= 1e-3
    scoped = [n for n in fused.graph.node if n.name.endswith(("_lookup", "_lookup_gather", "_slices"))]
    assert len(scoped) == 1 + 1 + 3
    assert all(ast.literal_eval(next(p.value for p in n.metadata_props if p.key == "pkg.torch.onnx.name_scopes"))
               for n in scoped)


@pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="extra [openvino] not installed")
def test_openvino_reads_the_rewritten_file(tiny_path, tmp_path):
    import openvino as ov

    fused, _ = fuse_contrib_ops(onnx.load(tiny_path))
    path = tmp_path / "fused.onnx"
    onnx.save(fused, path)
    rng = np.random.default_rng(4)
    feeds = {k: rng.random((1, 3, 64, 96), dtype=np.float32) for k in ("left", "right")}
    want = ort.InferenceSession(onnx.load(tiny_path).SerializeToString(),
                                providers=["CPUExecutionProvider"]).run(["disparity"], feeds)[0]
    compiled = ov.Core().compile_model(str(path), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    got = compiled(feeds)[compiled.output("disparity")]
    assert np.abs(got - want).max() <= 1e-3
