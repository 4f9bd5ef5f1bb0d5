"""onnxruntime execution providers: names, pass-through, the missing-provider error, explicit fallback, summaries.

Runs on the CPU: accelerators are simulated by patching ``onnxruntime.get_available_providers``
and ``onnxruntime.InferenceSession`` (a real CPU session that reports the providers a machine
with a GPU would enable).
"""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import onnxruntime as ort
import pytest

from dtd_testing.onnx_models import write_model
from dtd_runtime.backends import backend_label
from dtd_runtime.backends.providers import (PROVIDER_NAMES, active_provider, provider_name, providers_from_cli,
                                            resolve_providers)
from dtd_runtime.errors import EXIT_CODES, ModelError, UsageError
from dtd_runtime.stereo import StereoDepth

CPU, CUDA, TRT = "CPUExecutionProvider", "CUDAExecutionProvider", "TensorrtExecutionProvider"
REAL_SESSION = ort.InferenceSession


@pytest.fixture
def model(tmp_path):
    return write_model(tmp_path / "m.onnx", 48, 96, kind="absdiff", scale=30.0)


def _pair():
    left = np.random.default_rng(0).integers(0, 255, (48, 96, 3), dtype=np.uint8)
    return left, np.roll(left, -3, axis=1)


def test_cpu_provider_list_passed_through(model):
    for providers in (["cpu"], [CPU], [(CPU, {})], None):
        engine = StereoDepth(model, providers=providers)
        assert engine.network.session.get_providers() == [CPU]
        assert engine.provider == CPU and engine.predict(*_pair()).provider == CPU
    wide = np.random.default_rng(1).integers(0, 255, (48, 200, 3), dtype=np.uint8)
    assert StereoDepth(backend="sgm").predict(wide, np.roll(wide, -3, axis=1)).provider == ""


def test_missing_provider_lists_the_available_ones(model):
    with pytest.raises(UsageError) as info:
        StereoDepth(model, providers=["cuda", "cpu"])
    msg = str(info.value)
    assert "CUDAExecutionProvider is not available" in msg and "onnxruntime-gpu" in msg
    assert msg.endswith("available: " + ", ".join(ort.get_available_providers()))


@pytest.mark.parametrize("kwargs,match", [
    ({"backend": "openvino", "providers": ["cpu"]}, "need backend='onnx'"),
    ({"providers": []}, "non-empty list"),
    ({"providers": "cuda,cpu"}, "non-empty list"),
    ({"providers": ["cpu", "CPUExecutionProvider"]}, "listed twice"),
    ({"providers": ["gpu"]}, "unknown; short names are cpu, cuda, tensorrt"),
    ({"providers": [("cpu", ["not", "a", "mapping"])]}, "expected a mapping"),
])
def test_bad_providers(model, kwargs, match):
    with pytest.raises(UsageError, match=match):
        StereoDepth(model, **kwargs)


def test_sgm_takes_no_providers():
    with pytest.raises(UsageError, match="backend 'sgm' takes none"):
        StereoDepth(backend="sgm", providers=["cpu"])


@pytest.mark.parametrize("name,full", [*((s, f) for s, f in PROVIDER_NAMES.items()), ("CUDA", CUDA), (TRT, TRT),
                                       ("MIGraphXExecutionProvider", "MIGraphXExecutionProvider")])
def test_provider_names(name, full):
    assert provider_name(name) == full


@pytest.mark.parametrize("requested,enabled,runs", [
    ([CUDA], [CUDA, CPU], CUDA), ([CUDA, CPU], [CPU], CPU), ([TRT, CUDA, CPU], [CUDA, CPU], CUDA),
    ([TRT, CUDA], [TRT, CUDA, CPU], TRT), ([CPU], [CPU], CPU),
    ([CUDA], [CPU], None), ([TRT, CUDA], [TRT, CPU], None), ([TRT, CUDA], [CPU], None),
])
def test_active_provider(requested, enabled, runs):
    if runs is None:
        with pytest.raises(UsageError, match="did not enable .*--providers .*,cpu"):
            active_provider(requested, enabled)
    else:
        assert active_provider(requested, enabled) == runs


