"""One exception hierarchy for the whole package, mapped to CLI exit codes.

Every public function of :mod:`dtd_runtime` (and of the torch-side ``export``
package) raises one of these, never a bare ``ValueError`` from deep inside, so
a vehicle stack can catch :class:`DTDError` and keep running.
"""

from __future__ import annotations

import importlib
from types import ModuleType


class DTDError(Exception):
    """Base class of every error raised on purpose by this package."""

    #: exit code the CLIs return for this error class
    exit_code = 1


class UsageError(DTDError):
    """Bad command-line usage or an argument combination that makes no sense."""

    exit_code = 2


class InputError(DTDError):
    """An input image, ground-truth file or array is missing, unreadable or invalid."""

    exit_code = 3


class CalibrationError(DTDError):
    """A calibration file is missing, malformed or physically meaningless."""

    exit_code = 4


class ModelError(DTDError):
    """A model or checkpoint file is missing, corrupt, unsafe or incompatible."""

    exit_code = 5


class OutputError(DTDError):
    """An output location cannot be written."""

    exit_code = 6


def first_line(exc: BaseException, limit: int | None = None) -> str:
    """The first non-empty line of ``str(exc)`` (the exception's class name when it has no message).

    What an error line quotes of a third-party exception (onnxruntime, OpenVINO, onnx, torch),
    whose messages run over many lines; ``limit``: at most that many characters.
    """
    lines = str(exc).strip().splitlines()
    line = lines[0].strip() if lines else type(exc).__name__
    return line if limit is None else line[:limit]


def require_extra(module: str, purpose: str, extra: str, package: str | None = None) -> ModuleType:
    """``module`` imported, or :class:`UsageError` saying that ``purpose`` needs it and which extra
    of this package installs it (``extra``, e.g. "openvino" or "export,nncf"); ``package``: the
    distribution's name where it is not the module's (default: the top-level module)."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        package = package or module.split(".")[0]
        raise UsageError(f"{purpose} needs the {package} package, which is not installed ({exc}); "
                         f'install it with: pip install "dtd-runtime[{extra}]"') from None


#: exit codes of the CLIs, documented in README.md
EXIT_CODES = {
    "ok": 0,
    "error": DTDError.exit_code,
    "usage": UsageError.exit_code,
    "input": InputError.exit_code,
    "calibration": CalibrationError.exit_code,
    "model": ModelError.exit_code,
    "output": OutputError.exit_code,
}
