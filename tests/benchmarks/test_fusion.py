"""benchmarks/profiling/fusion.py: generated kernels named back to the ATen ops they fused, put in patterns and
categories that keep every millisecond, against onnxruntime's op types."""

from __future__ import annotations

import json

import pytest

from benchmarks.profiling import fusion

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def vocabulary():
    return fusion.aten_vocabulary()


@pytest.mark.parametrize("name, ops", [
    ("cpp_fused_add_native_layer_norm_view_4", ["add", "native_layer_norm", "view"]),
    ("graph_0_cpp_fused_clone_transpose_3", ["clone", "transpose"]),  # a profiler event's name
    ("cpp_fused__scaled_dot_product_flash_attention_for_cpu_clone_permute_select_view_2",
     ["_scaled_dot_product_flash_attention_for_cpu", "clone", "permute", "select", "view"]),
    ("cpp_fused__to_copy__unsafe_index_add_arange_cat_12", ["_to_copy", "_unsafe_index", "add", "arange", "cat"]),
    ("cpp_fused_no_such_op_0", ["no_such_op"]),  # does not split: stays whole
])
def test_a_kernel_name_splits_into_the_aten_ops_it_fused(vocabulary, name, ops):
    assert fusion.kernel_ops(name, vocabulary) == ops
    assert fusion.kernel_name(name) == name.removeprefix("graph_0_")


def test_names_that_are_not_generated_kernels():
    assert fusion.kernel_name("aten::addmm") is None and fusion.kernel_name("Torch-Compiled Region: 0/0") is None


@pytest.mark.parametrize("ops, pattern", [
    ({"add", "native_layer_norm", "view"}, "layer norm + residual add"),
    ({"native_layer_norm", "permute"}, "layer norm"),
    ({"gelu", "view"}, "GELU"),
    ({"add", "gelu"}, "GELU + bias add"),
    ({"_softmax", "mul", "view"}, "softmax"),
    ({"_scaled_dot_product_flash_attention_for_cpu", "clone", "permute", "select", "view"}, "qkv split"),
    ({"clone", "transpose"}, "layout copy"),
    ({"add", "permute"}, "layout folded into compute"),
    ({"add", "mul"}, "other elementwise"),
])
def test_kernel_patterns(ops, pattern):
    assert fusion.kernel_pattern(ops) == pattern


CODE = '''
cpp_fused_add_native_layer_norm_view_0 = async_compile.cpp_pybinding(['float*'], r\'\'\'
extern "C" void kernel(float* in_out_ptr0) {}
\'\'\')
cpp_fused_clone_transpose_1 = async_compile.cpp_pybinding(['const float*', 'float*'], r\'\'\'
extern "C" void kernel(const float* in_ptr0, float* out_ptr0) {}
\'\'\')

class Runner:
    def call(self, args):
        cpp_fused_add_native_layer_norm_view_0(buf0)
        extern_kernels.addmm(arg9_1, buf0, arg8_1, alpha=1, beta=1, out=buf1)
        buf2 = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu.default(buf1, buf1, buf1, scale=0.125)
        cpp_fused_clone_transpose_1(buf2, buf3)
        extern_kernels.addmm(arg11_1, buf3, arg10_1, alpha=1, beta=1, out=buf4)
'''


def test_output_code_lists_the_generated_kernels_and_the_library_calls():
    kernels, calls = fusion.parse_output_code([CODE])
    assert kernels == ["cpp_fused_add_native_layer_norm_view_0", "cpp_fused_clone_transpose_1"]
    assert calls == {"extern_kernels.addmm": 2, "torch.ops.aten._scaled_dot_product_flash_attention_for_cpu": 1}


def test_the_tables_keep_every_millisecond(capsys, vocabulary):
    ort_rows = {"MatMul": {"ms": 10.0, "calls": 48}, "SkipLayerNormalization": {"ms": 2.0, "calls": 24},
                "Transpose": {"ms": 1.5, "calls": 30}, "Add": {"ms": 0.5, "calls": 5}}
    names = ["cpp_fused_add_native_layer_norm_view_0", "cpp_fused_clone_transpose_1"]
    compiled = {"compile_s": 100.0, "graphs": 1, "graph_breaks": 0, "library_calls": {"extern_kernels.addmm": 48},
                "kernels": {k: fusion.kernel_ops(k, vocabulary) for k in names},
                "ops": {"aten::addmm": {"ms": 9.0, "calls": 48}, names[0]: {"ms": 1.0, "calls": 24},
                        names[1]: {"ms": 0.7, "calls": 12}, "Torch-Compiled Region: 0/0": {"ms": 0.3, "calls": 1}}}
    summary = fusion.report(ort_rows, compiled, None)
    side = summary["categories"]
    assert sum(r["ms"] for r in side["onnxruntime"].values()) == pytest.approx(14.0)
    assert sum(r["ms"] for r in side["torch.compile"].values()) == pytest.approx(11.0)
    assert side["onnxruntime"]["layer norm"]["ms"] == 2.0 and side["torch.compile"]["layer norm"]["ms"] == 1.0
    layout = "layout (transpose, reshape, split ...)"
    assert side["onnxruntime"][layout] == {"ms": 1.5, "calls": 30} and side["torch.compile"][layout]["ms"] == 0.7
    assert side["torch.compile"]["GEMM (linear, matmul)"]["ms"] == 9.0
    assert summary["patterns"]["layer norm + residual add"] == {"kernels": 1, "calls": 24, "ms": 1.0}
    out = capsys.readouterr().out
    assert "inductor generated C++ kernels" in out and "cpp_fused_add_native_layer_norm_view_0: add, native_layer_norm" in out
    json.dumps(summary)  # the --json file takes it


@pytest.mark.slow
def test_main_on_a_tiny_network(tmp_path):
    """A real export and inductor compile of a tiny network at 64x96 (minutes on two shared cores)."""
    from benchmarks.latency import compiler_missing
    from dtd_testing.onnx_tiny import save_tiny_checkpoint

    if compiler_missing():
        pytest.skip(compiler_missing())
    dino, ckpt = save_tiny_checkpoint(tmp_path)
    out = tmp_path / "fusion.json"
    assert fusion.main(["--dino", str(dino), "--checkpoint", str(ckpt), "--size", "64", "96", "--runs", "1",
                        "--threads", "1", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["torch_compile"]["graphs"] >= 1 and r["torch_compile"]["kernels"]
    assert "layer norm + residual add" in r["patterns"]  # the ViT blocks' residual adds run inside the norm kernels
    assert r["categories"]["onnxruntime"]["GEMM (linear, matmul)"]["calls"] > 0
