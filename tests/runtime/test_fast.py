"""precision="fast": the capability query, the contract table, the resolver, StereoDepth and determinism."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import logging
import threading
from pathlib import Path

import numpy as np
import pytest

import dtd_runtime.backends as backends
from dtd_runtime import fast
from dtd_runtime.backends import capabilities
from dtd_runtime.backends.capabilities import CPU_CLASSES, FLAGS, CpuCapabilities, read_cpuinfo
from dtd_runtime.model.contract import PRECISIONS
from dtd_runtime.errors import ModelError, UsageError
from dtd_runtime.fast import FastContractError, load_contract, parse_contract_table, resolve_fast
from dtd_runtime.stereo import StereoDepth
from tests.runtime.fast_fixtures import AMX, AVX2, H, VNNI, W, ZEN4, table, write_fp32, write_int8, write_nncf, write_table

HAS_OV = importlib.util.find_spec("openvino") is not None


def _pair(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    left = np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)
    return left, np.roll(left, -3, axis=1)


# ------------------------------------------------------------------ the capability query

@pytest.mark.parametrize("flags,ov,cls,bf16", [
    ({"amx_bf16", "avx512_bf16", "avx512_vnni", "avx512f", "avx2"}, ("FP32", "BF16", "INT8"), "amx", True),
    ({"amx_bf16", "avx512f", "avx2"}, None, "amx", True),  # no OpenVINO: the flags decide
    ({"amx_bf16", "avx512_vnni", "avx512f", "avx2"}, ("FP32", "INT8"), "vnni", False),  # OpenVINO says no bf16
    ({"avx512_bf16", "avx512_vnni", "avx512f", "avx2"}, ("FP32", "BF16"), "avx512-bf16", True),
    ({"avx_vnni", "avx2"}, ("FP32", "INT8"), "vnni", False),
    ({"avx512f", "avx2"}, ("FP32",), "avx512", False),
    ({"avx2", "fma"}, ("FP32", "INT8", "BIN", "EXPORT_IMPORT"), "avx2", False),
    (set(), None, "baseline", False),
])
def test_cpu_class(flags, ov, cls, bf16):
    caps = CpuCapabilities("x", frozenset(flags), ov)
    assert (caps.cpu_class, caps.native_bf16) == (cls, bf16)
    assert caps.describe().startswith(cls) and ("no native bf16" in caps.describe()) == (not bf16)


def test_read_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse2 avx2 fma avx512f amx_bf16 zzz\n"
                    "processor\t: 1\nmodel name\t: other\nflags\t\t: fpu\n")
    assert read_cpuinfo(str(info)) == ("Test CPU 9000", frozenset({"avx2", "fma", "avx512f", "amx_bf16"}))
    assert read_cpuinfo(str(tmp_path / "missing")) == ("", frozenset())


def test_this_machines_capabilities_agree_with_openvino():
    caps = capabilities.cpu_capabilities()
    assert caps is capabilities.cpu_capabilities()  # cached
    assert caps.cpu_class in CPU_CLASSES and caps.flags <= frozenset(FLAGS)
    if HAS_OV:
        import openvino

        ov_caps = list(openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
        assert caps.openvino == tuple(ov_caps) and caps.native_bf16 == ("BF16" in ov_caps)


# ------------------------------------------------------------------ the contract table

def test_shipped_contract_parses_and_never_passes_a_failing_mode():
    t = load_contract()
    assert t.path == str(fast.DEFAULT_CONTRACT) and t.limits == fast.DEFAULT_LIMITS
    assert any(m.reference for m in t.modes.values()) and set(t.task_sets) == {"held-back", "real"}
    for name, mode in t.modes.items():
        assert mode.passes == fast.judge(json.loads(fast.DEFAULT_CONTRACT.read_text())["modes"][name],
                                         list(t.task_sets), t.limits)[0]
        for f in ([] if mode.reference else mode.task.values()):
            within = f["epe_relative"] <= 0.02 and f["bad3_points"] <= 0.5
            assert within or not mode.passes, name
    # the 2026-12-21 stand-in: onnxruntime int8 +6.7 % EPE on the held-back set, full bf16 +9.2 % on the real pairs
    assert not t.modes["onnx-int8"].passes and not t.modes["openvino-bf16"].passes
    assert t.modes["openvino-bf16-encoder"].passes and t.modes["openvino-fp32"].passes
    for cls in CPU_CLASSES:  # the reference is in every order: fast always finds a mode with onnxruntime
        assert "onnx-fp32" in t.order_for(cls)[1].modes


@pytest.mark.parametrize("change,match", [
    ({"format": "other"}, "format 'other' version 1, expected 'dtd-fast-contract'"),
    ({"version": 2}, "version 2"),
    ({"task_sets": {}}, "task_sets is empty"),
    ({"limits": {"epe_relative_max": "2%", "bad3_points_max": 0.5}}, r"limits.epe_relative_max='2%' is not a finite number"),
    ({"speed_order": {"amx": {"order": ["onnx-int9"], "basis": "measured"}}}, "names 'onnx-int9', which is not among modes"),
    ({"speed_order": {"pentium": {"order": ["onnx-fp32"], "basis": "measured"}}}, "CPU class 'pentium'"),
    ({"speed_order": {"amx": {"order": ["onnx-fp32"], "basis": "guessed"}}}, "basis='guessed'"),
    ({"speed_order": {}}, "speed_order is empty"),
    ({"modes": []}, "modes must be a JSON object, got list"),
])
def test_bad_table_is_a_typed_error(change, match):
    with pytest.raises(FastContractError, match=match) as err:
        parse_contract_table(table(**change), "c.json")
    assert isinstance(err.value, UsageError) and str(err.value).startswith("fast contract c.json: ")


@pytest.mark.parametrize("mode,edit,match", [
    ("onnx-int8", {"backend": "tensorrt"}, r"modes.onnx-int8.backend='tensorrt'"),
    ("onnx-int8", {"precision": "bf16"}, r"modes.onnx-int8.precision='bf16'.*'fp32' only on onnx"),
    ("openvino-fp32", {"precision": "fast"}, r"modes.openvino-fp32.precision='fast'"),
    ("onnx-int8", {"quantization": None}, "modes.onnx-int8.quantization"),
    ("openvino-fp32", {"model_file": "fp16"}, "model_file='fp16'"),
    ("openvino-bf16", {"needs": ["amx"]}, "needs has 'amx'"),
    ("openvino-fp32", {"measurement": "m9"}, "measurement='m9' is not among measurements"),
    ("openvino-fp32", {"deviation_px": float("nan")}, "deviation_px=nan"),
    # a hand-edited verdict that the figures contradict
    ("openvino-bf16", {"passes": True}, r"openvino-bf16.passes is True but its figures say False \(held-back EPE \+2.10% > 2%\)"),
    ("onnx-fp32", {"reference": False}, "no mode is the fp32 reference"),
])
def test_bad_mode_entry_is_a_typed_error(mode, edit, match):
    t = table()
    t["modes"][mode].update(edit)
    with pytest.raises(FastContractError, match=match):
        parse_contract_table(t, "c.json")


@pytest.mark.parametrize("content,match", [
    (None, "cannot read it"), ("{not json", "not valid JSON"), ("[1]", "the table must be a JSON object, got list"),
    ('{"format": "dtd-fast-contract"}', "version None"),
])
def test_bad_contract_file(tmp_path, content, match):
    path = tmp_path / "c.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(FastContractError, match=match):
        load_contract(path)
    with pytest.raises(FastContractError, match=match):  # the same error through StereoDepth
        StereoDepth(write_fp32(tmp_path / "m.onnx"), precision="fast", fast_contract=path)


# ------------------------------------------------------------------ the resolver

@pytest.fixture
def contract(tmp_path):
    return write_table(tmp_path / "contract.json")


OV = "openvino"


@pytest.mark.parametrize("caps,files,backend,want,skipped", [
    # simulated AMX: full bf16 is the fastest and fails the contract; bf16-encoder needs the encoder outputs
    (AMX, {"encoder_outputs"}, None, "openvino-bf16-encoder", ["openvino-bf16"]),
    (AMX, {"int8"}, None, "onnx-int8", ["openvino-bf16", "openvino-bf16-encoder"]),
    (AMX, set(), None, "openvino-fp32", ["openvino-bf16", "openvino-bf16-encoder", "onnx-int8"]),
    (AMX, {"int8", "encoder_outputs"}, "onnx", "onnx-int8", ["openvino-bf16", "openvino-bf16-encoder"]),
    # simulated AVX2 (this machine's class): no bf16 mode is ever reached
    (AVX2, {"int8", "encoder_outputs"}, None, "onnx-int8", []),
    (AVX2, {"encoder_outputs"}, None, "openvino-fp32", ["onnx-int8"]),
    (AVX2, {"int8"}, OV, "openvino-fp32", ["onnx-int8"]),
    # a class without its own order takes "default"; OpenVINO absent from the capabilities is fine
    (VNNI, {"int8"}, None, "openvino-fp32", []),
])
def test_resolves_on_simulated_cpus(tmp_path, contract, caps, files, backend, want, skipped):
    model = write_fp32(tmp_path / "m.onnx", encoder_outputs="encoder_outputs" in files)
    if "int8" in files:
        write_int8(tmp_path / "m.int8.onnx")
    choice = resolve_fast(model, backend=backend, contract=contract, capabilities=caps)
    assert choice.mode == want and [m for m, _ in choice.skipped] == skipped
    mode = load_contract(contract).modes[want]
    assert (choice.backend, choice.precision) == (mode.backend, mode.precision) and choice.precision in PRECISIONS
    assert choice.model == str(tmp_path / ("m.int8.onnx" if mode.model_file == "int8" else "m.onnx"))
    assert choice.cpu_class == caps.cpu_class and choice.order_class == (caps.cpu_class if caps is not VNNI else "default")
    reasons = dict(choice.skipped)
    if "openvino-bf16" in reasons:
        assert reasons["openvino-bf16"] == ("not backend onnx" if backend == "onnx" else
                                            "fails the contract: held-back EPE +2.10% > 2%")
    if "onnx-int8" in reasons and backend is None:
        assert reasons["onnx-int8"] == "no m.int8.onnx beside the model (dtd-export --quantize int8)"


@pytest.mark.parametrize("breakage,reason", [
    ({"epe_relative": 0.0201}, "held-back EPE +2.01% > 2%"),
    ({"bad3_points": 0.51}, "held-back bad-3 +0.51 points > 0.5"),
    (None, "not measured on held-back"),
])
@pytest.mark.parametrize("caps", [AMX, AVX2], ids=["amx", "avx2"])
def test_a_failing_fastest_mode_is_never_chosen(tmp_path, caps, breakage, reason):
    """The class's fastest runnable mode is broken in the table: the next one is chosen, the broken one named."""
    model = write_fp32(tmp_path / "m.onnx", encoder_outputs=True)
    write_int8(tmp_path / "m.int8.onnx")
    t = table()
    fastest = "openvino-bf16-encoder" if caps is AMX else "onnx-int8"
    if breakage is None:
        del t["modes"][fastest]["task"]["held-back"]
    else:
        t["modes"][fastest]["task"]["held-back"].update(breakage)
    choice = resolve_fast(model, contract=parse_contract_table(t), capabilities=caps)
    assert choice.mode == ("onnx-int8" if caps is AMX else "openvino-fp32")
    assert dict(choice.skipped)[fastest] == f"fails the contract: {reason}"
    # every mode that fails stays unchosen, however the order puts it: only the reference is left
    for m in t["modes"].values():
        if not m.get("reference"):
            m["task"]["real"]["epe_relative"] = 0.5
    assert resolve_fast(model, contract=parse_contract_table(t), capabilities=caps).mode == "onnx-fp32"


