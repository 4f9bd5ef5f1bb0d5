"""Progress bars on stderr (``tqdm``): drawn only when asked, or when the stream is a terminal.

    with progress_bar(len(items), "dtd-eval", enabled=None) as bar:   # None: only on a TTY
        for item in items:
            progress_write(f"{item}: done")   # a line on stdout that does not garble the bar
            bar.update()

``tqdm`` is imported on first use, so importing this module costs nothing.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    from tqdm import tqdm


def progress_bar(total: int, label: str = "", *, enabled: bool | None = None, stream: TextIO | None = None) -> "tqdm":
    """A ``tqdm`` bar of ``total`` steps on ``stream`` (default stderr), redrawn at most 10 times a
    second. ``enabled``: True draws it, False never, None only when ``stream`` is a terminal."""
    from tqdm import tqdm

    return tqdm(total=max(int(total), 0), desc=label or None, file=stream if stream is not None else sys.stderr,
                disable=None if enabled is None else not enabled, mininterval=0.1, dynamic_ncols=True)


def progress_write(line: str, stream: TextIO | None = None) -> None:
    """Print ``line`` to ``stream`` (default stdout), flushed, clearing any bar on the terminal first."""
    from tqdm import tqdm

    out = stream if stream is not None else sys.stdout
    tqdm.write(line, file=out)
    out.flush()
