"""A script under benchmarks/ runs with benchmarks/ first on sys.path: no module there may hide the standard
library's (benchmarks/profile/ once hid ``profile``, which cProfile and so torch.compile and torch's
deterministic mode import, and train_standin.py died at its first step)."""

import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def test_no_module_under_benchmarks_has_a_standard_library_name():
    names = {p.stem for p in BENCHMARKS.glob("*.py")} | {p.name for p in BENCHMARKS.iterdir() if p.is_dir()}
    assert not names & set(sys.stdlib_module_names), sorted(names & set(sys.stdlib_module_names))
