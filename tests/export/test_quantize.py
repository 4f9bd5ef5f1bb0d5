"""export/quantize.py: what a QDQ graph quantizes (quantized_ops), counted on a hand-built graph."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from export.quantize import quantized_ops


def qdq_graph() -> onnx.ModelProto:
    """x -> Q -> DQ -> xd; a = xd @ DQ(w8) (quantized weight); b = xd @ w (float weight: one input
    quantized); s = xd @ Transpose(xd) (an activation product, both inputs quantized through a layout
    op); c = s @ a (an activation product, not quantized); MultiHeadAttention(c, b, c) from plain tensors."""
    init = [numpy_helper.from_array(np.eye(4, dtype=np.float32), "w"),
            numpy_helper.from_array(np.eye(4, dtype=np.int8), "w8"),
            numpy_helper.from_array(np.array(0.1, np.float32), "s"), numpy_helper.from_array(np.array(0, np.uint8), "z")]
    nodes = [helper.make_node("QuantizeLinear", ["x", "s", "z"], ["xq"]),
             helper.make_node("DequantizeLinear", ["xq", "s", "z"], ["xd"]),
             helper.make_node("DequantizeLinear", ["w8", "s"], ["wd"]),
             helper.make_node("MatMul", ["xd", "wd"], ["a"]),                 # [1, 2, 4]
             helper.make_node("MatMul", ["xd", "w"], ["b"]),                  # [1, 2, 4]
             helper.make_node("Transpose", ["xd"], ["xt"], perm=[0, 2, 1]),   # [1, 4, 2]
             helper.make_node("MatMul", ["xd", "xt"], ["sc"]),                # [1, 2, 2]
             helper.make_node("MatMul", ["sc", "a"], ["c"]),                  # [1, 2, 4]
             helper.make_node("MultiHeadAttention", ["c", "b", "c"], ["y"], domain="com.microsoft", num_heads=1)]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 4])], init)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)])


def test_quantized_ops_counts_what_reads_a_dequantize():
    assert quantized_ops(qdq_graph()) == {"matmul": 4, "matmul_quantized": 2, "matmul_one_input_quantized": 1,
                                          "activation_products": 2, "activation_products_quantized": 1,
                                          "attention": 1, "attention_quantized": 0}


def test_the_hand_built_graph_runs():
    ort = pytest.importorskip("onnxruntime")
    x = np.arange(8, dtype=np.float32).reshape(1, 2, 4) / 10
    assert ort.InferenceSession(qdq_graph().SerializeToString()).run(None, {"x": x})[0].shape == (1, 2, 4)


def test_a_fused_attention_reading_a_dequantize_counts_as_quantized():
    model = qdq_graph()
    model.graph.node[-1].input[1] = "xd"  # MultiHeadAttention's k straight from a DequantizeLinear
    assert quantized_ops(model)["attention_quantized"] == 1


# ---- dynamic options and scopes on a tiny export ----------------------------------------------
#: variant -> (scope, DynamicOptions keyword arguments)
VARIANTS = {
    "default": ("encoder", {}),
    "rr": ("encoder", {"reduce_range": True}),
    "rr-pc": ("encoder", {"reduce_range": True, "per_channel": True}),
    "u8": ("encoder", {"weight_type": "u8"}),
    "rr-pc-u8": ("encoder", {"reduce_range": True, "per_channel": True, "weight_type": "u8"}),
    "late-rr": ("encoder-late", {"reduce_range": True}),
    "mlp-rr": ("mlp", {"reduce_range": True}),
}


@pytest.fixture(scope="module")
def tiny_fp32(tmp_path_factory):
    from dtd_testing.onnx_tiny import export_tiny_model

    return export_tiny_model(tmp_path_factory.mktemp("quant"))  # DTDConfig.tiny(): 4 ViT blocks, 64x96


@pytest.fixture(scope="module")
def variants(tiny_fp32):
    """variant -> QuantReport of the tiny export quantized dynamically with its scope and options."""
    from export.quantize import DynamicOptions, quantize_int8

    return {name: quantize_int8(tiny_fp32, tiny_fp32.with_name(f"{name}.int8.onnx"), scope=scope,
                                options=DynamicOptions(**options))
            for name, (scope, options) in VARIANTS.items()}


def _weights(fp32_path, report) -> list[dict]:
    """Per MatMulInteger of the int8 file: its name, the float weight it replaced (K, N), the quantized
    weight, its zero point and its scale (the initializer the weight scale Mul reads)."""
    fp32, model = onnx.load(str(fp32_path)), onnx.load(str(report.path))
    floats = {i.name: numpy_helper.to_array(i) for i in fp32.graph.initializer}
    float_b = {n.name: n.input[1] for n in fp32.graph.node if n.op_type == "MatMul"}
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    made_by = {o: n for n in model.graph.node for o in n.output}
    out = []
    for n in model.graph.node:
        if n.op_type != "MatMulInteger":
            continue
        # y = Cast(MatMulInteger(...)) * (activation scale * weight scale)
        rescale = next(m for m in model.graph.node if m.op_type == "Mul" and
                       made_by.get(m.input[0]) is not None and made_by[m.input[0]].input[0] == n.output[0])
        scales = made_by[rescale.input[1]]
        out.append({"name": n.name, "float": floats[float_b[n.name.removesuffix("_quant")]], "q": inits[n.input[1]],
                    "zero_point": inits[n.input[3]], "scale": inits[scales.input[1]]})
    return out


def _quantized_names(fp32_path, report) -> set[str]:
    """Names of the float graph's MatMuls that the int8 file no longer has as MatMul (each became a
    MatMulInteger named after it)."""
    before = {n.name for n in onnx.load(str(fp32_path)).graph.node if n.op_type == "MatMul"}
    model = onnx.load(str(report.path))
    after = {n.name for n in model.graph.node if n.op_type == "MatMul"}
    integer = {n.name.removesuffix("_quant") for n in model.graph.node if n.op_type == "MatMulInteger"}
    assert integer == before - after
    return before - after


@pytest.mark.parametrize("name", list(VARIANTS))
def test_weights_are_what_the_options_say(tiny_fp32, variants, name):
    """int8 weights symmetric in [-127, 127] (7-bit: [-64, 64], onnxruntime's reduced int8 range), each
    tensor (per channel: each column) reaching its bound; uint8 in [0, 255] ([0, 127]) with a zero point;
    one scale per tensor or per output column; and (q - zero point) * scale within half a step of the
    float weight."""
    _, options = VARIANTS[name]
    u8, rr, pc = options.get("weight_type") == "u8", options.get("reduce_range", False), options.get("per_channel", False)
    weights = _weights(tiny_fp32, variants[name])
    assert weights
    for w in weights:
        q, zp, s, f = w["q"], w["zero_point"], w["scale"], w["float"]
        n_out = f.shape[1]
        assert q.shape == f.shape and q.dtype == (np.uint8 if u8 else np.int8) and zp.dtype == q.dtype
        assert s.shape == zp.shape == ((n_out,) if pc else ()), w["name"]
        qi = q.astype(np.int32)
        if u8:
            assert qi.min() >= 0 and qi.max() <= (127 if rr else 255)
        else:
            peak = np.abs(qi).max(axis=0) if pc else np.abs(qi).max()
            assert qi.min() >= (-64 if rr else -127)
            assert np.all(peak == (64 if rr else 127)), w["name"]
            assert np.all(zp == 0)
        step = s.astype(np.float64)
        assert np.all(np.abs((qi - zp.astype(np.int32)) * step - f) <= step / 2 * (1 + 1e-4) + 1e-7), w["name"]


def _scopes(node) -> str:
    return next(p.value for p in node.metadata_props if p.key == "pkg.torch.onnx.name_scopes")


@pytest.mark.parametrize("name,want", [
    ("default", lambda sc: "'net.encoder'" in sc),
    ("late-rr", lambda sc: "'net.encoder.blocks.2'" in sc or "'net.encoder.blocks.3'" in sc),  # 2nd half of 4
    ("mlp-rr", lambda sc: ".mlp.fc1'" in sc or ".mlp.fc2'" in sc),
])
def test_a_scope_quantizes_its_matmuls_only(tiny_fp32, variants, name, want):
    """Counted by name against the float graph: the encoder's 16 weight MatMuls (4 blocks x qkv, proj,
    fc1, fc2), blocks 2-3's 8, the MLPs' 8; the head's MatMuls stay float."""
    fp32 = onnx.load(str(tiny_fp32))
    expected = {n.name for n in fp32.graph.node if n.op_type == "MatMul" and want(_scopes(n))
                and any(i.name == n.input[1] for i in fp32.graph.initializer)}
    assert len(expected) == {"default": 16, "late-rr": 8, "mlp-rr": 8}[name]
    assert _quantized_names(tiny_fp32, variants[name]) == expected


