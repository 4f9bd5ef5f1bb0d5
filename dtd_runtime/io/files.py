"""File input/output shared by the runtime, the CLIs and evaluation.

Everything written goes through :func:`atomic_output`: a temporary name in the
target folder, renamed into place only once complete, so a crash never leaves
a partial file under the final name.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np

from dtd_runtime.errors import DTDError, InputError, OutputError
from dtd_runtime.limits import MAX_PFM_PIXELS, check_pixels

_PFM_HEADER = re.compile(rb"^(PF|Pf)\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", re.ASCII)


def checked_path(path: object, what: str, error: type[DTDError]) -> Path:
    """``path`` as a :class:`Path`; ``error`` if it is not a str/PathLike or holds a NUL byte."""
    if not isinstance(path, (str, os.PathLike)):
        raise error(f"{what}: expected a file path, got {type(path).__name__}")
    p = Path(path)
    if "\0" in str(p):
        raise error(f"{what} {str(path)!r}: path contains a NUL byte")
    return p


def _temp_path(target: Path) -> Path:
    """Create an empty temporary file next to ``target``; :class:`OutputError` if the folder is unusable."""
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"output folder {str(folder)!r} does not exist or is not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + target.name + ".", suffix=".tmp" + target.suffix, dir=folder)
    except OSError as exc:
        raise OutputError(f"cannot write into {str(folder)!r}: {exc.strerror or exc}") from None
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp creates 0600; outputs are meant to be shared like ordinary files
    return Path(tmp)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` on success.

    On any exception the temporary file is removed and nothing appears under
    ``path``. Raises :class:`OutputError` when the folder is not writable.
    """
    target = checked_path(path, "output", OutputError)
    tmp_path = _temp_path(target)
    try:
        yield tmp_path
        try:
            os.replace(tmp_path, target)
        except OSError as exc:
            raise OutputError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_output(path) as tmp:
        try:
            tmp.write_bytes(data)
        except OSError as exc:
            raise OutputError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from None


def decode_pfm(data: bytes, *, source: str = "PFM") -> np.ndarray:
    """Decode PFM bytes to float32 of shape (H, W) or (H, W, 3), top row first.

    The scale field is used only for its sign (byte order): Middlebury writes
    -1/255 there, which OpenCV wrongly divides by.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InputError(f"{source}: expected bytes, got {type(data).__name__}")
    data = bytes(data)
    match = _PFM_HEADER.match(data[:256])
    if match is None:
        raise InputError(f"{source}: not a PFM file (expected 'PF' or 'Pf', width, height, scale)")
    channels = 3 if match.group(1) == b"PF" else 1
    width, height = int(match.group(2)), int(match.group(3))
    try:
        scale = float(match.group(4))
    except ValueError:
        raise InputError(f"{source}: PFM scale {match.group(4)!r} is not a number") from None
    check_pixels(width, height, MAX_PFM_PIXELS, source, kind="PFM")
    if scale == 0 or not np.isfinite(scale):
        raise InputError(f"{source}: PFM scale {scale} must be non-zero and finite")
    dtype = "<f4" if scale < 0 else ">f4"
    count = width * height * channels
    payload = data[match.end():]
    if len(payload) < 4 * count:
        raise InputError(f"{source}: PFM data truncated ({len(payload)} bytes, expected {4 * count})")
    arr = np.frombuffer(payload, dtype=dtype, count=count).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(arr.reshape(shape)))  # PFM stores the bottom row first


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file; see :func:`decode_pfm`. Raises :class:`InputError`."""
    p = checked_path(path, "PFM", InputError)
    try:
        size = p.stat().st_size
        if size > 256 + 12 * MAX_PFM_PIXELS:  # header + 3 float32 channels
            raise InputError(f"{str(path)!r}: {size} bytes, more than a PFM within the limit of {MAX_PFM_PIXELS} pixels")
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    return decode_pfm(data, source=str(path))


def write_files_atomic(files: "dict[Path, bytes]") -> None:
    """Write several files all-or-nothing: each to a temporary name, then rename them all.

    If anything fails, the temporaries and the targets already renamed are
    removed, so either every file appears or none does.
    """
    tmps: list[Path] = []
    renamed: list[Path] = []
    try:
        for path, data in files.items():
            tmps.append(_temp_path(checked_path(path, "output", OutputError)))
            tmps[-1].write_bytes(data)
        for tmp, path in zip(tmps, files):
            os.replace(tmp, path)
            renamed.append(Path(path))
    except BaseException as exc:
        for p in tmps + renamed:
            with contextlib.suppress(OSError):
                p.unlink()
        if isinstance(exc, OSError):
            raise OutputError(f"cannot write outputs: {exc.strerror or exc}") from None
        raise
