"""The stderr progress bar draws only on a TTY (or when asked) and keeps printed lines intact."""

from __future__ import annotations

import io

import pytest

from dtd_runtime.progress import Progress


class FakeTTY(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("stream_cls, enabled, drawn", [(FakeTTY, None, True), (io.StringIO, None, False),
                                                         (FakeTTY, False, False), (io.StringIO, True, True)])
def test_progress_enabled(stream_cls, enabled, drawn, capsys):
    stream = stream_cls()
    with Progress(3, "x", enabled=enabled, stream=stream) as bar:
        for i in range(3):
            bar.write(f"line {i}")
            bar.update()
    assert ("3/3" in stream.getvalue()) is drawn
    assert capsys.readouterr().out.splitlines() == ["line 0", "line 1", "line 2"]


def test_progress_counts_clamped():
    bar = Progress(2, enabled=False)
    bar.update(5)
    assert bar.done == 2
