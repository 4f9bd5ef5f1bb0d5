"""Fixtures of the fast-mode tests: simulated CPUs, tiny model files (fp32, int8 beside it, encoder
outputs named) and contract tables the tests own (so their expectations do not move with the
shipped table's measurements)."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

from dtd_runtime.backends.capabilities import CpuCapabilities
from dtd_runtime.model.contract import ENCODER_OUTPUTS, KEY_PRECISION, KEY_QUANT_DEVIATION
from dtd_testing.onnx_models import build_model, contract_metadata, onnx, write_model

#: an Intel Xeon with AMX as last session's machine reported it
AMX = CpuCapabilities("Intel Xeon (simulated)", frozenset({"amx_bf16", "amx_int8", "avx512_bf16", "avx512_vnni",
                                                           "avx512f", "avx2", "fma"}),
                      ("FP32", "BF16", "INT8", "BIN", "EXPORT_IMPORT"))
#: an AVX2-only CPU (this session's AMD EPYC)
AVX2 = CpuCapabilities("AMD EPYC (simulated)", frozenset({"avx2", "fma"}), ("FP32", "INT8", "BIN", "EXPORT_IMPORT"))
#: a Zen 4 AMD EPYC (2026-12-21): native bf16 and VNNI, no AMX (class avx512-bf16)
ZEN4 = CpuCapabilities("AMD EPYC Zen 4 (simulated)", frozenset({"avx512_bf16", "avx512_vnni", "avx512f", "avx2", "fma"}),
                       ("FP32", "BF16", "INT8"))
#: VNNI without bf16, OpenVINO not installed
VNNI = CpuCapabilities("Intel Core (simulated)", frozenset({"avx_vnni", "avx2", "fma"}), None)
H, W = 48, 96


def write_fp32(path: Path, *, encoder_outputs: bool = False, scale: float = 10.0, height: int = H,
               width: int = W) -> Path:
    """The tiny absdiff model (``height`` x ``width``, the input size its metadata records);
    ``encoder_outputs``: nodes named like dtd-export's encoder features."""
    model = build_model(height, width, scale=scale)
    if encoder_outputs:  # live Identity nodes producing encoder_coarse / encoder_fine, read by the rest
        # (dangling ones would be dropped as dead code by OpenVINO's reader, and bf16-encoder's
        # split finds no such tensor: seen on the first CPU with native bf16 that ran this)
        coarse, fine = ENCODER_OUTPUTS
        for node in model.graph.node:
            if node.op_type == "Abs" and list(node.input) == ["diff"]:
                node.input[0] = fine
        model.graph.node.insert(1, onnx.helper.make_node("Identity", [coarse], [fine]))  # after Sub: topological
        model.graph.node.insert(1, onnx.helper.make_node("Identity", ["diff"], [coarse]))
        onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def write_int8(path: Path, *, mode: str = "dynamic", scope: str = "encoder", height: int = H, width: int = W,
               sha: str | None = None, scale: float = 11.0, options: dict[str, str] | None = None) -> Path:
    """A tiny file with int8 metadata, as ``dtd-export --quantize int8`` labels its output (scale 11: it
    answers differently from the fp32 file, so a test sees which one ran); ``options``: the dynamic
    options it records (export.quantize.DynamicOptions.metadata(); default: none, a file of before them)."""
    over: dict[str, Any] = {KEY_PRECISION: "int8", KEY_QUANT_DEVIATION: json.dumps(
        {"mode": f"{mode}: encoder weight MatMuls u8s8", "scope": scope, "mean_abs_px": 0.02, **(options or {})})}
    return _write_int8(path, over, height, width, sha, scale)