@pytest.mark.parametrize("name", list(VARIANTS))
def test_each_variant_runs_close_to_fp32_and_records_its_options(tiny_fp32, variants, name):
    from dtd_runtime.model.contract import parse_contract
    from export.onnx_export import ort_session, read_metadata, run_session
    from export.quantize import synthetic_pairs

    scope, options = VARIANTS[name]
    report = variants[name]
    dev = parse_contract(read_metadata(report.path)).quantization_deviation
    assert dev["scope"] == scope and (dev["reduce_range"], dev["per_channel"], dev["weight_type"]) == (
        str(options.get("reduce_range", False)).lower(), str(options.get("per_channel", False)).lower(),
        options.get("weight_type", "s8"))
    if name == "default":  # the mode string of every file written before the options
        assert dev["mode"] == ("dynamic: encoder weight MatMuls u8s8 (weights int8 per tensor, activations uint8 "
                               "per call), Conv fp32")
    # the bound of tests/export/test_onnx_export.py's default int8 file on a CPU without VNNI
    assert 0 < dev["mean_abs_px"] <= 0.5 and dev["share_gt_1px"] <= 0.15
    _, left, right = synthetic_pairs(64, 96, 1)[0]
    out = run_session(ort_session(report.path), left, right)
    assert out["disparity"].shape == out["mask"].shape == (1, 1, 64, 96) and np.isfinite(out["disparity"]).all()


