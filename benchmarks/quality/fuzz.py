"""Long fuzzing run: the hypothesis tests of ``tests/runtime/test_fuzz.py`` with many more examples.

    python -m benchmarks.quality.fuzz [--examples 2000] [--out benchmarks/results/fuzz_<machine>_<date>.json]

Runs the same test functions as the default suite (which uses 60 examples each) in a pytest
subprocess with ``DTD_FUZZ_EXAMPLES`` set, collects the outcome counts per target (a result, or
each ``DTDError`` class; anything else fails the run) and writes them with the pytest result and
the machine to the JSON file. Exit code: pytest's.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TESTS = REPO / "tests" / "runtime" / "test_fuzz.py"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--examples", type=int, default=2000, help="hypothesis examples per test (default 2000)")
    p.add_argument("--out", type=Path, help="JSON path (default benchmarks/results/fuzz_<machine>_<date>.json)")
    args = p.parse_args(argv)
    machine = platform.node() or "machine"
    date = dt.date.today().isoformat()
    out = args.out or REPO / "benchmarks" / "results" / f"fuzz_{machine}_{date}.json"
    with tempfile.TemporaryDirectory() as tmp:
        outcomes = Path(tmp) / "outcomes.json"
        env = dict(os.environ, DTD_FUZZ_EXAMPLES=str(args.examples), DTD_FUZZ_OUTCOMES=str(outcomes))
        started = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pytest", str(TESTS), "-q", "-p", "no:cacheprovider",
                               "-W", "error::RuntimeWarning", "-m", "", "-rf"],
                              cwd=REPO, env=env, capture_output=True, text=True)
        seconds = time.perf_counter() - started
        data = json.loads(outcomes.read_text()) if outcomes.is_file() else {"targets": {}, "seconds": {}}
    targets = data["targets"]
    report = {
        "command": "python -m benchmarks.quality.fuzz --examples %d" % args.examples,
        "date": date, "machine": machine, "platform": platform.platform(), "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "examples_per_test": args.examples,
        "pytest_exit_code": proc.returncode,
        "pytest_summary": (proc.stdout.strip().splitlines() or [""])[-1],
        "seconds": round(seconds, 1),
        "allowed_outcomes": "a result ('ok') or a dtd_runtime.errors.DTDError subclass; 'UNEXPECTED ...' is a bug",
        "targets": {name: {"calls": sum(counts.values()), **counts} for name, counts in targets.items()},
        "seconds_per_target": data.get("seconds", {}),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_name("." + out.name + ".tmp")
    tmp_out.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(tmp_out, out)
    width = max((len(n) for n in targets), default=10)
    for name, counts in report["targets"].items():
        detail = ", ".join(f"{k} {v}" for k, v in counts.items() if k != "calls")
        print(f"{name:{width}s} {counts['calls']:6d} calls: {detail}")
    print(report["pytest_summary"], f"-> {out}")
    if proc.returncode:
        print(proc.stdout[-4000:], proc.stderr[-2000:], sep="\n", file=sys.stderr)
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
