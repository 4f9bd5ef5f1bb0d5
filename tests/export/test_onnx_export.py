"""ONNX export: parity with torch, end to end against the authors' recorded output, contract, CLI, int8.

Full-size tests use the reference fixtures (../shared/reference) and share one export per
normalisation variant (module-scoped fixtures; the ImageNet variant is ``slow``); the rest run
on ``DTDConfig.tiny()`` models.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from datetime import datetime
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

import export
from dtd_runtime import __version__
from dtd_runtime.backends.capabilities import cpu_capabilities
from dtd_runtime.model.contract import INPUT_NAMES, OUTPUT_NAMES, parse_contract
from dtd_runtime.errors import ModelError, OutputError, UsageError
from export.checkpoints import sha256_file
from export.cli import main as cli_main
from export.config import DTDConfig
from export.onnx_export import compare_with_torch, export_onnx, ort_session, read_metadata, run_session
from export.quantize import measure_deviation, quantize_int8, quantized_ops, synthetic_pairs
from dtd_testing.onnx_tiny import export_tiny_model, save_tiny_checkpoint, tiny_model

PAIRS = (0, 1)
DINO = "dino_vits8_random_fp16.pth"
HEAD = "dtd_head_random.pth"
# onnxruntime vs the authors' recorded disp_final, max abs in reference units (x 2.4576 = px at
# 320 wide). Measured worst (pair 0 / pair 1): test.py variant 8.25e-5 / 8.20e-5, ImageNet
# variant 2.14e-4 / 1.11e-4; each tolerance is ~2.4x its variant's worst. The tanh GELU in one
# encoder block moves pair 0 by 6.9e-4 (test_tanh_gelu_fails_the_end_to_end_check).
END_TO_END_TOL = {"": 2e-4, "_imnet": 5e-4}


# ---- full-size fixtures ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def reference(reference_dir):
    return np.load(reference_dir / "dtd_reference.npz")


def _export_full(reference_dir, folder: Path, normalization: str):
    loaded = export.load_model(reference_dir / DINO, reference_dir / HEAD,
                               config=DTDConfig(normalization=normalization))
    path = folder / f"dtd_{normalization}.onnx"
    report = export_onnx(loaded, path, height=192, width=320)
    return loaded, path, report


@pytest.fixture(scope="module")
def full_none(reference_dir, reference, tmp_path_factory):
    """authors' test.py variant: export once, torch vs onnxruntime on both recorded pairs."""
    loaded, path, report = _export_full(reference_dir, tmp_path_factory.mktemp("full"), "none")
    session = ort_session(path)
    parity = {i: compare_with_torch(loaded, session, reference[f"input_left_{i}"], reference[f"input_right_{i}"])
              for i in PAIRS}
    return {"loaded": loaded, "path": path, "report": report, "parity": parity}


@pytest.fixture(scope="module")
def full_imnet(reference_dir, reference, tmp_path_factory):
    """train.py variant (ImageNet normalisation inside the graph): export, onnxruntime only."""
    loaded, path, report = _export_full(reference_dir, tmp_path_factory.mktemp("full_imnet"), "imagenet")
    session = ort_session(path)
    outputs = {i: run_session(session, reference[f"input_left_{i}"], reference[f"input_right_{i}"]) for i in PAIRS}
    return {"loaded": loaded, "path": path, "outputs": outputs}


@pytest.mark.parametrize("i", PAIRS)
def test_parity_with_torch_eval(full_none, i):
    parity = full_none["parity"][i]
    assert parity.max_abs_disparity_px <= 1e-3, parity
    assert parity.mask_disagreement <= 1e-3, parity
    assert parity.ok()


