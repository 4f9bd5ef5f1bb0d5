"""Contract naming of an exported graph: the tensors a split runtime cuts at.

:func:`name_encoder_outputs` renames the two encoder features the head reads to
:data:`dtd_runtime.model.contract.ENCODER_OUTPUTS` (coarse, fine), so OpenVINO's ``bf16-encoder``
precision can run the encoder in bf16 and the head in fp32. Names only: the maths is unchanged.
"""

from __future__ import annotations

import logging
import math
import re

import onnx

from dtd_runtime.model.contract import ENCODER_OUTPUTS

log = logging.getLogger(__name__)


#: the node metadata where the torch exporter records the module name scopes of a node
NAME_SCOPES_KEY = "pkg.torch.onnx.name_scopes"


def in_scope(node: onnx.NodeProto, scope: str) -> bool | None:
    """Whether the exporter put ``node`` under the torch module ``scope`` (e.g. "net.encoder"), from its
    name scopes; None for a node without them (added by a graph rewrite that did not copy them)."""
    for p in node.metadata_props:
        if p.key == NAME_SCOPES_KEY:
            return f"'{scope}'" in p.value
    return None


#: a ViT block's name scope in the exporter's list, and the module path inside the block
_BLOCK_SCOPE = re.compile(r"'net\.encoder\.blocks\.(\d+)((?:\.[\w.]+)?)'")


def encoder_block(node: onnx.NodeProto) -> tuple[int, str] | None:
    """(index, module path inside the block) of the encoder block the exporter put ``node`` under, from
    its innermost ``net.encoder.blocks.N...`` name scope: ``(0, "mlp.fc1")`` for block 0's first MLP
    MatMul, ``(3, "attn")`` for block 3's attention; None outside the blocks or without name scopes."""
    for p in node.metadata_props:
        if p.key == NAME_SCOPES_KEY:
            hits = _BLOCK_SCOPE.findall(p.value)
            if hits:
                index, inside = hits[-1]
                return int(index), inside.lstrip(".")
    return None


def name_encoder_outputs(model: onnx.ModelProto) -> tuple[onnx.ModelProto, tuple[str, ...]]:
    """Rename the encoder tensors the head consumes to ``ENCODER_OUTPUTS`` (coarse, fine).

    They are the boundary where a runtime can split the graph (OpenVINO's ``bf16-encoder``
    precision runs the encoder in bf16 and the head in fp32). The coarse feature is the one on
    the smaller grid. Returns the model and the new names; a graph whose encoder does not end
    in exactly two such tensors is returned unchanged with ``()``. Same maths, names only.
    """
    g = model.graph
    encoder_out: set[str] = set()
    for node in g.node:
        inside = in_scope(node, "net.encoder")
        if inside is None:  # a rewrite's node: where its inputs come from
            inside = any(i in encoder_out for i in node.input)
        if inside:
            encoder_out.update(node.output)
    boundary: list[str] = []
    for node in g.node:
        if not any(o in encoder_out for o in node.output):
            boundary += [i for i in node.input if i in encoder_out and i not in boundary]
    if len(boundary) != 2:
        log.warning("encoder/head boundary has %d tensors, expected 2; not named", len(boundary))
        return model, ()
    shapes = {vi.name: [d.dim_value for d in vi.type.tensor_type.shape.dim]
              for vi in onnx.shape_inference.infer_shapes(model).graph.value_info}
    if any(b not in shapes for b in boundary):
        return model, ()
    boundary.sort(key=lambda b: math.prod(shapes[b][2:]))  # [B, C, h, w]: coarse grid first
    rename = dict(zip(boundary, ENCODER_OUTPUTS))
    for node in g.node:
        node.input[:] = [rename.get(i, i) for i in node.input]
        node.output[:] = [rename.get(o, o) for o in node.output]
    for vi in list(g.value_info) + list(g.output):
        vi.name = rename.get(vi.name, vi.name)
    return model, ENCODER_OUTPUTS