@pytest.mark.parametrize("caps", [AMX, AVX2, VNNI], ids=["amx", "avx2", "vnni"])
def test_the_shipped_table_never_chooses_a_failing_mode(tmp_path, caps):
    """Every file beside the model: the shipped table's verdicts alone decide (int8 and full bf16 fail on the stand-in)."""
    model = write_fp32(tmp_path / "m.onnx", encoder_outputs=True)
    write_int8(tmp_path / "m.int8.onnx")
    choice = resolve_fast(model, capabilities=caps)
    assert load_contract().modes[choice.mode].passes and choice.mode not in ("onnx-int8", "openvino-bf16")
    # AVX2 (and VNNI, which keeps its order): int8 of the MLPs with 7-bit weights passes and is fastest,
    # but the file beside the model is the default recipe's, so measured-faster onnxruntime fp32 follows
    want = {AMX: "openvino-bf16-encoder", AVX2: "onnx-fp32", VNNI: "onnx-fp32"}[caps] if HAS_OV else "onnx-fp32"
    assert choice.mode == want
    skipped = dict(choice.skipped)
    if caps is AMX and HAS_OV:  # full bf16 comes first and fails; bf16-encoder passes before int8 is reached
        assert skipped == {"openvino-bf16": "fails the contract: real EPE +9.18% > 2%"}
    else:
        assert skipped["onnx-int8"] == "fails the contract: held-back EPE +6.70% > 2%"
        assert skipped["onnx-int8-rr"] == "fails the contract: held-back EPE +2.04% > 2%"
        assert skipped["onnx-int8-mlp-rr"] == ("m.int8.onnx is quantized dynamic/?/encoder, the contract measured "
                                               "dynamic/true/mlp")  # a default file records no reduce_range


