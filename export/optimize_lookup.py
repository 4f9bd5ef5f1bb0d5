"""Exact rewrites of constant-index lookups, so that onnxruntime copies rows instead of single floats.

Our addition, not the authors' method: the network computes the same values; only the ops that
move them change.

``grid_sample_to_gather`` replaces a ``GridSample`` whose grid is a constant that lands on whole
pixels (UniMatch's 1/4 local matching window: each position's own row, offsets -R..R, as DTD's
``export.matching.local_match`` builds it) by a row lookup in channels-last layout:

    X [N, C, H, W] -> Transpose [N, H, W, C] -> Reshape [N, H*W, C] -> Concat(zeros [N, 1, C])
    -> Gather(axis 1, indices [Ho, Wo]) [N, Ho, Wo, C] -> Transpose [N, C, Ho, Wo]

Index ``H*W`` is the zero row, for points outside the image (``padding_mode="zeros"``). On a whole
pixel, bilinear sampling is that pixel's value times 1 plus its neighbours' times 0; the grid's
normalised coordinates, mapped back, land within float rounding of a whole pixel (at most
``INTEGER_TOL``), so GridSample's outputs differ from the lookup's at the 1e-6 level. onnxruntime's
GridSample computes four weights per output float; inductor fuses the same op into a generated
kernel (benchmarks/profiling/fusion.py). The Transposes cancel against the ones the exporter put
around the op (onnxruntime's transpose optimiser merges them).

``gather_to_slices`` replaces a ``Gather`` on the last axis whose constant indices are rows of
consecutive positions (the exporter's form of ``F.unfold``: a 3x3 window as ``[3, W]`` indices)
by one ``Slice`` per row, each unsqueezed and concatenated: contiguous copies instead of one
index per float.

Both need static shapes (the graph's value_info; shape inference runs when it has none) and
leave everything else alone. The new nodes keep the torch name scope of the node they replace.
"""

from __future__ import annotations

import logging

import numpy as np
import onnx
from onnx import helper, numpy_helper

from export._onnx_graph import Graph, keep_scope, set_nodes, static_shape

log = logging.getLogger(__name__)

#: how far from a whole pixel a GridSample point may land (in pixels) and still be a lookup
INTEGER_TOL = 1e-3


def _value_info(model: onnx.ModelProto) -> tuple[onnx.ModelProto, dict]:
    if not model.graph.value_info:
        model = onnx.shape_inference.infer_shapes(model)
    return model, {v.name: v for v in (*model.graph.value_info, *model.graph.input, *model.graph.output)}


def _pixel_indices(grid: np.ndarray, h: int, w: int, align_corners: bool) -> np.ndarray | None:
    """Constant grid [N, Ho, Wo, 2] (x, y in [-1, 1]) -> flat indices [Ho, Wo] into H*W + 1 rows
    (H*W: the zero row), or None when a point is off a whole pixel or the grid differs per batch."""
    if grid.ndim != 4 or grid.shape[-1] != 2 or any((grid[i] != grid[0]).any() for i in range(1, grid.shape[0])):
        return None
    g = grid[0].astype(np.float64)  # [Ho, Wo, 2]
    size = np.array([w, h], np.float64)
    pix = (g + 1) / 2 * (size - 1) if align_corners else ((g + 1) * size - 1) / 2  # [Ho, Wo, 2] (x, y)
    whole = np.rint(pix)
    if not np.isfinite(pix).all() or np.abs(pix - whole).max() > INTEGER_TOL:
        return None
    x, y = whole[..., 0].astype(np.int64), whole[..., 1].astype(np.int64)
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    return np.where(inside, y * w + x, h * w)  # [Ho, Wo]


def _match_grid_sample(g: Graph, vi: dict, node: onnx.NodeProto):
    """(indices [Ho, Wo], N, C, H, W) for a GridSample that is a whole-pixel lookup, else None."""
    mode = g.attr(node, "mode", b"bilinear")
    mode = mode.decode() if isinstance(mode, bytes) else mode
    padding = g.attr(node, "padding_mode", b"zeros")
    padding = padding.decode() if isinstance(padding, bytes) else padding
    if mode not in ("bilinear", "linear") or padding != "zeros" or node.input[1] not in g.consts:
        return None
    shape = static_shape(vi, node.input[0])
    grid = g.consts[node.input[1]]
    if shape is None or len(shape) != 4 or grid.shape[0] != shape[0]:
        return None
    n, c, h, w = shape
    idx = _pixel_indices(grid, h, w, bool(g.attr(node, "align_corners", 0)))
    return None if idx is None else (idx, n, c, h, w)


def _replace(model: onnx.ModelProto, found: dict, build) -> None:
    """Put ``build(node, match)``'s nodes (given the node's name scope) where each found node was."""
    new_nodes = []
    for node in model.graph.node:
        if id(node) in found:
            new_nodes.extend(keep_scope(node, *build(*found[id(node)])))
        else:
            new_nodes.append(node)
    set_nodes(model, new_nodes)


