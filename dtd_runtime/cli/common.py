"""What every dtd-* command shares: an argparse that raises, and one error line per failure.

Exit codes come from the error classes (:data:`dtd_runtime.errors.EXIT_CODES`):
0 ok, 1 other error, 2 usage, 3 input, 4 calibration, 5 model, 6 output,
130 interrupted. A traceback is printed only with ``--debug``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import traceback
from typing import Callable, Iterator, Sequence

from dtd_runtime.backends import BACKENDS
from dtd_runtime.backends.providers import PROVIDER_NAMES, providers_from_cli
from dtd_runtime.model.contract import FAST, REQUESTED_PRECISIONS
from dtd_runtime.errors import DTDError, UsageError


class ArgumentParser(argparse.ArgumentParser):
    """argparse that raises :class:`UsageError` (one line) instead of printing usage and exiting."""

    def error(self, message: str) -> None:
        raise UsageError(message)


def add_backend_arguments(p: argparse.ArgumentParser) -> None:
    """``--backend``, the precision options and the provider options, as dtd-infer and dtd-bench take them."""
    p.add_argument("--backend", choices=tuple(BACKENDS),
                   help="; ".join(f"{b.name}: {b.summary}" for b in BACKENDS.values()))
    add_precision_arguments(p)
    add_provider_arguments(p)


def add_precision_arguments(p: argparse.ArgumentParser) -> None:
    """``--precision`` (a concrete one or ``fast``), ``--fast-contract FILE``, ``--cache-dir DIR``."""
    p.add_argument("--precision", choices=tuple(REQUESTED_PRECISIONS), default="fp32",
                   help="; ".join(f"{name}: {what}" for name, what in REQUESTED_PRECISIONS.items()).replace("%", "%%")
                   + " (default fp32; the bf16 modes are approximations; fast says what it chose on stderr)")
    p.add_argument("--fast-contract", metavar="FILE",
                   help="with --precision fast: contract table measured on your model (dtd-bench --contract; "
                   "default: the package's, measured on the stand-in)")
    p.add_argument("--cache-dir", metavar="DIR",
                   help="compiled-model cache folder (OpenVINO CACHE_DIR, onnxruntime's optimised model): "
                   "faster restarts")


def check_fast_arguments(args: argparse.Namespace) -> None:
    """UsageError for ``--fast-contract`` without ``--precision fast``."""
    if args.fast_contract is not None and args.precision != FAST:
        raise UsageError(f"--fast-contract goes with --precision {FAST}, not --precision {args.precision}")


def fast_choice_line(prog: str, choice) -> str:
    """The stderr line a CLI prints for a ``--precision fast`` choice (:meth:`dtd_runtime.fast.FastChoice.summary`)."""
    return f"{prog}: precision {choice.summary()}"


def add_provider_arguments(p: argparse.ArgumentParser) -> None:
    """``--providers LIST``, ``--trt-fp16``, ``--trt-cache DIR`` (onnxruntime execution providers)."""
    p.add_argument("--providers", metavar="LIST",
                   help=f"onnxruntime execution providers in order of preference, comma-separated: "
                   f"{', '.join(PROVIDER_NAMES)} or full names (default cpu); a later one takes over only "
                   f"where listed (cuda,cpu)")
    p.add_argument("--trt-fp16", action="store_true", help="with --providers tensorrt: build fp16 engines")
    p.add_argument("--trt-cache", metavar="DIR",
                   help="with --providers tensorrt: engine cache folder (the first start builds and saves engines)")


def providers_from_args(args: argparse.Namespace) -> list | None:
    """The ``providers`` list of :func:`add_provider_arguments`' options; None when not given."""
    return providers_from_cli(args.providers, trt_fp16=args.trt_fp16, trt_cache=args.trt_cache)


@contextlib.contextmanager
def _package_log_handler(log_format: str | None, debug: bool) -> Iterator[None]:
    """While the command runs, send ``dtd_runtime`` log records to stderr, one line each, in ``log_format``."""
    if log_format is None:
        yield
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(log_format))
    handler.setLevel(logging.DEBUG if debug else logging.WARNING)
    package_log = logging.getLogger("dtd_runtime")
    old_level = package_log.level
    package_log.addHandler(handler)
    package_log.setLevel(logging.DEBUG if debug else logging.INFO)
    try:
        yield
    finally:
        package_log.removeHandler(handler)
        package_log.setLevel(old_level)


def run_cli(prog: str, parser: argparse.ArgumentParser, run: Callable[[argparse.Namespace], int],
            argv: Sequence[str] | None = None, *, log_format: str | None = None) -> int:
    """Parse ``argv`` and call ``run``; map every failure to one stderr line and an exit code.

    ``log_format``: when given, records of the ``dtd_runtime`` loggers go to
    stderr in that format for the duration of the call (e.g. a skipped case in
    ``dtd-eval``); otherwise ``logging.basicConfig`` with ``"<prog>: message"``.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if log_format is None:
        logging.basicConfig(level=logging.DEBUG if debug else logging.WARNING, format=f"{prog}: %(message)s")
    try:
        with _package_log_handler(log_format, debug):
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