@pytest.mark.parametrize("i", PAIRS)
def test_openvino_runs_the_same_file_within_1e3_px(full_none, reference, i):
    """The default export (MultiHeadAttention, BiasGelu) on OpenVINO fp32 matches onnxruntime; bf16 really differs."""
    pytest.importorskip("openvino")
    from dtd_runtime.backends.openvino import OpenVinoBackend

    feeds = {"left": reference[f"input_left_{i}"], "right": reference[f"input_right_{i}"]}
    ort_disp, ort_mask = ort_session(full_none["path"]).run(list(OUTPUT_NAMES), feeds)
    ov_disp, ov_mask = OpenVinoBackend(full_none["path"]).run_graph(feeds)
    assert np.abs(ov_disp - ort_disp).max() <= 1e-3
    assert (ov_mask != ort_mask).mean() <= 1e-3
    import openvino

    from dtd_runtime.backends.openvino import native_bf16

    for precision in ("bf16", "bf16-encoder"):
        if native_bf16(openvino.Core()):
            bf16_disp, _ = OpenVinoBackend(full_none["path"], precision=precision).run_graph(feeds)
            assert np.isfinite(bf16_disp).all() and np.abs(bf16_disp - ort_disp).mean() > 1e-3, precision
        else:  # refused, not run at f32 under a bf16 name
            with pytest.raises(UsageError, match=f"precision='{precision}': this CPU has no native bf16"):
                OpenVinoBackend(full_none["path"], precision=precision)


def test_encoder_outputs_are_named_and_split_exactly(tiny_onnx, monkeypatch):
    """dtd-export names the encoder/head boundary; OpenVINO's split there is the same maths."""
    from dtd_runtime.model.contract import ENCODER_OUTPUTS

    model = onnx.load(str(tiny_onnx))
    shapes = {vi.name: [d.dim_value for d in vi.type.tensor_type.shape.dim] for vi in model.graph.value_info}
    coarse, fine = (shapes[n] for n in ENCODER_OUTPUTS)
    assert coarse[:2] == fine[:2] and coarse[2] * coarse[3] < fine[2] * fine[3]
    consumers = [n for n in model.graph.node if set(n.input) & set(ENCODER_OUTPUTS)]
    assert consumers and all("'net.encoder'" not in str(n.metadata_props) for n in consumers)
    pytest.importorskip("openvino")
    from dtd_runtime.backends import openvino as openvino_backend

    left, right = (t.numpy() for t in _pair())
    feeds = {"left": left, "right": right}
    whole = openvino_backend.OpenVinoBackend(tiny_onnx).run_graph(feeds)
    monkeypatch.setitem(openvino_backend.PRECISION_HINTS, "fp32-split", ("f32", "f32"))
    split = openvino_backend.OpenVinoBackend(tiny_onnx, precision="fp32-split")
    assert split.head is not None
    for a, b in zip(split.run_graph(feeds), whole):
        np.testing.assert_array_equal(a, b)


def _end_to_end_error(disparity: np.ndarray, reference, name: str) -> float:
    """Max abs difference of a [1, 1, 192, 320] disparity (input px) from a recorded one (reference units)."""
    units = disparity[:, 0] / DTDConfig().px_per_unit(320)
    return float(np.abs(units - reference[name]).max())


@pytest.mark.parametrize("i", PAIRS)
def test_end_to_end_matches_authors_test_py(full_none, reference, i):
    err = _end_to_end_error(full_none["parity"][i].onnx_outputs["disparity"], reference, f"disp_final_{i}")
    assert err <= END_TO_END_TOL[""], f"pair {i}: max diff {err:.3g} reference units"
    mask = full_none["parity"][i].onnx_outputs["mask"]
    expected = np.repeat(np.repeat(reference[f"mask_fine_{i}"], 4, axis=2), 4, axis=3)
    assert np.mean(mask != expected) <= 1e-3


def test_tanh_gelu_fails_the_end_to_end_check(full_none, reference):
    """The end-to-end tolerance is tight enough to see the tanh approximation of a single GELU."""
    model = onnx.load(str(full_none["path"]))
    gelu = next(n for n in model.graph.node if n.op_type == "BiasGelu")  # the first encoder block's MLP
    gelu.op_type = "FastGelu"  # com.microsoft, same inputs (x, bias): the tanh approximation
    out = run_session(ort_session(model.SerializeToString()), reference["input_left_0"], reference["input_right_0"])
    assert _end_to_end_error(out["disparity"], reference, "disp_final_0") > END_TO_END_TOL[""]