@pytest.mark.parametrize("caps", [AVX2, VNNI], ids=["avx2", "vnni"])
def test_the_shipped_table_on_avx2_takes_the_mlp_int8_file(tmp_path, caps):
    """dtd-export --quantize int8 --int8-scope mlp --int8-reduce-range beside the model: fast runs it on
    onnxruntime (passes the contract, measured fastest on the AVX2 EPYC); the 7-bit encoder file fails."""
    model = write_fp32(tmp_path / "m.onnx", encoder_outputs=True)
    write_int8(tmp_path / "m.int8.onnx", scope="mlp", options={**DEFAULTS, "reduce_range": "true"})
    choice = resolve_fast(model, capabilities=caps)
    assert choice.mode == "onnx-int8-mlp-rr" and Path(choice.model).name == "m.int8.onnx" and choice.label == "onnx int8"
    assert load_contract().modes["onnx-int8-mlp-rr"].passes
    assert dict(choice.skipped) == {"onnx-int8-rr": "fails the contract: held-back EPE +2.04% > 2%",
                                    "onnx-int8": "fails the contract: held-back EPE +6.70% > 2%"}


SHIPPED_192 = Path(fast.DEFAULT_CONTRACT).with_name("fast_contract_192x320.json")


def test_a_table_is_shipped_at_192x320_and_each_verdict_follows_its_figures():
    """The 192x320 stand-in's table (2026-12-24): every measurement at 192x320, each verdict recomputed
    from its figures; the int8 verdicts that differ from the 96x160 table's, as measured."""
    t = load_contract(SHIPPED_192)
    assert t.input == "192x320" and fast.shipped_contracts()["192x320"].path == str(SHIPPED_192)
    raw = json.loads(SHIPPED_192.read_text())["modes"]
    for name, mode in t.modes.items():
        assert mode.passes == fast.judge(raw[name], list(t.task_sets), t.limits)[0], name
    small = load_contract()
    # held-back +8.86 % at 192x320 (+1.18 % at 96x160); the default int8 file: -0.04 % (+6.70 %)
    assert small.modes["onnx-int8-mlp-rr"].passes and not t.modes["onnx-int8-mlp-rr"].passes
    assert not small.modes["onnx-int8"].passes and t.modes["onnx-int8"].passes
    # not measured at 192x320 (no CPU with native bf16 was at hand): absent, so never chosen there
    assert not {"openvino-bf16", "openvino-bf16-encoder", "openvino-nncf-int8-bf16"} & set(t.modes)
    assert all(set(o.modes) <= set(t.modes) for o in t.speed_orders.values())


