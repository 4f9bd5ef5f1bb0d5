"""benchmarks/ros_node.py: the figures of a harness run and their table."""

from __future__ import annotations

import json

import pytest

from benchmarks.ros_node import render, summarise


def _run(ages, received):
    return {"frames": 100, "depth": [{"age": a, "received": t, "stamp": 0.0} for a, t in zip(ages, received)],
            "diagnostics": {"dropped": "90", "failed": "1", "latency p50 (s)": "0.950", "latency p90 (s)": "1.100",
                            "node time / StereoDepth time (%)": "2.50"}}


def test_summary_by_hand():
    s = summarise(_run([1.0, 1.2, 1.1, 1.3, 1.05], [0.0, 1.0, 2.0, 3.0, 4.0]))
    assert s["published"] == 5 and s["output_rate_hz"] == pytest.approx(1.0)
    assert s["age_p50_s"] == 1.1 and s["age_max_s"] == 1.3 and s["age_p90_s"] == 1.3
    assert (s["dropped"], s["failed"], s["latency_p50_s"], s["node_time_pct"]) == (90, 1, 0.95, 2.5)


def test_table_has_a_row_and_a_command_per_file(tmp_path):
    files = []
    for label in ("sgm", "standin96"):
        rec = {"label": label, "rate": 10.0, "size": [640, 480], "summary": summarise(_run([1.0, 1.1], [0.0, 1.0])),
               "machine": {"cpu": "Test CPU", "date": "2026-12-23T00:00:00"}, "command": f"python -m x {label}"}
        files.append(tmp_path / f"ros_node_{label}.json")
        files[-1].write_text(json.dumps(rec))
    table = render(files)
    assert table.count("| 10 Hz, 640x480 |") == 2 and "- `sgm`: Test CPU, 2026-12-23, command `python -m x sgm`" in table
