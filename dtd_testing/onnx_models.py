"""Tiny ONNX models obeying (or breaking) the DTD graph contract, for runtime tests.

``write_model(path, ...)`` builds, with ``onnx.helper`` at opset 17:

* ``kind="absdiff"``: disparity = ``scale`` * mean over channels of |left - right|;
* ``kind="constant"``: disparity = ``scale`` everywhere (the input size is
  still checked by the graph's shapes);

and ``mask`` = 1 everywhere (with ``mask_above=t``: 1 where the mean |left - right| > t,
so a test controls the feature mask). ``metadata=True`` attaches
:func:`dtd_runtime.model.contract.build_metadata`, a dict overrides/extends it,
``None`` writes a model without the contract.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pytest

from dtd_runtime import __version__
from dtd_runtime.model.contract import build_metadata

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402


def contract_metadata(height: int, width: int, **overrides: Any) -> dict[str, str]:
    meta = build_metadata(config={"test": True}, zeta=0.5, input_height=height, input_width=width,
                          weights="random", package_version=__version__, precision="fp32",
                          export_date="2024-01-01")
    meta.update({k: str(v) for k, v in overrides.items()})
    return meta


def build_model(height: int = 48, width: int = 96, *, kind: str = "absdiff", scale: float = 10.0,
                metadata: bool | Mapping[str, str] | None = True, input_names=("left", "right"),
                output_names=("disparity", "mask"), mask_above: float | None = None) -> "onnx.ModelProto":
    shape = [1, 3, height, width]
    lname, rname = input_names
    dname, mname = output_names
    scale_t = numpy_helper.from_array(np.array(scale, np.float32), "scale")
    zero_t = numpy_helper.from_array(np.array(0.0, np.float32), "zero")
    thr_t = numpy_helper.from_array(np.array(0.0 if mask_above is None else mask_above, np.float32), "thr")
    nodes = [
        helper.make_node("Sub", [lname, rname], ["diff"]),
        helper.make_node("Abs", ["diff"], ["absdiff"]),
        helper.make_node("ReduceMean", ["absdiff"], ["mean"], axes=[1], keepdims=1),  # [1, 1, H, W]
    ]
    if kind == "absdiff":
        nodes.append(helper.make_node("Mul", ["mean", "scale"], [dname]))
    elif kind == "constant":
        nodes += [helper.make_node("Mul", ["mean", "zero"], ["zeros"]),
                  helper.make_node("Add", ["zeros", "scale"], [dname])]
    else:
        raise ValueError(kind)
    nodes += [helper.make_node("GreaterOrEqual" if mask_above is None else "Greater", ["mean", "thr"], ["ge"]),
              helper.make_node("Cast", ["ge"], [mname], to=TensorProto.FLOAT)]
    graph = helper.make_graph(
        nodes, "dtd_test",
        [helper.make_tensor_value_info(lname, TensorProto.FLOAT, shape),
         helper.make_tensor_value_info(rname, TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info(dname, TensorProto.FLOAT, [1, 1, height, width]),
         helper.make_tensor_value_info(mname, TensorProto.FLOAT, [1, 1, height, width])],
        [scale_t, zero_t, thr_t])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if metadata is not None and metadata is not False:
        meta = contract_metadata(height, width) if metadata is True else dict(metadata)
        helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    return model


def write_model(path: str | Path, height: int = 48, width: int = 96, **kwargs: Any) -> Path:
    path = Path(path)
    onnx.save(build_model(height, width, **kwargs), str(path))
    return path


def with_external_data(location: str) -> bytes:
    """A serialized :func:`build_model` whose first initializer lives in external data at ``location``."""
    model = build_model()
    tensor = model.graph.initializer[0]
    tensor.ClearField("raw_data")
    tensor.ClearField("float_data")
    tensor.data_location = TensorProto.EXTERNAL
    for k, v in (("location", location), ("offset", "0"), ("length", "4")):
        entry = tensor.external_data.add()
        entry.key, entry.value = k, v
    return model.SerializeToString()

