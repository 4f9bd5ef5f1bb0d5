"""dtd-bench: statistics, the synthetic pair, and the CLI (no timing assertions)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dtd_runtime.bench.latency import Timing, synthetic_pair, time_calls
from dtd_runtime.cli.bench import main
from dtd_runtime.errors import UsageError


def test_timing_statistics_by_hand():
    t = Timing.of([4.0, 1.0, 3.0, 2.0])
    assert (t.runs, t.min, t.max, t.mean) == (4, 1.0, 4.0, 2.5)
    assert t.p50 == pytest.approx(2.5)
    assert t.p90 == pytest.approx(3.7)
    assert t.std == pytest.approx(np.std([1, 2, 3, 4]))


def test_time_calls_counts_calls():
    calls = []
    t = time_calls(lambda: calls.append(1), runs=5, warmup=2)
    assert len(calls) == 7 and t.runs == 5
    with pytest.raises(UsageError):
        time_calls(lambda: None, runs=0, warmup=0)


@pytest.mark.parametrize("d, shift", [(0.0, 0), (3.0, 3), (2.6, 3), (8.0, 8)])
def test_synthetic_pair_has_the_stated_disparity(d, shift):
    """Left x matches right x - shift for the stated (rounded) shift and for no other one."""
    left, right = synthetic_pair(64, 32, disparity=d)
    assert left.shape == right.shape == (32, 64, 3) and left.dtype == np.uint8
    matching = [s for s in range(12) if np.array_equal(left[:, s:], right[:, : 64 - s])]
    assert matching == [shift]


def test_cli_sgm_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["--backend", "sgm", "--runs", "2", "--warmup", "0", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["backend"] == "sgm" and report["predict"]["runs"] == 2
    assert report["peak_rss_mb"] > 0 and report["machine"]["onnxruntime"]
    assert "p50" in capsys.readouterr().out


@pytest.mark.parametrize("argv,code", [([], 2), (["--model", "a.onnx", "--backend", "sgm"], 2),
                                       (["--backend", "sgm", "--left", "x.png"], 2),
                                       (["--model", "missing.onnx"], 5), (["--backend", "sgm", "--threads", "0"], 2)])
def test_cli_errors(argv, code, capsys):
    assert main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dtd-bench: error:")


def test_peak_rss_is_the_childs_own_not_the_parents():
    """ru_maxrss survives exec on Linux; peak_rss_mb must report the child's own peak."""
    import subprocess
    import sys

    import numpy as np

    from dtd_runtime.bench.latency import peak_rss_mb

    ballast = np.ones(300 * 1024 * 1024 // 8)  # the parent holds 300 MiB when it forks
    code = "from dtd_runtime.bench.latency import peak_rss_mb; print(peak_rss_mb())"
    child = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert peak_rss_mb() >= 300 and ballast.sum() > 0
    assert 0 < child < 200, child