@pytest.mark.parametrize("name", ["rr", "u8"])
def test_without_vnni_7_bit_or_uint8_weights_undo_the_saturation(variants, name):
    """On a CPU without VNNI onnxruntime's u8s8 kernel (AVX2's VPMADDUBSW) adds pairs of u8 x s8 products
    in saturating int16 (2 x 255 x 127 > 32767); 7-bit weights (2 x 255 x 64 < 32767) or u8u8 (another
    kernel) do not saturate, and the deviation drops well below the default file's (on this module's tiny
    model, AMD EPYC without VNNI: mean 0.50 px default, 0.13 px rr, 0.11 px u8). With VNNI nothing saturates."""
    from dtd_runtime.backends.capabilities import cpu_capabilities

    if cpu_capabilities().vnni:
        pytest.skip("VNNI: the u8s8 kernel does not saturate")
    assert variants[name].deviation["mean_abs_px"] < variants["default"].deviation["mean_abs_px"] / 2


OLD_ENTRY = {"mode": "dynamic", "scope": "encoder"}
RR_PC_ENTRY = {"mode": "dynamic", "scope": "encoder", "reduce_range": "true", "per_channel": "true", "weight_type": "s8"}


@pytest.mark.parametrize("want,matching", [
    (OLD_ENTRY, {"old", "default"}),
    (RR_PC_ENTRY, {"rr-pc"}),
    ({**RR_PC_ENTRY, "weight_type": "u8"}, {"rr-pc-u8"}),
    ({"mode": "dynamic", "scope": "encoder", "reduce_range": "true"}, {"rr"}),
    # naming the defaults: today's default file only, never a file of before the options
    ({"mode": "dynamic", "scope": "encoder", "reduce_range": "false", "per_channel": "false", "weight_type": "s8"},
     {"default"}),
    ({"mode": "dynamic", "scope": "encoder-late", "reduce_range": "true"}, {"late-rr"}),
    ({"mode": "dynamic", "scope": "mlp"}, set()),  # the mlp file has 7-bit weights
])
def test_a_contract_entry_matches_the_file_made_with_its_options(variants, want, matching):
    from dtd_runtime.model.contract import QUANTIZATION_OPTIONS, parse_contract, quantization_matches
    from export.onnx_export import read_metadata

    files = {name: parse_contract(read_metadata(r.path)).quantization_deviation for name, r in variants.items()}
    files["old"] = {k: v for k, v in files["default"].items() if k not in QUANTIZATION_OPTIONS}  # before the options
    assert {name for name, have in files.items() if quantization_matches(have, want)} == matching


