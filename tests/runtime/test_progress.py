"""The stderr progress bar (tqdm) draws only on a TTY (or when asked) and keeps printed lines intact."""

from __future__ import annotations

import io

import pytest

from dtd_runtime.io.progress import progress_bar, progress_write


class FakeTTY(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("stream_cls, enabled, drawn", [(FakeTTY, None, True), (io.StringIO, None, False),
                                                         (FakeTTY, False, False), (io.StringIO, True, True)])
def test_progress_enabled(stream_cls, enabled, drawn, capsys):
    stream = stream_cls()
    with progress_bar(3, "x", enabled=enabled, stream=stream) as bar:
        for i in range(3):
            progress_write(f"line {i}")
            bar.update()
    assert ("3/3" in stream.getvalue()) is drawn
    assert (stream.getvalue() == "") is not drawn  # a disabled bar writes nothing at all
    assert capsys.readouterr().out.splitlines() == ["line 0", "line 1", "line 2"]


def test_progress_write_to_stderr_and_label(capsys):
    stream = FakeTTY()
    with progress_bar(2, "dtd-eval", stream=stream) as bar:
        progress_write("warn", stream=io.StringIO())
        bar.update(2)
    assert "dtd-eval" in stream.getvalue() and "2/2" in stream.getvalue()
    progress_write("to stderr", __import__("sys").stderr)
    assert capsys.readouterr().err == "to stderr\n"
