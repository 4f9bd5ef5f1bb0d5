"""benchmarks/report.py: generated regions are rewritten in place, and the checked-in tables are current."""

from __future__ import annotations

import pytest

from benchmarks import report

DOC = "intro\n<!-- BEGIN generated:t -->\nold\ntable\n<!-- END generated:t -->\nhand-written text\n"


def test_rewrite_replaces_only_the_region():
    out = report.rewrite(DOC, "t", "| a |\n| 1 |")
    assert out == "intro\n<!-- BEGIN generated:t -->\n| a |\n| 1 |\n<!-- END generated:t -->\nhand-written text\n"
    assert report.rewrite(out, "t", "| a |\n| 1 |") == out


def test_rewrite_names_a_missing_region():
    with pytest.raises(KeyError, match="generated:other"):
        report.rewrite(DOC, "other", "x")


def test_newest_takes_the_latest_date(tmp_path, monkeypatch):
    for name in ("latency_m_a_2026-12-13.json", "latency_m_a_2026-12-14.json", "latency_m_b_2026-12-14.json"):
        (tmp_path / name).write_text("{}")
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    assert [p.name for p in report.newest("latency_*.json")] == ["latency_m_a_2026-12-14.json",
                                                                 "latency_m_b_2026-12-14.json"]


def test_checked_in_tables_match_the_results(capsys):
    """benchmarks/README.md and models/README.md show what the result JSON says (run the report to fix)."""
    assert report.main(["--check"]) == 0, capsys.readouterr().err