@pytest.mark.slow  # a second full-size export (~25 s) + two onnxruntime runs; the default run has test.py's
@pytest.mark.parametrize("i", PAIRS)
def test_end_to_end_matches_authors_train_py_normalisation(full_imnet, reference, i):
    err = _end_to_end_error(full_imnet["outputs"][i]["disparity"], reference, f"disp_final_imnet_{i}")
    assert err <= END_TO_END_TOL["_imnet"], f"pair {i}: max diff {err:.3g} reference units"
    # the normalisation really is in the graph: the two variants differ on the same inputs
    assert float(np.abs(reference[f"disp_final_imnet_{i}"] - reference[f"disp_final_{i}"]).max()) > 1e-2


def test_full_metadata_contract(full_none, reference_dir):
    meta = read_metadata(full_none["path"])
    c = parse_contract(meta, source="full")
    # the fixture head is in the authors' flat layout, which cannot say whether it is trained
    assert (c.input_height, c.input_width, c.precision, c.weights) == (192, 320, "fp32", "unknown")
    assert c.zeta == pytest.approx(0.2) and c.package_version == __version__
    assert c.config == json.loads(DTDConfig().to_json())
    assert c.source_sha256 == {DINO: sha256_file(reference_dir / DINO), HEAD: sha256_file(reference_dir / HEAD)}
    assert datetime.fromisoformat(c.export_date).tzinfo is not None
    assert full_none["report"].size_bytes == full_none["path"].stat().st_size


def test_full_graph_checker_signature_constants(full_none):
    model = onnx.load(str(full_none["path"]))
    onnx.checker.check_model(model, full_check=True)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    sig = [(v.name, [d.dim_value for d in v.type.tensor_type.shape.dim]) for v in model.graph.input]
    assert sig == [("left", [1, 3, 192, 320]), ("right", [1, 3, 192, 320])]
    sig = [(v.name, [d.dim_value for d in v.type.tensor_type.shape.dim]) for v in model.graph.output]
    assert sig == [("disparity", [1, 1, 192, 320]), ("mask", [1, 1, 192, 320])]
    # the positional embedding is baked: no cubic Resize; one file, no external data
    modes = [a.s for n in model.graph.node if n.op_type == "Resize" for a in n.attribute if a.name == "mode"]
    assert b"cubic" not in modes
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    # constant folding: no Transpose of a weight left, no Sin/Cos of the encodings
    inits = {t.name for t in model.graph.initializer}
    assert not [n for n in model.graph.node if n.op_type == "Transpose" and n.input[0] in inits]
    assert not [n for n in model.graph.node if n.op_type in ("Sin", "Cos")]


NO_TORCH = textwrap.dedent("""
    import sys
    sys.modules["torch"] = None  # any "import torch" now raises ImportError
    import numpy as np
    import onnxruntime as ort
    from dtd_runtime.model.contract import parse_contract
    for path in sys.argv[1:]:
        s = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        c = parse_contract(s.get_modelmeta().custom_metadata_map, source=path)
        assert [i.name for i in s.get_inputs()] == ["left", "right"]
        assert [o.name for o in s.get_outputs()] == ["disparity", "mask"]
    x = np.full((1, 3, c.input_height, c.input_width), 0.5, np.float32)
    d, m = s.run(None, {"left": x, "right": x})  # the last (tiny) model
    assert d.shape == m.shape == (1, 1, c.input_height, c.input_width) and np.isfinite(d).all()
    assert not [k for k, v in sys.modules.items() if k.split(".")[0] == "torch" and v is not None]
    print("ok")
""")