class _Machine:
    """A simulated machine: which providers onnxruntime lists, enables, and fails to start."""

    def __init__(self, monkeypatch, available, enabled, fail=()):
        self.calls: list = []
        machine = self

        class Session:
            def __init__(self, path, sess_options=None, providers=None, **kwargs):
                machine.calls.append((list(providers), kwargs))
                if providers[0][0] in fail:
                    raise RuntimeError(f"{providers[0][0]}: libcudart.so.12: cannot open shared object file\ntrace")
                self._real = REAL_SESSION(path, sess_options=sess_options, providers=[CPU])
                names = [p[0] for p in providers]
                self._enabled = [n for n in names if n in enabled and n != CPU] + [CPU]

            def get_providers(self):
                return self._enabled

            def __getattr__(self, name):
                return getattr(self._real, name)

        monkeypatch.setattr(ort, "get_available_providers", lambda: list(available))
        monkeypatch.setattr(ort, "InferenceSession", Session)


GPU = [TRT, CUDA, CPU]


def test_dropped_provider_without_fallback_is_an_error(model, monkeypatch):
    _Machine(monkeypatch, GPU, enabled={CPU})
    with pytest.raises(UsageError, match="did not enable CUDAExecutionProvider .*--providers cuda,cpu"):
        StereoDepth(model, providers=["cuda"])


def test_explicit_fallback_runs_on_the_cpu_and_says_so(model, monkeypatch, caplog):
    machine = _Machine(monkeypatch, GPU, enabled={CPU})
    with caplog.at_level(logging.WARNING, logger="dtd_runtime"):
        engine = StereoDepth(model, providers=["cuda", "cpu"])
    assert engine.provider == CPU and "did not enable CUDAExecutionProvider" in caplog.text
    assert machine.calls == [([(CUDA, {}), (CPU, {})], {"enable_fallback": 0})]  # onnxruntime's own retry off
    assert engine.predict(*_pair()).provider == CPU


def test_session_start_failure_falls_back_only_where_listed(model, monkeypatch, caplog):
    machine = _Machine(monkeypatch, GPU, enabled={CUDA, CPU}, fail={CUDA})
    with pytest.raises(ModelError, match=r"cannot start it on CUDAExecutionProvider \(CUDAExecutionProvider: "
                                         r"libcudart.so.12: cannot open shared object file\)$"):
        StereoDepth(model, providers=["cuda"])
    assert len(machine.calls) == 1
    with caplog.at_level(logging.WARNING, logger="dtd_runtime"):
        engine = StereoDepth(model, providers=["cuda", "cpu"])
    assert engine.provider == CPU and "trying CPUExecutionProvider" in caplog.text
    assert [c[0][0][0] for c in machine.calls[1:]] == [CUDA, CPU]


def test_accelerator_that_starts_is_the_one_reported(model, monkeypatch):
    _Machine(monkeypatch, GPU, enabled={TRT, CUDA, CPU})
    engine = StereoDepth(model, providers=["tensorrt", "cuda"])
    assert engine.provider == TRT and engine.predict(*_pair()).provider == TRT


def test_tensorrt_options_pass_through(model, monkeypatch, tmp_path):
    machine = _Machine(monkeypatch, GPU, enabled={TRT, CUDA, CPU})
    cache = tmp_path / "trt" / "engines"
    providers = providers_from_cli("tensorrt,cuda", trt_fp16=True, trt_cache=cache)
    StereoDepth(model, providers=providers)
    (trt, trt_options), cuda = machine.calls[0][0]
    assert (trt, cuda) == (TRT, (CUDA, {}))
    assert trt_options == {"trt_fp16_enable": "True", "trt_engine_cache_path": str(cache),
                           "trt_engine_cache_enable": "True"}
    assert cache.is_dir()


