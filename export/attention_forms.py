"""The ViT attention of a default export in another form that computes the same function.

A default ``dtd-export`` file holds its 12 ViT attentions as ``com.microsoft.MultiHeadAttention``
nodes (:func:`export.optimize.fuse_encoder_attention`). :func:`rewrite` turns each of them, and
nothing else, into one of :data:`FORMS`:

- ``mha``: as exported, ``com.microsoft.MultiHeadAttention(q, k, v)``;
- ``matmul``: ``MatMul -> Mul(scale) -> Softmax -> MatMul`` with the Reshape/Transpose of q, k, v
  around it, the form of the authors' code (and of ``dtd-export --no-fuse-attention``). Static
  int8 (:mod:`export.nncf_quantize`) quantizes each block's q.k^T product in this form, which it
  cannot inside the fused node;
- ``attention23``: the ONNX opset-23 ``Attention`` operator (the standard scaled-dot-product
  attention), the file's default opset raised to 23.

The forms were timed against each other by benchmarks/attention_forms.py (deleted; benchmarks/README.md, "Decided probes").
"""

from __future__ import annotations

import numpy as np

from dtd_runtime.errors import ModelError, UsageError

FORMS = ("mha", "matmul", "attention23")
ATTENTION_OPSET = 23  # ONNX Attention was added in opset 23


def _const(name: str, values, dtype=np.int64):
    from onnx import numpy_helper

    return numpy_helper.from_array(np.asarray(values, dtype=dtype), name)


def _matmul_nodes(node, prefix: str) -> tuple[list, list]:
    """MatMul-Softmax-MatMul for one MultiHeadAttention node: (nodes, initializers)."""
    from onnx import helper

    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    heads, scale = int(attrs["num_heads"]), float(attrs["scale"])
    q, k, v = node.input[:3]
    inits = [_const(f"{prefix}_heads_shape", [0, 0, heads, -1]), _const(f"{prefix}_merge_shape", [0, 0, -1]),
             _const(f"{prefix}_scale", scale, np.float32)]
    n = lambda op, ins, out, **kw: helper.make_node(op, ins, [f"{prefix}_{out}"], name=f"{prefix}_{out}", **kw)  # noqa: E731
    nodes = [
        n("Reshape", [q, f"{prefix}_heads_shape"], "q4"),          # [B, S, h, d]
        n("Transpose", [f"{prefix}_q4"], "qh", perm=[0, 2, 1, 3]),  # [B, h, S, d]
        n("Reshape", [k, f"{prefix}_heads_shape"], "k4"),          # [B, S, h, d]
        n("Transpose", [f"{prefix}_k4"], "kt", perm=[0, 2, 3, 1]),  # [B, h, d, S]
        n("Reshape", [v, f"{prefix}_heads_shape"], "v4"),          # [B, S, h, d]
        n("Transpose", [f"{prefix}_v4"], "vh", perm=[0, 2, 1, 3]),  # [B, h, S, d]
        n("MatMul", [f"{prefix}_qh", f"{prefix}_kt"], "scores"),    # [B, h, S, S]
        n("Mul", [f"{prefix}_scores", f"{prefix}_scale"], "scaled"),  # [B, h, S, S]
        n("Softmax", [f"{prefix}_scaled"], "probs", axis=-1),       # [B, h, S, S]
        n("MatMul", [f"{prefix}_probs", f"{prefix}_vh"], "ctx"),    # [B, h, S, d]
        n("Transpose", [f"{prefix}_ctx"], "ctx4", perm=[0, 2, 1, 3]),  # [B, S, h, d]
    ]
    nodes.append(helper.make_node("Reshape", [f"{prefix}_ctx4", f"{prefix}_merge_shape"], list(node.output),
                                  name=f"{prefix}_merge"))  # [B, S, h * d]
    return nodes, inits