def test_loads_and_runs_without_torch(full_none, tiny_onnx):
    proc = subprocess.run([sys.executable, "-c", NO_TORCH, str(full_none["path"]), str(tiny_onnx)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "ok"


# ---- tiny models ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_onnx(tmp_path_factory):
    return export_tiny_model(tmp_path_factory.mktemp("tiny"))


def _pair(h=64, w=96, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, h, w, generator=g), torch.rand(1, 3, h, w, generator=g)


def test_tiny_parity_and_contract(tiny_onnx):
    parity = compare_with_torch(tiny_model(), tiny_onnx, *_pair())
    assert parity.ok(), parity
    c = parse_contract(read_metadata(tiny_onnx))
    assert (c.weights, c.precision, c.input_height, c.input_width) == ("random", "fp32", 64, 96)
    assert c.config == json.loads(DTDConfig.tiny().to_json())


def test_export_leaves_the_model_as_it_was(tmp_path):
    model = tiny_model().train()
    export_onnx(model, tmp_path / "m.onnx", height=96, width=128, weights="random")
    assert model.training and model.encoder.baked_pos_embed.numel() == 0
    c = parse_contract(read_metadata(tmp_path / "m.onnx"))
    assert (c.input_height, c.input_width) == (96, 128)


@pytest.mark.parametrize("kwargs,error,match", [
    ({"height": 100}, UsageError, "multiples of 32"),
    ({"width": 90}, UsageError, "multiples of 32"),
    ({"opset": 16}, UsageError, "opset >= 18"),
    ({"weights": None}, UsageError, "weights must be given"),
    ({"weights": "pretrained"}, UsageError, "expected one of 'trained', 'standin', 'random', 'unknown'"),
])
def test_export_bad_arguments(tmp_path, kwargs, error, match):
    args = {"weights": "random", **kwargs}
    with pytest.raises(error, match=match):
        export_onnx(tiny_model(), tmp_path / "m.onnx", **args)
    assert list(tmp_path.iterdir()) == []


def test_export_missing_folder_fails_before_tracing(tmp_path):
    with pytest.raises(OutputError, match="does not exist"):
        export_onnx(tiny_model(), tmp_path / "nope" / "m.onnx", weights="random")


def test_loaded_model_weights_cannot_be_misreported(tmp_path):
    loaded = export.LoadedModel(model=tiny_model(), config=DTDConfig.tiny(), weights="random")
    with pytest.raises(UsageError, match="contradicts"):
        export_onnx(loaded, tmp_path / "m.onnx", weights="trained")


# ---- int8 -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_int8(tiny_onnx):
    out = tiny_onnx.with_name("dtd_tiny.int8.onnx")
    return quantize_int8(tiny_onnx, out)


def test_int8_close_to_fp32_and_recorded(tiny_onnx, tiny_int8):
    dev = tiny_int8.deviation
    assert tiny_int8.mode == "dynamic"
    # without VNNI onnxruntime's u8s8 int8 GEMM takes another kernel (AVX2's VPMADDUBSW, whose int16
    # sums can saturate: the likely cause, not verified here): an AVX2-only AMD EPYC gave 11.2 % of
    # pixels over 1 px (mean 0.497 px) where the VNNI/AMX Xeon stayed under 5 %
    share_bound = 0.05 if cpu_capabilities().vnni else 0.15
    assert 0 < dev["mean_abs_px"] <= 0.5 and dev["share_gt_1px"] <= share_bound
    c = parse_contract(read_metadata(tiny_int8.path))
    assert c.precision == "int8" and c.weights == "random"
    assert c.quantization_deviation == json.loads(json.dumps(dev))
    # the recorded numbers are reproducible from the two files
    again = measure_deviation(tiny_onnx, tiny_int8.path, synthetic_pairs(64, 96))
    assert again["mean_abs_px"] == pytest.approx(dev["mean_abs_px"], rel=1e-5)
    model = onnx.load(str(tiny_int8.path))
    onnx.checker.check_model(model, full_check=True)
    ops = {n.op_type for n in model.graph.node}
    assert "MatMulInteger" in ops and "Conv" in ops and "ConvInteger" not in ops


def test_int8_static_with_calibration_pairs(tiny_onnx, tmp_path):
    pairs = synthetic_pairs(64, 96, 2)
    rep = quantize_int8(tiny_onnx, tmp_path / "s.onnx", calibration_images=pairs, eval_pairs=pairs)
    assert rep.mode == "static" and rep.deviation["pairs"] == 2
    assert parse_contract(read_metadata(rep.path)).precision == "int8"
    assert "QuantizeLinear" in {n.op_type for n in onnx.load(str(rep.path)).graph.node}
    # the tiny ViT's 4 blocks: qkv, projection, 2 MLP each; the fused attention holds no MatMul
    ops = quantized_ops(onnx.load(str(rep.path)))
    assert (ops["matmul_quantized"], ops["activation_products_quantized"]) == (16, 0)
    assert rep.deviation["mode"].startswith("static: QDQ, 16 encoder MatMuls u8s8 (0 of them activation products)")


def test_int8_static_quantizes_attention_products_of_an_unfused_export(tmp_path):
    fp32 = export_tiny_model(tmp_path, fuse_attention=False)
    pairs = synthetic_pairs(64, 96, 1)
    rep = quantize_int8(fp32, tmp_path / "s.onnx", calibration_images=pairs, eval_pairs=pairs)
    ops = quantized_ops(onnx.load(str(rep.path)))
    assert (ops["matmul_quantized"], ops["activation_products_quantized"]) == (24, 8)  # + q.k^T, softmax.v per block
    assert "24 encoder MatMuls u8s8 (8 of them activation products)" in rep.deviation["mode"]


def test_int8_static_file_runs_its_matmuls_in_int8_under_openvino_bf16(tiny_onnx, tmp_path):
    """dtd-export's static QDQ file is one ``static_int8`` accepts under the bf16 hint, as the NNCF file:
    OpenVINO keeps its 16 quantized MatMuls in int8 (u8 activations), the rest in bf16. Without native
    bf16 the bf16 hint is refused, and the f32 hint still runs the 16 MatMuls in int8.

    Only that it runs is held here, not its disparities: on this random tiny network the file's
    disparities under the bf16 hint are 4.3 px (mean disparity 2.0 px) from onnxruntime's run of it,
    0.3 px under the f32 hint. Judged by task error on the stand-in instead (96x160, 5 calibration
    pairs, ad hoc run 2026-12-21), the same recipe under bf16 gave held-back EPE +1.9 % and bad-3
    +0.90 points against fp32: outside the fast contract, so no fast mode uses this file."""
    ov = pytest.importorskip("openvino")
    from dtd_runtime.backends import openvino as openvino_backend
    from dtd_runtime.backends.openvino import OpenVinoBackend, static_int8

    pairs = synthetic_pairs(64, 96, 1)
    rep = quantize_int8(tiny_onnx, tmp_path / "s.onnx", calibration_images=pairs, eval_pairs=pairs)
    assert static_int8(parse_contract(read_metadata(rep.path)))
    if not openvino_backend.native_bf16(ov.Core()):
        # refused, not run at f32 under the bf16 name; the f32 hint keeps the 16 MatMuls in int8 here too
        with pytest.raises(UsageError, match=r"precision='bf16': this CPU has no native bf16"):
            OpenVinoBackend(rep.path, precision="bf16")
        backend = OpenVinoBackend(rep.path)
        layers = [(op.get_rt_info()["layerType"].astype(str), op.get_rt_info()["runtimePrecision"].astype(str))
                  for op in backend.compiled.get_runtime_model().get_ops()]
        assert sum(layer == ("FullyConnected", "u8") for layer in layers) == 16
        return
    backend = OpenVinoBackend(rep.path, precision="bf16")
    assert backend.compiled.get_property("INFERENCE_PRECISION_HINT") == ov.Type.bf16
    layers = [(op.get_rt_info()["layerType"].astype(str), op.get_rt_info()["runtimePrecision"].astype(str))
              for op in backend.compiled.get_runtime_model().get_ops()]
    assert sum(layer == ("FullyConnected", "u8") for layer in layers) == 16
    assert ("FullyConnected", "bf16") in layers  # the head's MatMuls, not quantized, in bf16
    _, left, right = pairs[0]  # [1, 3, 64, 96]
    disparity, mask = backend.run_graph({"left": left, "right": right})
    assert disparity.shape == mask.shape == (1, 1, 64, 96) and np.isfinite(disparity).all()


def test_int8_refuses_bad_sources(tiny_int8, tmp_path):
    with pytest.raises(UsageError, match="already int8"):
        quantize_int8(tiny_int8.path, tmp_path / "again.onnx")
    bare = tmp_path / "bare.onnx"
    model = onnx.load(str(tiny_int8.path))
    del model.metadata_props[:]
    onnx.save(model, str(bare))
    with pytest.raises(ModelError, match="not a DTD model export"):
        quantize_int8(bare, tmp_path / "q.onnx")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bare.onnx"]


# ---- CLI ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    return save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt"))


def test_cli_exports_package_checkpoint(tiny_ckpt, tmp_path, capsys):
    dino, ckpt = tiny_ckpt
    out = tmp_path / "m.onnx"
    assert cli_main(["--dino-weights", str(dino), "--checkpoint", str(ckpt), "-o", str(out)]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip() == str(out)
    assert "dtd-export: exported" in captured.err
    c = parse_contract(read_metadata(out))
    # a package checkpoint saved at step 0 (never trained) does not claim trained weights
    assert c.weights == "unknown" and c.config == json.loads(DTDConfig.tiny().to_json())
    assert c.source_sha256 == {dino.name: sha256_file(dino), ckpt.name: sha256_file(ckpt)}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]


def test_cli_random_init_check_and_int8(tiny_ckpt, tmp_path, capsys):
    dino, ckpt = tiny_ckpt
    out = tmp_path / "r.onnx"
    argv = ["--dino-weights", str(dino), "--checkpoint", str(ckpt), "--random-init", "--check",
            "--quantize", "int8", "-o", str(out)]
    assert cli_main(argv) == 0
    assert capsys.readouterr().out.split() == [str(out), str(tmp_path / "r.int8.onnx")]
    fp32, int8 = parse_contract(read_metadata(out)), parse_contract(read_metadata(tmp_path / "r.int8.onnx"))
    assert (fp32.weights, fp32.precision, int8.weights, int8.precision) == ("random", "fp32", "random", "int8")
    assert int8.quantization_deviation["pairs"] >= 1 and "synthetic" in int8.quantization_deviation["data"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.int8.onnx", "r.onnx"]


@pytest.mark.parametrize("extra,code,match", [
    (["--no-ckpt"], 2, "--checkpoint is required"),
    (["--no-dino"], 2, "--dino-weights is required"),
    (["--checkpoint", "missing.pt"], 5, "does not exist"),
    (["--encoder", "dinov2_vits14"], 2, "contradicts the checkpoint"),
    (["--zeta", "0.3"], 2, "contradicts the checkpoint"),
    (["--normalization", "imagenet"], 2, "contradicts the checkpoint"),
    (["--height", "100"], 2, "multiples of 32"),
    (["--width", "-32"], 2, "positive"),
    (["--out-missing"], 6, "does not exist"),
    (["--calibration-images", "."], 2, "only make sense with --quantize"),
    (["--quantize", "int4"], 2, "invalid choice"),
    (["--bogus"], 2, "unrecognized arguments"),
])
def test_cli_errors_one_line_nothing_written(tiny_ckpt, tmp_path, capsys, extra, code, match):
    dino, ckpt = tiny_ckpt
    out = tmp_path / "m.onnx"
    argv = ["--dino-weights", str(dino), "--checkpoint", str(ckpt), "-o", str(out)]
    if "--no-ckpt" in extra:
        argv = ["--dino-weights", str(dino), "-o", str(out)]
    elif "--no-dino" in extra:
        argv = ["--checkpoint", str(ckpt), "-o", str(out)]
    elif "--out-missing" in extra:
        argv[-1] = str(tmp_path / "nope" / "m.onnx")
    elif extra[:1] == ["--checkpoint"]:
        argv[3] = str(tmp_path / extra[1])
    else:
        argv += extra
    assert cli_main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("dtd-export: error:")]
    assert len(errors) == 1 and errors[0] == err[-1] and match in errors[0], err
    assert "Traceback" not in "\n".join(err)
    assert list(tmp_path.iterdir()) == []


def test_cli_debug_shows_traceback(tiny_ckpt, tmp_path, capsys):
    dino, _ = tiny_ckpt
    assert cli_main(["--dino-weights", str(dino), "--checkpoint", str(tmp_path / "x.pt"), "--debug",
                     "-o", str(tmp_path / "m.onnx")]) == 5
    assert "Traceback" in capsys.readouterr().err


def test_cli_random_init_refuses_authors_checkpoint(reference_dir, tmp_path, capsys):
    argv = ["--random-init", "--checkpoint", str(reference_dir / HEAD), "-o", str(tmp_path / "m.onnx")]
    assert cli_main(argv) == 2
    assert "carries no config" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