@pytest.mark.parametrize("caps", [AVX2, VNNI], ids=["avx2", "vnni"])
def test_a_192x320_model_takes_the_192x320_verdicts(tmp_path, caps, caplog):
    """A model of the deployed size: the 192x320 table decides, without the size warning. On AVX2 the
    default int8 file passes there and runs; the MLP-int8 file of the 96x160 choice fails there."""
    model = write_fp32(tmp_path / "m.onnx", encoder_outputs=True, height=192, width=320)
    write_int8(tmp_path / "m.int8.onnx", height=192, width=320)
    with caplog.at_level(logging.WARNING, logger="dtd_runtime"):
        choice = resolve_fast(model, capabilities=caps)
    assert choice.measured_input == "192x320" and not choice.size_note
    assert not [r for r in caplog.records if "no verdicts measured" in r.getMessage()]
    assert choice.mode == "onnx-int8" and Path(choice.model).name == "m.int8.onnx"
    assert dict(choice.skipped) == {"onnx-int8-rr": "fails the contract: held-back bad-3 +1.22 points > 0.5"}
    write_int8(tmp_path / "m.int8.onnx", height=192, width=320, scope="mlp", options={**DEFAULTS, "reduce_range": "true"})
    choice = resolve_fast(model, capabilities=caps)
    assert choice.mode == "onnx-fp32"
    assert dict(choice.skipped)["onnx-int8-mlp-rr"] == "fails the contract: held-back EPE +8.86% > 2%"


@pytest.mark.skipif(not HAS_OV, reason="the bf16 and NNCF modes run on OpenVINO")
def test_the_shipped_table_on_a_native_bf16_cpu_takes_the_nncf_file_with_bf16(tmp_path):
    """Class avx512-bf16: int8 + bf16 is measured fastest and passes; without the NNCF file full bf16 fails
    (real pairs) and bf16-encoder is chosen."""
    want_tool = load_contract().modes["openvino-nncf-int8-bf16"].quantization["tool"]
    model = write_fp32(tmp_path / "m.onnx", encoder_outputs=True)
    write_int8(tmp_path / "m.int8.onnx")
    assert resolve_fast(model, capabilities=ZEN4).mode == "openvino-bf16-encoder"
    write_nncf(tmp_path / "m.nncf_int8.onnx", tool=want_tool)
    choice = resolve_fast(model, capabilities=ZEN4)
    assert (choice.mode, choice.label, choice.order_class) == ("openvino-nncf-int8-bf16", "openvino int8+bf16", "avx512-bf16")
    assert choice.model == str(tmp_path / "m.nncf_int8.onnx") and choice.skipped == ()


