"""A small progress bar on stderr (no tqdm): drawn only when the stream is a TTY and not disabled."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """``with Progress(total, label) as bar: ... bar.update()``; redraws at most 10 times a second."""

    def __init__(self, total: int, label: str = "", *, enabled: bool | None = None,
                 stream: TextIO | None = None, width: int = 30) -> None:
        self.total = max(int(total), 0)
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled = enabled
        self.width = width
        self.done = 0
        self._start = time.perf_counter()
        self._last_draw = 0.0

    def _draw(self, final: bool = False) -> None:
        now = time.perf_counter()
        if not self.enabled or (not final and now - self._last_draw < 0.1):
            return
        self._last_draw = now
        frac = self.done / self.total if self.total else 1.0
        filled = int(round(frac * self.width))
        elapsed = now - self._start
        eta = elapsed / self.done * (self.total - self.done) if self.done else 0.0
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (self.width - filled)}] "
                          f"{self.done}/{self.total} {elapsed:.0f}s<{eta:.0f}s")
        self.stream.flush()

    def write(self, line: str, stream: TextIO | None = None) -> None:
        """Print ``line`` (to ``stream``, default stdout) without garbling the bar."""
        if self.enabled:
            self.stream.write("\r\033[K")
            self.stream.flush()
        print(line, file=stream if stream is not None else sys.stdout, flush=True)
        if self.enabled:
            self._draw(final=True)

    def update(self, n: int = 1) -> None:
        self.done = min(self.done + n, self.total)
        self._draw(final=self.done == self.total)

    def close(self) -> None:
        if self.enabled:
            self._draw(final=True)
            self.stream.write("\n")
            self.stream.flush()
            self.enabled = False

    def __enter__(self) -> "Progress":
        self._draw(final=True)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
