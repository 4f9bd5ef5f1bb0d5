"""Graph helpers shared by the exact rewrites (``export.optimize``, ``export.optimize_lookup``)."""

from __future__ import annotations

from collections import defaultdict

import onnx
from onnx import helper, numpy_helper

MS_DOMAIN = "com.microsoft"


class Graph:
    def __init__(self, graph: onnx.GraphProto) -> None:
        self.graph = graph
        self.producer = {o: n for n in graph.node for o in n.output}
        self.consumers: dict[str, list[onnx.NodeProto]] = defaultdict(list)
        for n in graph.node:
            for i in n.input:
                self.consumers[i].append(n)
        self.consts = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
        for n in graph.node:
            if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value":
                self.consts[n.output[0]] = numpy_helper.to_array(n.attribute[0].t)

    def only_consumer(self, name: str, op: str) -> onnx.NodeProto | None:
        users = self.consumers.get(name, [])
        return users[0] if len(users) == 1 and users[0].op_type == op else None

    def attr(self, node: onnx.NodeProto, name: str, default=None):
        for a in node.attribute:
            if a.name == name:
                return helper.get_attribute_value(a)
        return default


def names_read(graph: onnx.GraphProto) -> set[str]:
    """Every tensor name a node of ``graph`` (or of a subgraph in its attributes) reads, and its outputs."""
    names = {o.name for o in graph.output}
    for node in graph.node:
        names.update(node.input)
        for a in node.attribute:
            for sub in ([a.g] if a.HasField("g") else []) + list(a.graphs):
                names |= names_read(sub)
    return names


def set_nodes(model: onnx.ModelProto, nodes: list[onnx.NodeProto]) -> None:
    """Replace the graph's node list (kept in topological order), import com.microsoft and drop the
    initializers no node reads any more (the removed nodes' shapes and indices)."""
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    if not any(op.domain == MS_DOMAIN for op in model.opset_import):
        model.opset_import.append(helper.make_opsetid(MS_DOMAIN, 1))
    read = names_read(model.graph)
    kept = [i for i in model.graph.initializer if i.name in read]
    if len(kept) != len(model.graph.initializer):
        del model.graph.initializer[:]
        model.graph.initializer.extend(kept)


def keep_scope(source: onnx.NodeProto, *new: onnx.NodeProto) -> tuple[onnx.NodeProto, ...]:
    """``new`` nodes given the metadata of the ``source`` node they replace (all but its FX node): the
    exporter's torch module name scope, class hierarchy and stack trace, by which ``export.quantize``,
    ``export.nncf_quantize``'s scope and ``benchmarks.profiling.stages`` select and attribute nodes."""
    kept = [p for p in source.metadata_props if p.key != "pkg.torch.onnx.fx_node"]
    for node in new:
        node.metadata_props.extend(kept)
    return new


def static_shape(vi: dict, name: str) -> tuple[int, ...] | None:
    v = vi.get(name)
    if v is None or not v.type.HasField("tensor_type"):
        return None
    dims = v.type.tensor_type.shape.dim
    if not dims or any(not d.HasField("dim_value") for d in dims):
        return None
    return tuple(int(d.dim_value) for d in dims)