@pytest.mark.parametrize("int8_kwargs,reason", [
    ({"mode": "static"}, "m.int8.onnx is quantized static/encoder, the contract measured dynamic/encoder"),
    ({"scope": "all"}, "m.int8.onnx is quantized dynamic/all, the contract measured dynamic/encoder"),
    ({"height": 96, "width": 160}, "m.int8.onnx is 96x160, the model 48x96"),
    ({"sha": "abc"}, "m.int8.onnx comes from other weights (source_sha256 differs)"),
])
def test_an_int8_file_that_is_not_what_the_contract_measured_is_skipped(tmp_path, contract, int8_kwargs, reason):
    from dtd_testing.onnx_models import contract_metadata, write_model

    model = write_model(tmp_path / "m.onnx", H, W, metadata=contract_metadata(
        H, W, **{"dtd.source_sha256": json.dumps({"head": "123"})}))
    write_int8(tmp_path / "m.int8.onnx", **({"sha": "123"} | int8_kwargs))
    choice = resolve_fast(model, contract=contract, capabilities=AVX2)
    assert choice.mode == "openvino-fp32" and dict(choice.skipped) == {"onnx-int8": reason}


RR_PC = {"reduce_range": "true", "per_channel": "true", "weight_type": "s8"}
DEFAULTS = {"reduce_range": "false", "per_channel": "false", "weight_type": "s8"}


@pytest.mark.parametrize("file_options,entry_options,reason", [
    # a file of before the options, and today's default file: today's entry takes both
    (None, {}, None),
    (DEFAULTS, {}, None),
    # an entry naming the options takes the file made with them only
    (RR_PC, RR_PC, None),
    (RR_PC, {"reduce_range": "true", "per_channel": "true"}, None),
    (RR_PC, {}, "m.int8.onnx is quantized dynamic/encoder/reduce_range=true/per_channel=true, the contract "
                "measured dynamic/encoder/reduce_range=false/per_channel=false"),
    ({**RR_PC, "per_channel": "false"}, RR_PC,
     "m.int8.onnx is quantized dynamic/encoder/true/false/s8, the contract measured dynamic/encoder/true/true/s8"),
    ({**DEFAULTS, "weight_type": "u8"}, {"reduce_range": "true"},
     "m.int8.onnx is quantized dynamic/encoder/false/weight_type=u8, the contract measured "
     "dynamic/encoder/true/weight_type=s8"),
    # an entry naming an option never takes a file that does not record it (written before the option)
    (None, RR_PC, "m.int8.onnx is quantized dynamic/encoder/?/?/?, the contract measured dynamic/encoder/true/true/s8"),
    (None, DEFAULTS, "m.int8.onnx is quantized dynamic/encoder/?/?/?, the contract measured "
                     "dynamic/encoder/false/false/s8"),
])
def test_an_int8_file_is_taken_by_the_entry_of_its_dynamic_options(tmp_path, file_options, entry_options, reason):
    """export.quantize's dynamic options (dtd.quantization_deviation's reduce_range, per_channel, weight_type):
    an entry takes the file made with the options it names and the defaults of those it does not name."""
    model = write_fp32(tmp_path / "m.onnx")
    write_int8(tmp_path / "m.int8.onnx", options=file_options)
    t = table()
    t["modes"]["onnx-int8"]["quantization"].update(entry_options)
    choice = resolve_fast(model, contract=parse_contract_table(t), capabilities=AVX2)
    assert (choice.mode, dict(choice.skipped).get("onnx-int8")) == (("onnx-int8", None) if reason is None else
                                                                  ("openvino-fp32" if HAS_OV else "onnx-fp32", reason))


@pytest.mark.parametrize("tool,want,reason", [
    ("nncf 3.4.0 post-training quantization", "openvino-nncf-int8", None),
    ("other-quantizer 1.0", "onnx-int8", "m.nncf_int8.onnx is quantized static/other-quantizer, the contract "
                                         "measured static/nncf"),
])
def test_the_nncf_file_beside_the_model(tmp_path, tool, want, reason):
    model = write_fp32(tmp_path / "m.onnx")
    write_int8(tmp_path / "m.int8.onnx")
    write_nncf(tmp_path / "m.nncf_int8.onnx", tool=tool)
    t = table()
    t["speed_order"]["avx2"]["order"].insert(0, "openvino-nncf-int8")
    choice = resolve_fast(model, contract=parse_contract_table(t), capabilities=AVX2)
    assert choice.mode == want and dict(choice.skipped).get("openvino-nncf-int8") == reason
    assert choice.model == str(tmp_path / ("m.nncf_int8.onnx" if reason is None else "m.int8.onnx"))
    assert fast.int8_path(model, "nncf-int8") == tmp_path / "m.nncf_int8.onnx"


def test_an_nncf_file_of_another_recipe_is_skipped_naming_both_recipes(tmp_path):
    """The shipped contract names the whole NNCF tool line (attention form included): a file made with
    the older --attention mha is skipped, and the reason shows both lines in full."""
    want_tool = load_contract().modes["openvino-nncf-int8-bf16"].quantization["tool"]
    assert want_tool.endswith(", attention matmul")
    old_tool = want_tool.removesuffix(", attention matmul")
    model = write_fp32(tmp_path / "m.onnx", encoder_outputs=True)
    write_nncf(tmp_path / "m.nncf_int8.onnx", tool=old_tool)
    choice = resolve_fast(model, capabilities=ZEN4)
    assert choice.mode == "openvino-bf16-encoder"
    assert dict(choice.skipped)["openvino-nncf-int8-bf16"] == (
        f"m.nncf_int8.onnx is quantized static/{old_tool}, the contract measured static/{want_tool}")