def _lookup_nodes(model: onnx.ModelProto, node: onnx.NodeProto, match) -> list[onnx.NodeProto]:
    idx, n, c, h, w = match
    base = node.output[0] + "_lookup"
    consts = {f"{base}_rows_shape": np.array([n, h * w, c], np.int64),
              f"{base}_zero_row": np.zeros((n, 1, c), np.float32),
              f"{base}_indices": idx}  # [Ho, Wo]
    model.graph.initializer.extend(numpy_helper.from_array(v, k) for k, v in consts.items())
    return [helper.make_node("Transpose", [node.input[0]], [f"{base}_nhwc"], name=f"{base}_nhwc", perm=[0, 2, 3, 1]),
            helper.make_node("Reshape", [f"{base}_nhwc", f"{base}_rows_shape"], [f"{base}_rows"], name=f"{base}_rows"),
            helper.make_node("Concat", [f"{base}_rows", f"{base}_zero_row"], [f"{base}_table"],  # [N, H*W + 1, C]
                             name=f"{base}_table", axis=1),
            helper.make_node("Gather", [f"{base}_table", f"{base}_indices"], [f"{base}_gathered"],  # [N, Ho, Wo, C]
                             name=f"{base}_gather", axis=1),
            helper.make_node("Transpose", [f"{base}_gathered"], [node.output[0]], name=base, perm=[0, 3, 1, 2])]


def grid_sample_to_gather(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """Rewrite every GridSample on a constant whole-pixel grid into a row Gather; returns (model, count)."""
    model, vi = _value_info(model)
    g = Graph(model.graph)
    found = {id(n): (n, m) for n in model.graph.node if n.op_type == "GridSample" and (m := _match_grid_sample(g, vi, n))}
    if found:
        _replace(model, found, lambda node, match: _lookup_nodes(model, node, match))
        log.info("rewrote %d whole-pixel GridSamples into row Gathers", len(found))
    return model, len(found)


def _slice_rows(indices: np.ndarray, size: int) -> list[int] | None:
    """Start of each row of rank-2 ``indices`` when every row is consecutive positions inside ``size``."""
    if indices.ndim != 2 or indices.shape[1] == 0:
        return None
    idx = np.where(indices < 0, indices + size, indices).astype(np.int64)  # [K, L]
    starts = idx[:, 0]
    if (idx != starts[:, None] + np.arange(idx.shape[1])).any() or starts.min() < 0 or (starts + idx.shape[1]).max() > size:
        return None
    return [int(s) for s in starts]


def gather_to_slices(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """Rewrite every last-axis Gather of consecutive-position rows into Slices + Concat; returns (model, count)."""
    model, vi = _value_info(model)
    g = Graph(model.graph)
    found = {}
    for node in model.graph.node:
        if node.op_type != "Gather" or node.input[1] not in g.consts:
            continue
        shape = static_shape(vi, node.input[0])
        axis = g.attr(node, "axis", 0)
        if shape is None or axis not in (-1, len(shape) - 1):
            continue
        starts = _slice_rows(g.consts[node.input[1]], shape[-1])
        if starts is not None:
            found[id(node)] = (node, (starts, g.consts[node.input[1]].shape[1], len(shape) - 1))
    if found:
        _replace(model, found, lambda node, match: _slice_nodes(model, node, *match))
        log.info("rewrote %d last-axis Gathers of consecutive rows into Slices", len(found))
    return model, len(found)


def _slice_nodes(model: onnx.ModelProto, node: onnx.NodeProto, starts: list[int], length: int,
                 axis: int) -> list[onnx.NodeProto]:
    base = node.output[0] + "_slices"
    model.graph.initializer.append(numpy_helper.from_array(np.array([axis], np.int64), f"{base}_axes"))
    new, parts = [], []
    for k, s in enumerate(starts):
        ends = f"{base}_{k}_bounds"
        model.graph.initializer.extend([numpy_helper.from_array(np.array([s], np.int64), f"{ends}_start"),
                                        numpy_helper.from_array(np.array([s + length], np.int64), f"{ends}_end")])
        new.append(helper.make_node("Slice", [node.input[0], f"{ends}_start", f"{ends}_end", f"{base}_axes"],
                                    [f"{base}_{k}"], name=f"{base}_{k}"))  # [..., L]
        new.append(helper.make_node("Unsqueeze", [f"{base}_{k}", f"{base}_axes"], [f"{base}_{k}_row"],
                                    name=f"{base}_{k}_row"))  # [..., 1, L]
        parts.append(f"{base}_{k}_row")
    new.append(helper.make_node("Concat", parts, [node.output[0]], name=base, axis=axis))  # [..., K, L]
    return new


def rewrite_lookups(model: onnx.ModelProto) -> tuple[onnx.ModelProto, dict[str, int]]:
    """Both rewrites of this module; returns (model, {"grid_sample": n, "gather": m})."""
    model, grid = grid_sample_to_gather(model)
    model, gather = gather_to_slices(model)
    return model, {"grid_sample": grid, "gather": gather}
