"""Exact graph rewrites that make an exported DTD model faster in onnxruntime.

``fuse_encoder_attention`` replaces each ViT block's unfused attention

    qkv [B, N, 3C] -> Reshape [B, N, 3, h, d] -> Transpose [3, B, h, N, d] -> Gather q, k, v
    -> MatMul(q, k^T) -> Mul(scale) -> Softmax -> MatMul(., v) -> Transpose -> Reshape [B, N, C]

by ``Split(qkv) -> com.microsoft.MultiHeadAttention(q, k, v)``, which computes the same
softmax(q k^T * scale) v per head without materialising the transposed copies (same
maths; float rounding differs at the 1e-6 level).

``fuse_gelu`` replaces the exporter's erf GELU

    x = Add(MatMul(...), bias) -> Div(sqrt 2) -> Erf -> Add(1) -> Mul(0.5) -> Mul(x)

by ``com.microsoft.BiasGelu(MatMul(...), bias)`` (or ``Gelu(x)`` when x has no 1-D bias
Add in front): the same x * 0.5 * (1 + erf(x / sqrt 2)) in one pass instead of five.

``fuse_skip_layernorm`` replaces each residual sum that feeds a layer norm

    s = Add(x, Add(MatMul(...), bias)) -> LayerNormalization(s, gamma, beta)

by ``com.microsoft.SkipLayerNormalization(x, MatMul(...), gamma, beta, bias)``, whose fourth output
is ``s`` where the residual stream reads it on: the bias add, the residual add and the norm in one
pass over the tokens instead of three (what inductor fuses as "layer norm + residual add"). Shapes:
``x`` and the skip of rank 3 and the same static shape (from the graph's value_info), the norm over
the last axis. Not part of the default export (its measured effect: benchmarks/README.md).

``fuse_contrib_ops`` applies the first two and then ``export.optimize_lookup.rewrite_lookups``
(constant-index GridSample and Gather as row copies): the default export. Only patterns that match exactly are
rewritten; everything else is left alone. The new nodes keep the torch name scope of the nodes
they replace (``pkg.torch.onnx.name_scopes`` metadata).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import onnx
from onnx import helper, numpy_helper

from export._onnx_graph import MS_DOMAIN, Graph, keep_scope, set_nodes, static_shape
from export.optimize_lookup import rewrite_lookups

log = logging.getLogger(__name__)


def _match_block(g: Graph, transpose: onnx.NodeProto):
    """Return (qkv name, heads, scale, output name, nodes to remove) for one attention, or None."""
    if g.attr(transpose, "perm") != [2, 0, 3, 1, 4]:
        return None
    reshape = g.producer.get(transpose.input[0])
    if reshape is None or reshape.op_type != "Reshape" or reshape.input[1] not in g.consts:
        return None
    shape = [int(s) for s in g.consts[reshape.input[1]]]
    if len(shape) != 5 or shape[2] != 3:
        return None
    heads, head_dim = shape[3], shape[4]
    gathers = g.consumers.get(transpose.output[0], [])
    if len(gathers) != 3 or any(n.op_type != "Gather" or g.attr(n, "axis", 0) != 0 for n in gathers):
        return None
    by_index = {}
    for n in gathers:
        idx = g.consts.get(n.input[1])
        if idx is None or idx.size != 1:
            return None
        by_index[int(idx)] = n
    if set(by_index) != {0, 1, 2}:
        return None
    q, k, v = by_index[0], by_index[1], by_index[2]
    k_t = g.only_consumer(k.output[0], "Transpose")
    if k_t is None or g.attr(k_t, "perm") != [0, 1, 3, 2]:
        return None
    qk = g.only_consumer(q.output[0], "MatMul")
    if qk is None or list(qk.input) != [q.output[0], k_t.output[0]]:
        return None
    scale_node = g.consumers.get(qk.output[0], [None])[0]
    if scale_node is None or len(g.consumers[qk.output[0]]) != 1 or scale_node.op_type not in ("Mul", "Div"):
        return None
    scale_const = g.consts.get(scale_node.input[1])
    if scale_const is None or scale_const.size != 1:
        return None
    scale = float(scale_const) if scale_node.op_type == "Mul" else 1.0 / float(scale_const)
    softmax = g.only_consumer(scale_node.output[0], "Softmax")
    if softmax is None or g.attr(softmax, "axis", -1) not in (-1, 3):
        return None
    av = g.only_consumer(softmax.output[0], "MatMul")
    if av is None or list(av.input) != [softmax.output[0], v.output[0]]:
        return None
    out_t = g.only_consumer(av.output[0], "Transpose")
    if out_t is None or g.attr(out_t, "perm") != [0, 2, 1, 3]:
        return None
    out_r = g.only_consumer(out_t.output[0], "Reshape")
    if out_r is None:
        return None
    remove = [reshape, transpose, q, k, v, k_t, qk, scale_node, softmax, av, out_t, out_r]
    if len(g.consumers.get(reshape.output[0], [])) != 1:
        return None
    return reshape.input[0], heads, head_dim, scale, out_r.output[0], remove


def fuse_encoder_attention(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """Rewrite every matching ViT attention into MultiHeadAttention; returns (model, count)."""
    g = Graph(model.graph)
    rewrites = []
    for node in model.graph.node:
        if node.op_type == "Transpose":
            found = _match_block(g, node)
            if found:
                rewrites.append(found)
    if not rewrites:
        return model, 0
    removed = {id(n) for r in rewrites for n in r[5]}
    inserted_before = {id(r[5][0]): r for r in rewrites}
    new_nodes = []
    for node in model.graph.node:
        r = inserted_before.get(id(node))
        if r is not None:
            qkv, heads, head_dim, scale, out, pattern = r
            c = heads * head_dim
            split_name = out + "_qkv_split"
            sizes = split_name + "_sizes"
            model.graph.initializer.append(numpy_helper.from_array(np.array([c, c, c], np.int64), sizes))
            q, k, v = (f"{out}_{t}" for t in "qkv")
            split = helper.make_node("Split", [qkv, sizes], [q, k, v], name=split_name, axis=-1)
            mha = helper.make_node("MultiHeadAttention", [q, k, v], [out], name=out + "_mha",
                                   domain=MS_DOMAIN, num_heads=heads, scale=scale)
            new_nodes.extend(keep_scope(pattern[6], split, mha))  # pattern[6]: MatMul(q, k^T)
        if id(node) not in removed:
            new_nodes.append(node)
    set_nodes(model, new_nodes)
    log.info("fused %d encoder attention blocks into MultiHeadAttention", len(rewrites))
    return model, len(rewrites)


def _scalar(g: Graph, name: str) -> float | None:
    c = g.consts.get(name)
    return float(c) if c is not None and c.size == 1 else None


def _other_input(node: onnx.NodeProto, name: str) -> str | None:
    a, b = node.input
    return b if a == name else a if b == name else None


def _match_gelu(g: Graph, erf: onnx.NodeProto):
    """Return (x, output name, nodes to remove) for one erf GELU, or None."""
    div = g.producer.get(erf.input[0])
    if div is None or div.op_type not in ("Div", "Mul") or len(g.consumers[div.output[0]]) != 1:
        return None
    c = _scalar(g, div.input[1])
    if c is None or c == 0 or not math.isclose(c if div.op_type == "Div" else 1 / c, math.sqrt(2), rel_tol=1e-6):
        return None
    x = div.input[0]
    add = g.only_consumer(erf.output[0], "Add")
    if add is None or _scalar(g, _other_input(add, erf.output[0])) != 1.0:
        return None
    half = g.only_consumer(add.output[0], "Mul")
    if half is None:
        return None
    last = g.only_consumer(half.output[0], "Mul")
    if last is None:
        return None
    a, b = _other_input(half, add.output[0]), _other_input(last, half.output[0])
    if not ((_scalar(g, a) == 0.5 and b == x) or (a == x and _scalar(g, b) == 0.5)):
        return None
    if len(g.consumers[x]) != 2:  # x feeds exactly the Div and one Mul of the pattern
        return None
    return x, last.output[0], [div, erf, add, half, last]


def fuse_gelu(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """Rewrite every erf GELU into BiasGelu (bias Add absorbed) or Gelu; returns (model, count)."""
    g = Graph(model.graph)
    found = [m for n in model.graph.node if n.op_type == "Erf" and (m := _match_gelu(g, n))]
    if not found:
        return model, 0
    removed: set[int] = set()
    replacement: dict[int, onnx.NodeProto] = {}
    for x, out, nodes in found:
        removed.update(id(n) for n in nodes)
        bias_add = g.producer.get(x)
        bias = None
        if bias_add is not None and bias_add.op_type == "Add" and len(bias_add.input) == 2:
            bias = next((i for i in bias_add.input if i in g.consts and g.consts[i].ndim == 1), None)
        if bias is not None:
            removed.add(id(bias_add))
            fused = helper.make_node("BiasGelu", [_other_input(bias_add, bias), bias], [out],
                                     name=out + "_biasgelu", domain=MS_DOMAIN)
        else:
            fused = helper.make_node("Gelu", [x], [out], name=out + "_gelu", domain=MS_DOMAIN)
        keep_scope(nodes[1], fused)  # nodes[1]: the Erf
        replacement[id(nodes[-1])] = fused  # at the pattern's last node: inputs are all defined
    new_nodes = [replacement.get(id(n), n) for n in model.graph.node
                 if id(n) in replacement or id(n) not in removed]
    set_nodes(model, new_nodes)
    log.info("fused %d GELUs into BiasGelu/Gelu", len(found))
    return model, len(found)


def _match_skip_layernorm(g: Graph, vi: dict, inits: set[str], graph_out: set[str], ln: onnx.NodeProto):
    """Return (input, skip, bias or None, sum output or None, nodes to remove) for one norm, or None.
    gamma, beta and the bias must be initializers (defined before any node); the sum is an output
    when another node or the graph's outputs read it."""
    if g.attr(ln, "axis", -1) not in (-1, 2) or len(ln.input) < 3 or any(i not in inits for i in ln.input[1:3]):
        return None
    if len(ln.output) > 1 and any(ln.output[1:]):  # mean / inv std read: not expressible
        return None
    add = g.producer.get(ln.input[0])
    if add is None or add.op_type != "Add" or len(add.input) != 2 or any(i in g.consts for i in add.input):
        return None
    shapes = [static_shape(vi, i) for i in (*add.input, add.output[0])]
    if shapes[0] is None or len(shapes[0]) != 3 or len(set(shapes)) != 1:
        return None
    hidden = shapes[0][-1]
    if any(g.consts[i].shape != (hidden,) for i in ln.input[1:3]):
        return None
    x, skip = add.input
    remove, bias = [add, ln], None
    for first, second in ((x, skip), (skip, x)):  # fold a 1-D bias Add in front of either input
        pre = g.producer.get(second)
        if pre is not None and pre.op_type == "Add" and len(g.consumers[second]) == 1:
            b = next((i for i in pre.input if i in inits and g.consts[i].shape == (hidden,)), None)
            if b is not None and static_shape(vi, _other_input(pre, b)) == shapes[0]:
                x, skip, bias = first, _other_input(pre, b), b
                remove.append(pre)
                break
    read = add.output[0] in graph_out or any(n is not ln for n in g.consumers[add.output[0]])
    return x, skip, bias, add.output[0] if read else None, remove


