"""The OpenVINO backend: same contract and outputs as onnxruntime, precision handling, errors, threads, CLIs."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest

from dtd_testing.onnx_models import build_model, contract_metadata, write_model
from dtd_runtime.backends import openvino as openvino_backend
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import ModelError, UsageError
from dtd_runtime.model.file import model_metadata
from dtd_runtime.stereo import StereoDepth

ov = pytest.importorskip("openvino")
from dtd_runtime.backends.openvino import OpenVinoBackend  # noqa: E402

CALIB = StereoCalibration.from_focal_baseline(400.0, 0.2)


def _pairs(h: int, w: int, n: int = 6, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [tuple(rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in range(2)) for _ in range(n)]


def test_model_metadata_reads_the_protobuf_like_onnx():
    model = build_model(metadata={"dtd.a": "1", "dtd.b": "ü é", "empty": ""})
    assert model_metadata(model.SerializeToString()) == {"dtd.a": "1", "dtd.b": "ü é", "empty": ""}
    assert model_metadata(build_model(metadata=None).SerializeToString()) == {}
    with pytest.raises(ValueError):
        model_metadata(b"\x72\xff\xff")  # field 14, length past the end


@pytest.mark.parametrize("kind,scale,size", [("absdiff", 30.0, (48, 96)), ("constant", 7.5, (32, 64)),
                                            ("absdiff", 12.0, (64, 160))])
def test_matches_onnxruntime_through_stereo_depth(tmp_path, kind, scale, size):
    h, w = size
    path = write_model(tmp_path / "m.onnx", h, w, kind=kind, scale=scale, mask_above=0.2)
    ort_engine = StereoDepth(model=path, calibration=CALIB)
    ov_engine = StereoDepth(model=path, backend="openvino", calibration=CALIB, threads=1)
    assert (ov_engine.backend, ov_engine.precision, ort_engine.backend) == ("openvino", "fp32", "onnx")
    for left, right in _pairs(h + 13, w + 40, n=3):
        a, b = ort_engine.predict(left, right), ov_engine.predict(left, right)
        assert b.backend == "openvino"
        np.testing.assert_allclose(b.disparity, a.disparity, rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(b.mask, a.mask)
        np.testing.assert_array_equal(b.feature_mask, a.feature_mask)
        np.testing.assert_allclose(b.depth, a.depth, rtol=1e-5)


def test_contract_and_threads(tmp_path):
    path = write_model(tmp_path / "m.onnx", 48, 96)
    backend = OpenVinoBackend(path, threads=1)  # OpenVINO caps it at the core count
    assert backend.input_size == (96, 48) and backend.contract.weights == "random"
    assert backend.compiled.get_property("INFERENCE_NUM_THREADS") == 1
    assert backend.compiled.get_property("INFERENCE_PRECISION_HINT") == ov.Type.f32


def _bad(tmp_path, kind):
    p = tmp_path / "bad.onnx"
    if kind == "missing":
        return tmp_path / "nope.onnx"
    if kind == "empty":
        p.write_bytes(b"")
    elif kind == "garbage":
        p.write_bytes(b"\x0a\xff\xff\xff")
    elif kind == "no_contract":
        write_model(p, metadata=None)
    elif kind == "wrong_inputs":
        write_model(p, input_names=("a", "b"))
    elif kind == "wrong_outputs":
        write_model(p, output_names=("depth", "mask"))
    elif kind == "size_mismatch":  # metadata says 64x128, graph is 48x96
        write_model(p, 48, 96, metadata=contract_metadata(64, 128))
    return p


@pytest.mark.parametrize("kind,match", [("missing", "no such file"), ("empty", "empty"),
                                        ("garbage", "not a valid ONNX|metadata|cannot load"),
                                        ("no_contract", "metadata|contract"), ("wrong_inputs", "inputs"),
                                        ("wrong_outputs", "lack disparity"), ("size_mismatch", "shape")])
def test_bad_models_raise_model_error(tmp_path, kind, match):
    with pytest.raises(ModelError, match=match):
        OpenVinoBackend(_bad(tmp_path, kind))


@pytest.mark.parametrize("kwargs,match", [
    ({"backend": "openvino", "precision": "fp16"}, "precision='fp16'"),
    ({"backend": "onnx", "precision": "bf16"}, "needs backend='openvino'"),
    ({"precision": "bf16"}, "needs backend='openvino'"),
    ({"backend": "openvino", "threads": 0}, "threads=0"),
    ({"backend": "tensorrt"}, "backend='tensorrt'"),
])
def test_bad_arguments(tmp_path, kwargs, match):
    path = write_model(tmp_path / "m.onnx")
    with pytest.raises(UsageError, match=match):
        StereoDepth(model=path, **kwargs)


def test_openvino_backend_needs_a_model():
    with pytest.raises(UsageError, match="no model"):
        StereoDepth(backend="openvino")


def test_bf16_encoder_needs_the_named_encoder_outputs(tmp_path, monkeypatch):
    """Where the CPU has native bf16 the split finds no encoder tensors; elsewhere bf16-encoder is refused
    first, and with native bf16 claimed the split check is the same."""
    path = write_model(tmp_path / "m.onnx")
    if not openvino_backend.native_bf16(ov.Core()):
        with pytest.raises(UsageError, match="this CPU has no native bf16"):
            OpenVinoBackend(path, precision="bf16-encoder")
        monkeypatch.setattr(openvino_backend, "native_bf16", lambda core: True)  # the split comes before compiling
    with pytest.raises(ModelError, match="no tensor encoder_coarse, encoder_fine"):
        OpenVinoBackend(path, precision="bf16-encoder")


def _int8_file(path, mode):
    import json

    return write_model(path, metadata=contract_metadata(48, 96, **{
        "dtd.precision": "int8", "dtd.quantization_deviation": json.dumps({"mode": mode})}))


def test_bf16_refuses_a_dynamic_int8_model(tmp_path):
    path = _int8_file(tmp_path / "q.onnx", "dynamic: encoder weight MatMuls u8s8")
    assert OpenVinoBackend(path).contract.precision == "int8"  # fp32 inference of an int8 file is allowed
    for precision in ("bf16", "bf16-encoder"):
        with pytest.raises(UsageError, match="needs an fp32 model"):
            OpenVinoBackend(path, precision=precision)


def test_bf16_takes_a_static_qdq_int8_model(tmp_path, monkeypatch):
    """A static QDQ file (NNCF): bf16 passes the precision check (and then needs native bf16); bf16-encoder does not."""
    path = _int8_file(tmp_path / "q.onnx", "static: NNCF QDQ (OpenVINO int8)")
    with pytest.raises(UsageError, match=r"needs an fp32 model; .*q.onnx is int8"):
        OpenVinoBackend(path, precision="bf16-encoder")
    if openvino_backend.native_bf16(ov.Core()):
        backend = OpenVinoBackend(path, precision="bf16")
        assert backend.contract.precision == "int8" and backend.precision == "bf16"
    monkeypatch.setattr(openvino_backend, "native_bf16", lambda core: False)
    with pytest.raises(UsageError, match="no native bf16"):
        OpenVinoBackend(path, precision="bf16")


@pytest.mark.parametrize("precision", ["bf16", "bf16-encoder"])
def test_bf16_refused_without_native_bf16(tmp_path, monkeypatch, precision):
    monkeypatch.setattr(openvino_backend, "native_bf16", lambda core: False)
    with pytest.raises(UsageError, match="no native bf16"):
        OpenVinoBackend(write_model(tmp_path / "m.onnx"), precision=precision)


def test_bf16_runs_where_the_cpu_has_it(tmp_path):
    """bf16 runs where OpenVINO reports native bf16 and is refused, not emulated, elsewhere."""
    path = write_model(tmp_path / "m.onnx", kind="absdiff", scale=30.0)
    if not openvino_backend.native_bf16(ov.Core()):
        with pytest.raises(UsageError, match=r"precision='bf16': this CPU has no native bf16"):
            StereoDepth(model=path, backend="openvino", precision="bf16")
        return
    engine = StereoDepth(model=path, backend="openvino", precision="bf16")
    assert engine.precision == "bf16"
    assert engine.network.compiled.get_property("INFERENCE_PRECISION_HINT") == ov.Type.bf16
    left, right = _pairs(48, 96, n=1)[0]
    ref = StereoDepth(model=path).predict(left, right).disparity
    got = engine.predict(left, right).disparity
    # element-wise only: the plugin may keep it in f32; bf16 would be within a few 2^-8 roundings
    # (tests/export/test_onnx_export.py checks a real DTD graph really changes under bf16)
    np.testing.assert_allclose(got, ref, rtol=2 ** -6, atol=1e-2)


def test_missing_openvino_is_a_usage_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)
    with pytest.raises(UsageError, match=r'pip install "dtd-runtime\[openvino\]"'):
        OpenVinoBackend(write_model(tmp_path / "m.onnx"))


def test_request_pool_grows_with_concurrent_callers_only(tmp_path):
    engine = StereoDepth(model=write_model(tmp_path / "m.onnx", kind="absdiff", scale=30.0), backend="openvino")
    pairs = _pairs(60, 120, n=4, seed=3)
    for left, right in pairs:  # serial calls reuse one request
        engine.predict(left, right)
    assert len(engine.network._idle) == 1
    barrier = threading.Barrier(4)

    def work(i: int) -> None:
        barrier.wait()
        engine.predict(*pairs[i])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert 1 <= len(engine.network._idle) <= 4


NO_TORCH = textwrap.dedent("""
    import sys
    sys.modules["torch"] = None
    import numpy as np
    from dtd_runtime.stereo import StereoDepth
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (48, 96, 3), dtype=np.uint8)
    res = StereoDepth(model=sys.argv[1], backend="openvino").predict(left, np.roll(left, -3, axis=1))
    assert res.mask.any() and res.backend == "openvino"
    assert "torch" not in [m for m in sys.modules if sys.modules[m] is not None]
    print("ok")