@pytest.mark.parametrize("name,want", [
    ("default", {"mode": "dynamic", "scope": "encoder"}),
    ("rr-pc", {"mode": "dynamic", "scope": "encoder", "reduce_range": "true", "per_channel": "true"}),
    ("rr-pc-u8", {"mode": "dynamic", "scope": "encoder", "reduce_range": "true", "per_channel": "true",
                  "weight_type": "u8"}),
    ("mlp-rr", {"mode": "dynamic", "scope": "mlp", "reduce_range": "true"}),
])
def test_a_measured_file_gives_the_entry_that_takes_it_alone(variants, name, want):
    """dtd_runtime.bench.contract.file_quantization, what int8_deviation and dtd-bench --contract put into a
    table: the mode, the scope and the options off their defaults; of the variants it matches its own file."""
    from dtd_runtime.bench.contract import file_quantization
    from dtd_runtime.model.contract import parse_contract, quantization_matches
    from export.onnx_export import read_metadata

    assert file_quantization(variants[name].path) == want
    files = {n: parse_contract(read_metadata(r.path)).quantization_deviation for n, r in variants.items()}
    assert [n for n, have in files.items() if quantization_matches(have, want)] == [name]


@pytest.mark.parametrize("kwargs,match", [
    ({"options": {"weight_type": "s4"}}, "weight_type='s4', expected one of 's8', 'u8'"),
    ({"options": {"reduce_range": 1}}, "reduce_range=1, expected True or False"),
    ({"scope": "late"}, "scope='late'"),
    ({"options": {"reduce_range": True}, "calibration": True}, "are options of dynamic int8"),
])
def test_bad_options_are_usage_errors(tiny_fp32, tmp_path, kwargs, match):
    from dtd_runtime.errors import UsageError
    from export.quantize import DynamicOptions, quantize_int8, synthetic_pairs

    with pytest.raises(UsageError, match=match):
        quantize_int8(tiny_fp32, tmp_path / "q.onnx", scope=kwargs.get("scope", "encoder"),
                      options=DynamicOptions(**kwargs.get("options", {})),
                      calibration_images=synthetic_pairs(64, 96, 1) if kwargs.get("calibration") else None)
    assert not (tmp_path / "q.onnx").exists()


def test_the_cli_offers_the_scopes_and_weight_types():
    from export.cli import INT8_SCOPES, INT8_WEIGHT_TYPES
    from export.quantize import SCOPES, WEIGHT_TYPES

    assert INT8_SCOPES == SCOPES and INT8_WEIGHT_TYPES == tuple(WEIGHT_TYPES)
