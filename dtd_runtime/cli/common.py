"""What every dtd-* command shares: an argparse that raises, and one error line per failure.

Exit codes come from the error classes (:data:`dtd_runtime.errors.EXIT_CODES`):
0 ok, 1 other error, 2 usage, 3 input, 4 calibration, 5 model, 6 output,
130 interrupted. A traceback is printed only with ``--debug``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import traceback
from typing import Callable, Sequence

from dtd_runtime.errors import DTDError, UsageError


class ArgumentParser(argparse.ArgumentParser):
    """argparse that raises :class:`UsageError` (one line) instead of printing usage and exiting."""

    def error(self, message: str) -> None:
        raise UsageError(message)


def run_cli(prog: str, parser: argparse.ArgumentParser, run: Callable[[argparse.Namespace], int],
            argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and call ``run``; map every failure to one stderr line and an exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    logging.basicConfig(level=logging.DEBUG if debug else logging.WARNING, format=f"{prog}: %(message)s")
    try:
        return run(parser.parse_args(argv))
    except DTDError as exc:
        if debug:
            traceback.print_exc()
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except SystemExit as exc:  # --help / --version
        return int(exc.code or 0)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: still one line unless --debug
        if debug:
            traceback.print_exc()
        print(f"{prog}: internal error: {type(exc).__name__}: {exc} (rerun with --debug)", file=sys.stderr)
        return DTDError.exit_code