@pytest.mark.parametrize("caps", [AMX, AVX2], ids=["amx", "avx2"])
def test_nncf_int8_with_bf16_for_the_rest(tmp_path, caps):
    """The NNCF file on OpenVINO with the bf16 hint: chosen first where the CPU has native bf16, labelled
    int8+bf16; skipped for want of native bf16 elsewhere."""
    model = write_fp32(tmp_path / "m.onnx")
    write_int8(tmp_path / "m.int8.onnx")
    write_nncf(tmp_path / "m.nncf_int8.onnx")
    t = table()
    t["modes"]["openvino-nncf-int8-bf16"] = {**t["modes"]["openvino-nncf-int8"], "precision": "bf16",
                                             "needs": ["native_bf16"]}
    for cls in ("amx", "avx2"):
        t["speed_order"][cls]["order"].insert(0, "openvino-nncf-int8-bf16")
    choice = resolve_fast(model, contract=parse_contract_table(t), capabilities=caps)
    if caps is AMX:
        assert (choice.mode, choice.backend, choice.precision, choice.label) == (
            "openvino-nncf-int8-bf16", "openvino", "bf16", "openvino int8+bf16")
        assert choice.model == str(tmp_path / "m.nncf_int8.onnx") and choice.skipped == ()
    else:
        assert choice.mode == "onnx-int8"
        assert dict(choice.skipped)["openvino-nncf-int8-bf16"].startswith("no native bf16")


def test_an_int8_model_runs_itself_and_no_fp32_mode(tmp_path, contract):
    model = write_int8(tmp_path / "q.onnx")
    choice = resolve_fast(model, contract=contract, capabilities=AVX2)
    assert (choice.mode, choice.model, choice.label) == ("onnx-int8", str(model), "onnx int8")
    with pytest.raises(UsageError, match=r"openvino-fp32: needs the fp32 model \(q.onnx is int8\)"):
        resolve_fast(model, backend="openvino", contract=contract, capabilities=AVX2)


def test_without_openvino(tmp_path, contract, monkeypatch):
    monkeypatch.setattr(backends, "available_backends", lambda: ("onnx", "sgm"))
    choice = resolve_fast(write_fp32(tmp_path / "m.onnx"), contract=contract, capabilities=AVX2)
    assert choice.mode == "onnx-fp32"
    assert dict(choice.skipped)["openvino-fp32"] == "backend openvino not installed"


def test_nothing_runs_is_a_usage_error_listing_why(tmp_path, contract, monkeypatch):
    monkeypatch.setattr(backends, "available_backends", lambda: ("onnx", "sgm"))
    with pytest.raises(UsageError, match=r"no mode of the avx2 speed order .* passes the contract and runs here: "
                                         r"onnx-int8: not backend openvino; openvino-fp32: backend openvino not installed"):
        resolve_fast(write_fp32(tmp_path / "m.onnx"), backend="openvino", contract=contract, capabilities=AVX2)


@pytest.mark.parametrize("model,error,match", [
    ("missing.onnx", ModelError, "no such file"), (None, UsageError, "needs a model path"),
])
def test_resolver_refuses_bad_models(tmp_path, model, error, match):
    with pytest.raises(error, match=match):
        resolve_fast(None if model is None else tmp_path / model, capabilities=AVX2)


# ------------------------------------------------------------------ StereoDepth

@pytest.mark.parametrize("caps,want", [(AVX2, "no native bf16"), (AMX, "faster modes skipped: openvino-bf16: fails")],
                         ids=["avx2", "amx"])
def test_one_info_line_says_what_and_why(tmp_path, contract, monkeypatch, caplog, caps, want):
    monkeypatch.setattr(capabilities, "cpu_capabilities", lambda: caps)
    model = write_fp32(tmp_path / "m.onnx")
    write_int8(tmp_path / "m.int8.onnx")
    with caplog.at_level(logging.INFO, logger="dtd_runtime"):
        engine = StereoDepth(model, precision="fast", fast_contract=contract)
    lines = [r for r in caplog.records if r.name == "dtd_runtime.fast.resolve"]
    assert len(lines) == 1 and lines[0].levelno == logging.INFO
    msg = lines[0].getMessage()
    assert msg.startswith("precision=fast: fast = onnx int8 on m.int8.onnx (mode onnx-int8; CPU ") and want in msg
    assert "contract: held-back EPE +0.05%, bad-3 +0.05 points" in msg
    assert (engine.backend, engine.precision, engine.fast_choice.mode) == ("onnx", "int8", "onnx-int8")