def test_python_options_are_strings_for_onnxruntime():
    out = resolve_providers([(TRT, {"trt_fp16_enable": False, "trt_max_workspace_size": 2 ** 30}), "cpu"], GPU)
    assert out == [(TRT, {"trt_fp16_enable": "False", "trt_max_workspace_size": str(2 ** 30)}), (CPU, {})]


@pytest.mark.parametrize("text,fp16,cache,match", [
    (None, True, None, "need --providers with tensorrt"),
    ("cuda,cpu", False, "c", "need tensorrt in --providers"),
    (",", False, None, "no provider named"),
    ("cuda,gpu", False, None, "provider 'gpu': unknown"),
])
def test_bad_cli_providers(text, fp16, cache, match):
    with pytest.raises(UsageError, match=match):
        providers_from_cli(text, trt_fp16=fp16, trt_cache=cache)


def test_backend_label():
    assert (backend_label("onnx", CUDA), backend_label("onnx", "MIGraphXExecutionProvider"),
            backend_label("sgm")) == ("onnx (cuda)", "onnx (MIGraphXExecutionProvider)", "sgm")


# ---------------------------------------------------------------- CLIs
def _images(tmp_path):
    left, right = _pair()
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), right)
    return [str(tmp_path / "l.png"), str(tmp_path / "r.png")]


@pytest.mark.parametrize("extra,label", [([], "onnx (cpu)"), (["--providers", "cpu"], "onnx (cpu)"),
                                         (["--providers", "cuda,cpu"], "onnx (cpu)")])
def test_infer_summary_names_the_provider(model, tmp_path, capsys, monkeypatch, extra, label):
    if "cuda,cpu" in extra:
        _Machine(monkeypatch, GPU, enabled={CPU})
    from dtd_runtime.cli.infer import main

    code = main(_images(tmp_path) + ["--model", str(model), "--out-dir", str(tmp_path / "o"), "--no-progress",
                                     *extra])
    out = capsys.readouterr().out
    assert code == 0 and out.startswith(f"l.png: 96x48 {label} "), out


@pytest.mark.parametrize("extra,match", [
    (["--providers", "cuda"], "CUDAExecutionProvider is not available"),
    (["--backend", "sgm", "--providers", "cpu"], "backend 'sgm' takes none"),
    (["--trt-cache", "x"], "need --providers with tensorrt"),
])
def test_infer_provider_errors(model, tmp_path, capsys, extra, match):
    from dtd_runtime.cli.infer import main

    args = _images(tmp_path) + ([] if "sgm" in extra else ["--model", str(model)])
    code = main(args + ["--out-dir", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == EXIT_CODES["usage"] and len(err) == 1 and match in err[0], err
    assert not (tmp_path / "o").exists()


def test_bench_reports_the_provider(model, tmp_path, capsys, monkeypatch):
    from dtd_runtime.cli.bench import main

    _Machine(monkeypatch, GPU, enabled={CUDA, CPU})
    out_json = tmp_path / "b.json"
    assert main(["--model", str(model), "--providers", "cuda", "--runs", "1", "--warmup", "0",
                 "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("dtd-bench: onnx (cuda) fp32") and "on CUDAExecutionProvider" in out
    assert json.loads(out_json.read_text())["provider"] == CUDA


def test_eval_providers_need_a_model(tmp_path, capsys):
    from dtd_runtime.cli.eval import main

    code = main(["--backend", "sgm", "--data", str(tmp_path), "--providers", "cpu"])
    assert code == EXIT_CODES["usage"] and "--providers applies to --model" in capsys.readouterr().err


def test_eval_model_methods_carry_the_providers(model):
    from dtd_runtime.cli.eval import build_parser, methods_from_args

    args = build_parser().parse_args(["--model", str(model), "--model", str(model), "--providers", "cuda,cpu"])
    assert [(m.name, m.providers) for m in methods_from_args(args)] == [("m", (CUDA, CPU)), ("m#2", (CUDA, CPU))]