def write_nncf(path: Path, *, tool: str = "nncf 3.4.0 post-training quantization", scale: float = 12.0) -> Path:
    """A tiny file labelled as export.nncf_quantize labels its output (scale 12)."""
    over: dict[str, Any] = {KEY_PRECISION: "int8", KEY_QUANT_DEVIATION: json.dumps(
        {"mode": "static: NNCF QDQ (OpenVINO int8)", "tool": tool, "calibration_pairs": 8})}
    return _write_int8(path, over, H, W, None, scale)


def _write_int8(path: Path, over: dict, height: int, width: int, sha: str | None, scale: float) -> Path:
    if sha is not None:
        over["dtd.source_sha256"] = json.dumps({"head": sha})
    return write_model(path, height, width, scale=scale, metadata=contract_metadata(height, width, **over))


def _figures(epe: float, bad3: float) -> dict:
    return {"epe_px": 3.6 * (1 + epe), "bad3_pct": 34.7 + bad3, "epe_relative": epe, "bad3_points": bad3}


MODES = {
    "onnx-fp32": {"backend": "onnx", "precision": "fp32", "model_file": "fp32", "reference": True,
                  "task": {"held-back": {"epe_px": 3.6, "bad3_pct": 34.7}, "real": {"epe_px": 17.6, "bad3_pct": 92.0}}},
    "onnx-int8": {"backend": "onnx", "precision": "fp32", "model_file": "int8",
                  "quantization": {"mode": "dynamic", "scope": "encoder"}, "deviation_px": 0.025,
                  "task": {"held-back": _figures(0.0005, 0.05), "real": _figures(-0.0002, -0.01)}},
    "openvino-fp32": {"backend": "openvino", "precision": "fp32", "model_file": "fp32", "deviation_px": 0.0002,
                      "task": {"held-back": _figures(0.0, 0.0), "real": _figures(0.0, 0.0)}},
    "openvino-bf16-encoder": {"backend": "openvino", "precision": "bf16-encoder", "model_file": "fp32",
                              "needs": ["native_bf16", "encoder_outputs"], "deviation_px": 0.0065,
                              "task": {"held-back": _figures(0.0001, 0.0), "real": _figures(0.0002, 0.02)}},
    "openvino-nncf-int8": {"backend": "openvino", "precision": "fp32", "model_file": "nncf-int8",
                           "quantization": {"mode": "static", "tool": "nncf"}, "deviation_px": 0.03,
                           "task": {"held-back": _figures(0.001, 0.1), "real": _figures(0.001, 0.0)}},
    "openvino-bf16": {"backend": "openvino", "precision": "bf16", "model_file": "fp32", "needs": ["native_bf16"],
                      "deviation_px": 0.67, "task": {"held-back": _figures(0.021, 1.59), "real": _figures(0.008, -1.69)}},
}
ORDERS = {
    "amx": {"order": ["openvino-bf16", "openvino-bf16-encoder", "onnx-int8", "openvino-fp32", "onnx-fp32"],
            "basis": "measured", "source": "test"},
    "avx2": {"order": ["onnx-int8", "openvino-fp32", "onnx-fp32"], "basis": "measured", "source": "test"},
    "default": {"order": ["openvino-fp32", "onnx-int8", "onnx-fp32"], "basis": "assumed", "source": "test"},
}


def table(**changes: Any) -> dict:
    """A valid contract table (the issue's limits, two task sets); ``changes``: top-level keys replaced."""
    t = {"format": "dtd-fast-contract", "version": 1, "limits": {"epe_relative_max": 0.02, "bad3_points_max": 0.5},
         "task_sets": {"held-back": "test held-back set", "real": "test real pairs"},
         "measurements": {"m1": {"weights": "standin (test)", "input": "48x96", "machine": "test", "date": "2026-12-17"}},
         "modes": {name: {**copy.deepcopy(m), "measurement": "m1"} for name, m in MODES.items()},
         "speed_order": copy.deepcopy(ORDERS)}
    t.update(changes)
    return t


def write_table(path: Path, t: dict | None = None) -> Path:
    path.write_text(json.dumps(table() if t is None else t))
    return path