def test_the_choice_is_recorded_read_only(tmp_path, contract):
    model = write_fp32(tmp_path / "m.onnx")
    engine = StereoDepth(model, precision="fast", fast_contract=contract)
    choice = engine.fast_choice
    assert choice is not None and choice.requested_model == str(model)
    with pytest.raises(dataclasses.FrozenInstanceError):
        choice.mode = "onnx-fp32"
    with pytest.raises(AttributeError):
        engine.fast_choice = None
    d = choice.to_dict()
    assert json.loads(json.dumps(d)) == d and d["mode"] == choice.mode and d["limits"] == fast.DEFAULT_LIMITS
    assert StereoDepth(model).fast_choice is None


def test_fast_runs_what_the_explicit_configuration_runs(tmp_path, contract):
    """On this machine's own capabilities: the chosen configuration, asked for explicitly, gives the same output."""
    model = write_fp32(tmp_path / "m.onnx")
    write_int8(tmp_path / "m.int8.onnx")
    engine = StereoDepth(model, precision="fast", fast_contract=contract)
    c = engine.fast_choice
    t = load_contract(contract)
    order = t.order_for(capabilities.cpu_capabilities().cpu_class)[1].modes
    assert t.modes[c.mode].passes and [m for m, _ in c.skipped] == list(order[:order.index(c.mode)])
    explicit = StereoDepth(c.model, backend=c.backend, precision=c.precision)
    left, right = _pair()
    np.testing.assert_array_equal(engine.predict(left, right).disparity, explicit.predict(left, right).disparity)


@pytest.mark.parametrize("kwargs,match", [
    ({"backend": "sgm"}, "backend 'sgm' runs none"),
    ({"providers": ["cpu"]}, "chooses among CPU configurations"),
    ({"precision": "fp32", "fast_contract": "c.json"}, "fast_contract goes with precision='fast'"),
])
def test_stereo_depth_refuses(tmp_path, kwargs, match):
    kwargs = {"precision": "fast", **kwargs}
    model = None if kwargs.get("backend") == "sgm" else write_fp32(tmp_path / "m.onnx")
    with pytest.raises(UsageError, match=match):
        StereoDepth(model, **kwargs)


# ------------------------------------------------------------------ determinism, per mode

def _forced(mode: str) -> dict:
    """A table whose every order is ``[mode, "onnx-fp32"]`` and where ``mode`` passes (full bf16 too, for
    this test only): resolving picks ``mode`` wherever it runs."""
    t = table()
    if not t["modes"][mode].get("reference"):
        t["modes"][mode]["task"] = table()["modes"]["openvino-fp32"]["task"]
    t["speed_order"] = {"default": {"order": list(dict.fromkeys([mode, "onnx-fp32"])), "basis": "assumed"}}
    return t


@pytest.mark.parametrize("mode", list(table()["modes"]))
def test_each_mode_is_deterministic_across_calls_and_threads(tmp_path, monkeypatch, mode):
    spec = table()["modes"][mode]
    model = write_fp32(tmp_path / "m.onnx", encoder_outputs=True)
    write_int8(tmp_path / "m.int8.onnx")
    write_nncf(tmp_path / "m.nncf_int8.onnx")
    needs_bf16 = "native_bf16" in spec.get("needs", [])
    if needs_bf16:  # claim native bf16 so the resolver picks the mode; the backend then asks OpenVINO itself
        monkeypatch.setattr(capabilities, "cpu_capabilities", lambda: AMX)
    if spec["backend"] == "openvino" and not HAS_OV:
        with pytest.raises(UsageError, match="no mode .* runs here|openvino"):
            StereoDepth(model, precision="fast", fast_contract=write_table(tmp_path / "c.json", _forced(mode)))
        return
    contract = write_table(tmp_path / "c.json", _forced(mode))
    if needs_bf16 and not capabilities._query().native_bf16:  # this CPU: the bf16 modes are refused, not emulated
        with pytest.raises(UsageError, match="this CPU has no native bf16"):
            StereoDepth(model, precision="fast", fast_contract=contract)
        return
    engine = StereoDepth(model, precision="fast", fast_contract=contract, threads=1)
    assert engine.fast_choice.mode == mode
    left, right = _pair(1)
    first = engine.predict(left, right)
    again = engine.predict(left, right)
    np.testing.assert_array_equal(first.disparity, again.disparity)
    np.testing.assert_array_equal(first.mask, again.mask)
    results, errors = [], []

    def worker():
        try:
            for _ in range(3):
                results.append(engine.predict(left, right).disparity)
        except Exception as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(results) == 6
    for d in results:
        np.testing.assert_array_equal(d, first.disparity)
    # the int8 file answers with its own scale (11 vs 10): the file the mode names is the one that ran
    expected = np.abs(left.astype(np.float32) - right.astype(np.float32)).mean(axis=2) / 255
    scale = {"int8": 11.0, "nncf-int8": 12.0}.get(spec["model_file"], 10.0)
    valid = first.mask
    np.testing.assert_allclose(first.disparity[valid], (scale * expected)[valid], rtol=1e-2, atol=1e-2)