def _attention23_node(node, prefix: str):
    """ONNX Attention (opset 23) for one MultiHeadAttention node: 3D q, k, v of shape (B, S, h * d)."""
    from onnx import helper

    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    heads = int(attrs["num_heads"])
    return helper.make_node("Attention", list(node.input[:3]), list(node.output), name=f"{prefix}_attention",
                            q_num_heads=heads, kv_num_heads=heads, scale=float(attrs["scale"]))


#: GridSample-20 renamed its interpolation modes (the propagation's and refinement's warps use it)
_GRID_SAMPLE_MODES = {b"bilinear": b"linear", b"bicubic": b"cubic"}


def _raise_opset(model) -> None:
    """Raise ``model``'s default-domain opset to 23 in place, with the one attribute change this graph needs.

    GridSample's mode "bilinear" is named "linear" from opset 20 (onnxruntime refuses the old name
    there); the whole-graph parity check of :func:`measure` and the tests catch any other op whose
    meaning moved.
    """
    old = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)
    for opset in model.opset_import:
        if opset.domain in ("", "ai.onnx"):
            opset.version = max(opset.version, ATTENTION_OPSET)
    model.ir_version = max(model.ir_version, 10)  # opset 23 needs IR version 10
    if old >= 20:
        return
    for node in model.graph.node:
        if node.op_type == "GridSample" and node.domain in ("", "ai.onnx"):
            for attr in node.attribute:
                if attr.name == "mode":
                    attr.s = _GRID_SAMPLE_MODES.get(attr.s, attr.s)


def _scope(node, made_by: dict) -> list:
    """The metadata (torch name scope) for ``node``'s replacements: its own, else that of the nearest
    node up its first input that has one. dtd-export gives the fused attention its block's attention
    scope (``export.optimize``); files exported before it did (2026-12-21) carry none there, and the
    nearest up the input is the block's qkv Linear. Either way tools that select nodes by scope
    (``export.nncf_quantize``'s scope) see the new nodes as the encoder's."""
    for _ in range(8):
        if node is None or node.metadata_props:
            break
        node = made_by.get(node.input[0]) if node.input else None
    return list(node.metadata_props) if node is not None else []


def rewrite(model, form: str):
    """A copy of ``model`` (an ``onnx.ModelProto``) with every MultiHeadAttention node in ``form``.

    Raises UsageError for an unknown form, ModelError for a graph without MultiHeadAttention nodes
    or with a node of more than q, k, v (bias, masks, past state: not what dtd-export writes).
    """
    import onnx

    if form not in FORMS:
        raise UsageError(f"attention form {form!r}, expected one of {FORMS}")
    out = onnx.ModelProto()
    out.CopyFrom(model)
    if form == "mha":
        return out
    attention = [n for n in out.graph.node if n.op_type == "MultiHeadAttention"]
    if not attention:
        raise ModelError("no com.microsoft MultiHeadAttention node in the graph (not a fused dtd-export file?)")
    for node in attention:
        if len([i for i in node.input if i]) != 3:
            raise ModelError(f"MultiHeadAttention {node.name!r} has inputs {list(node.input)}, expected q, k, v only")
    made_by = {o: n for n in out.graph.node for o in n.output}
    new_nodes, inits = [], []
    for node in out.graph.node:
        if node.op_type != "MultiHeadAttention":
            new_nodes.append(node)
            continue
        if form == "matmul":
            nodes, extra = _matmul_nodes(node, node.name)
            inits.extend(extra)
        else:
            nodes = [_attention23_node(node, node.name)]
        scope = _scope(node, made_by)
        for new in nodes:
            new.metadata_props.extend(scope)
        new_nodes.extend(nodes)
    del out.graph.node[:]
    out.graph.node.extend(new_nodes)
    out.graph.initializer.extend(inits)
    if form == "attention23":
        _raise_opset(out)
    if not any(n.domain == "com.microsoft" for n in out.graph.node):
        keep = [o for o in out.opset_import if o.domain != "com.microsoft"]
        del out.opset_import[:]
        out.opset_import.extend(keep)
    return out