def fuse_skip_layernorm(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """Rewrite every residual Add (and the bias Add before it) feeding a LayerNormalization into
    SkipLayerNormalization; returns (model, count). Needs the graph's value_info (shape inference
    runs when it has none); a norm whose shapes are not known is left alone."""
    if not model.graph.value_info:
        model = onnx.shape_inference.infer_shapes(model)
    vi = {v.name: v for v in (*model.graph.value_info, *model.graph.input, *model.graph.output)}
    g = Graph(model.graph)
    inits = {i.name for i in model.graph.initializer}
    graph_out = {o.name for o in model.graph.output}
    found = [(n, m) for n in model.graph.node if n.op_type == "LayerNormalization"
             and (m := _match_skip_layernorm(g, vi, inits, graph_out, n))]
    if not found:
        return model, 0
    removed: set[int] = set()
    replacement: dict[int, onnx.NodeProto] = {}
    for ln, (x, skip, bias, total, nodes) in found:
        removed.update(id(n) for n in nodes)
        inputs = [x, skip, ln.input[1], ln.input[2]] + ([bias] if bias else [])
        outputs = [ln.output[0]] + (["", "", total] if total else [])
        fused = helper.make_node("SkipLayerNormalization", inputs, outputs, name=ln.output[0] + "_skipln",
                                 domain=MS_DOMAIN, epsilon=float(g.attr(ln, "epsilon", 1e-5)))
        keep_scope(ln, fused)
        replacement[id(nodes[0])] = fused  # at the residual Add: its inputs are defined, its readers follow
    new_nodes = [replacement.get(id(n), n) for n in model.graph.node
                 if id(n) in replacement or id(n) not in removed]
    set_nodes(model, new_nodes)
    log.info("fused %d residual adds + layer norms into SkipLayerNormalization", len(found))
    return model, len(found)


def fuse_contrib_ops(model: onnx.ModelProto) -> tuple[onnx.ModelProto, dict[str, int]]:
    """The default export's rewrites: attention and GELU here, then ``export.optimize_lookup``'s
    constant lookups; returns (model, {"attention": n, "gelu": m, "grid_sample": k, "gather": l})."""
    model, attention = fuse_encoder_attention(model)
    model, gelu = fuse_gelu(model)
    model, lookups = rewrite_lookups(model)
    return model, {"attention": attention, "gelu": gelu, **lookups}