""")


def test_openvino_path_without_torch(tmp_path):
    proc = subprocess.run([sys.executable, "-c", NO_TORCH, str(write_model(tmp_path / "m.onnx"))],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "ok"


def test_dtd_bench_openvino_json(tmp_path, capsys):
    from dtd_runtime.cli.bench import main

    out = tmp_path / "b.json"
    path = write_model(tmp_path / "m.onnx")
    assert main(["--model", str(path), "--backend", "openvino", "--runs", "2", "--warmup", "0",
                 "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert (report["backend"], report["precision"]) == ("openvino", "fp32")
    assert report["session"]["runs"] == 2 and report["machine"]["openvino"] == ov.__version__.split("-")[0]
    assert "openvino" in capsys.readouterr().out


def test_dtd_infer_openvino_matches_onnx(tmp_path):
    import cv2

    from dtd_runtime.cli.infer import main

    path = write_model(tmp_path / "m.onnx", kind="absdiff", scale=30.0)
    left, right = _pairs(48, 96, n=1)[0]
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), right)
    outs = {}
    for backend in ("onnx", "openvino"):
        d = tmp_path / backend
        assert main([str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", str(path), "--backend", backend,
                     "--out-dir", str(d), "--save", "npy", "--no-progress"]) == 0
        outs[backend] = np.load(next(d.glob("*.npy")))
    np.testing.assert_allclose(outs["openvino"], outs["onnx"], rtol=1e-6, atol=1e-5)
    assert main([str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", str(path), "--precision", "bf16",
                 "--out-dir", str(tmp_path / "x"), "--no-progress"]) == 2