@pytest.mark.parametrize("mode", ["onnx-int8", "openvino-fp32", "onnx-fp32"])
def test_cache_dir_reaches_the_chosen_backend(tmp_path, mode):
    model = write_fp32(tmp_path / "m.onnx")
    write_int8(tmp_path / "m.int8.onnx")
    contract = write_table(tmp_path / "c.json", _forced(mode))
    first = StereoDepth(model, precision="fast", fast_contract=contract, cache_dir=tmp_path / "cache")
    again = StereoDepth(model, precision="fast", fast_contract=contract, cache_dir=tmp_path / "cache")
    assert first.fast_choice.mode == again.fast_choice.mode == mode
    assert first.network.cache_entry and str(tmp_path / "cache") in first.network.cache_entry
    assert not first.network.cache_hit and (again.network.cache_hit or mode.startswith("openvino"))
    left, right = _pair(2)
    np.testing.assert_array_equal(first.predict(left, right).disparity, again.predict(left, right).disparity)
    assert StereoDepth(model, precision="fast", fast_contract=contract).network.cache_entry == ""


def test_fast_imports_no_torch(tmp_path):
    import subprocess
    import sys

    model = write_fp32(tmp_path / "m.onnx")
    code = ("import sys; sys.modules['torch'] = None\n"
            "from dtd_runtime.stereo import StereoDepth\n"
            "e = StereoDepth(sys.argv[1], precision='fast')\n"
            "assert e.fast_choice is not None and 'torch' not in [m for m in sys.modules if sys.modules[m]]\n"
            "print(e.fast_choice.mode)")
    proc = subprocess.run([sys.executable, "-c", code, str(model)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == resolve_fast(model).mode


# ------------------------------------------------------------------ one table per input size

def test_a_table_holds_one_input_size():
    t = table()
    t["measurements"]["m2"] = {**t["measurements"]["m1"], "input": "192x320"}
    t["modes"]["openvino-fp32"]["measurement"] = "m2"
    with pytest.raises(FastContractError, match=r"measured at several input sizes \(192x320, 48x96\)"):
        parse_contract_table(t, "c.json")
    assert parse_contract_table(table()).input == "48x96"


def test_fast_takes_the_verdicts_of_the_models_own_input_size(tmp_path, caplog):
    """Two tables, 48x96 and 96x160, that disagree on onnx-int8: the model's size decides; with only the other
    size's table, it decides with one warning naming both sizes."""
    model = write_fp32(tmp_path / "m.onnx")  # 48x96
    write_int8(tmp_path / "m.int8.onnx")
    own = table()
    other = table()
    other["measurements"]["m1"]["input"] = "96x160"
    other["modes"]["onnx-int8"]["task"]["held-back"]["epe_relative"] = 0.05  # fails at the other size
    own_t, other_t = parse_contract_table(own, "own.json"), parse_contract_table(other, "other.json")
    with caplog.at_level("WARNING", logger="dtd_runtime.fast.resolve"):
        assert fast.contract_for("48x96", None)[0].input in {t.input for t in fast.shipped_contracts().values()}
        caplog.clear()
        choice = resolve_fast(model, contract=own_t, capabilities=AVX2)
    assert choice.mode == "onnx-int8" and choice.measured_input == "48x96" and not choice.size_note
    assert not [r for r in caplog.records if r.levelname == "WARNING"]
    with caplog.at_level("WARNING", logger="dtd_runtime.fast.resolve"):
        choice = resolve_fast(model, contract=other_t, capabilities=AVX2)
    assert choice.mode == "openvino-fp32" if HAS_OV else "onnx-fp32"
    assert choice.measured_input == "96x160" and "48x96" in choice.size_note and "96x160" in choice.size_note
    (warning,) = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert "no verdicts measured at the model's input 48x96: those measured at 96x160 decide" in warning
    assert choice.size_note in choice.summary()


def test_the_nearest_size_decides_in_scale(monkeypatch):
    """Without the model's size among the package's tables, the nearest in scale (log of the pixel ratio) decides."""
    tables = {size: parse_contract_table(table(measurements={"m1": {"input": size}}), f"{size}.json")
              for size in ("96x160", "192x320", "384x640")}
    monkeypatch.setattr(fast.resolve, "shipped_contracts", lambda: tables)
    for size, want, note in (("192x320", "192x320", False), ("120x200", "96x160", True), ("160x256", "192x320", True),
                             ("48x80", "96x160", True), ("300x500", "384x640", True)):
        picked, size_note = fast.contract_for(size)
        assert (picked.input, bool(size_note)) == (want, note), size
