"""The import graph of dtd_runtime and export: zero cycles, function-level imports included, and the
import-linter contracts of pyproject.toml (layers, acyclic siblings, private modules, no torch in the runtime)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

REPO = Path(__file__).resolve().parents[1]


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module, or of one module importing itself (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in edges.get(v, ()):
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def import_edges() -> dict[str, set[str]]:
    """module -> modules it imports, anywhere in its file (grimp reads imports inside functions too), plus
    the names ``dtd_runtime.__getattr__`` imports lazily by string (``dtd_runtime._LAZY``)."""
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    graph = grimp.build_graph("dtd_runtime", "export", include_external_packages=False)
    edges = {m: set(graph.find_modules_directly_imported_by(m)) for m in graph.modules}
    import dtd_runtime

    edges["dtd_runtime"] |= set(dtd_runtime._LAZY.values())
    return edges


def test_the_cycle_counter_finds_cycles():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"a"}, "b": set()}) == [["a"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_grimp_sees_imports_inside_functions():
    edges = import_edges()
    # dtd_runtime.fast.resolve imports read_model_file inside a function only
    assert "dtd_runtime.model.file" in edges["dtd_runtime.fast.resolve"]


def test_there_is_no_import_cycle():
    edges = import_edges()
    assert len(edges) > 60  # both packages were read
    assert cycles(edges) == []


def test_the_import_contracts_hold():
    done = subprocess.run(["lint-imports", "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert "4 kept, 0 broken" in done.stdout


@pytest.mark.parametrize("module, line, broken", [
    ("dtd_runtime/io/files.py", "import dtd_runtime.cli.infer", "runtime layers"),  # a low layer importing the CLI
    ("dtd_runtime/backends/base.py", "import dtd_runtime.fast.resolve", "runtime layers"),  # a backend importing the policy
    ("dtd_runtime/model/cache.py", "from dtd_runtime.calibration import _checks", "private"),
    ("dtd_runtime/evaluation/metrics.py", "from dtd_runtime.evaluation import evaluate", "acyclic"),  # evaluate imports metrics
    ("dtd_runtime/ros/messages.py", "import torch", "no torch"),
])
def test_the_contracts_catch_a_wrong_import(tmp_path, module, line, broken):
    for name in ("dtd_runtime", "export"):
        shutil.copytree(REPO / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", tmp_path)
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n\ndef _wrong():\n    {line}\n")
    done = subprocess.run(["lint-imports", "--no-cache"], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={"PYTHONPATH": str(tmp_path), "PATH": str(Path(sys.executable).parent) + ":/usr/bin:/bin"})
    assert done.returncode != 0
    broken_names = [line.lower() for line in done.stdout.splitlines() if line.endswith("BROKEN")]
    assert any(broken in name for name in broken_names), done.stdout[-3000:]
