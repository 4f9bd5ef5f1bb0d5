"""Ground-truth decoding (disparities are float32 pixels, positive, left-referenced; 0 marks invalid).

Encodings:

- ``png_u16_div256`` (KITTI, Oxford): ``d = uint16 / 256``, 0 invalid;
- ``png_u16_depth_div256`` (MS2 ``depth_filtered``): depth in metres ``= uint16 / 256``, 0 invalid;
- ``png_u8_div<N>`` (Middlebury 2001-2006, PNG or PGM): ``d = uint8 / N``, 0 invalid;
- ``pfm_float32`` (Middlebury 2014, ETH3D): read with :func:`dtd_runtime.io.decode_pfm`, inf invalid;
- ``npz_skimage``: ``np.load(f)["arr_0"]`` (``skimage.data.stereo_motorcycle``), NaN/inf invalid;
- ``npy_depth``: a float ``.npy`` depth map in metres, 0/NaN/inf invalid.

Sizes are checked against :data:`dtd_runtime.limits.MAX_GT_PIXELS` from the file header before
decoding where possible. Finding the GT of an evaluation dataset: :mod:`dtd_runtime.evaluation.datasets`.
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dtd_runtime.errors import InputError
from dtd_runtime.io.image import decode_image
from dtd_runtime.io.files import checked_path, decode_pfm
from dtd_runtime.limits import MAX_GT_FILE_BYTES, MAX_GT_PIXELS, check_pixels

#: the encodings :func:`decode_gt` understands (``png_u8_div<N>`` for any integer N >= 1)
ENCODINGS = ("png_u16_div256", "png_u16_depth_div256", "png_u8_div<N>", "pfm_float32", "npz_skimage", "npy_depth")
_U8_DIV = re.compile(r"^png_u8_div([1-9][0-9]{0,5})$")


@dataclass(frozen=True)
class GroundTruth:
    """A decoded GT map: float32 of shape (H, W), 0 where invalid; ``kind`` "disparity" (px) or "depth" (m)."""

    values: np.ndarray
    kind: str


def _decode_image(data: bytes, source: str) -> np.ndarray:
    image = decode_image(data, max_pixels=MAX_GT_PIXELS, source=source)  # size checked from the header
    if image.ndim == 3 and image.shape[2] >= 3 and np.array_equal(image[..., 0], image[..., 1]) and np.array_equal(image[..., 0], image[..., 2]):
        image = image[..., 0]  # grey stored as RGB
    if image.ndim != 2:
        raise InputError(f"{source}: GT image must have one channel, got shape {image.shape}")
    return image


_NPY_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


def check_npy_header(fh, available: int, source: str, max_values: int | None = MAX_GT_PIXELS) -> None:
    """Check an .npy header before loading: at most ``max_values`` values, and no more data announced
    than the ``available`` bytes (so loading never allocates beyond the file's size)."""
    start = fh.tell()
    version = np.lib.format.read_magic(fh)
    reader = _NPY_HEADER_READERS.get(version)
    if reader is None:
        raise InputError(f"{source}: .npy format version {version[0]}.{version[1]} is not supported (expected 1.0 or 2.0)")
    shape, _, dtype = reader(fh, max_header_size=10_000)
    count = math.prod(shape)
    if max_values is not None and count > max_values:
        raise InputError(f"{source}: array of shape {shape} exceeds the limit of {max_values} pixels")
    needed = count * dtype.itemsize
    if available - (fh.tell() - start) < needed:
        raise InputError(f"{source}: .npy data truncated (shape {shape} of {dtype} needs {needed} bytes)")


def _load_npy(data: bytes, source: str, npz: bool) -> np.ndarray:
    try:
        if npz and data[:2] == b"PK":
            import zipfile

            with zipfile.ZipFile(io.BytesIO(data)) as archive:
                info = next((i for i in archive.infolist() if i.filename == "arr_0.npy"), None)
                if info is not None:
                    with archive.open(info) as member:
                        check_npy_header(member, info.file_size, source)
        elif data[:6] == b"\x93NUMPY":
            check_npy_header(io.BytesIO(data), len(data), source)
        loaded = np.load(io.BytesIO(data), allow_pickle=False)
        if npz:
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                raise InputError(f"{source}: expected an .npz archive with 'arr_0', got a plain array")
            if "arr_0" not in loaded.files:
                raise InputError(f"{source}: .npz has no 'arr_0' (found {loaded.files[:5]})")
            return loaded["arr_0"]
        if not isinstance(loaded, np.ndarray):
            raise InputError(f"{source}: expected a .npy array, got an .npz archive")
        return loaded
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - numpy's header parser raises ValueError, SyntaxError, tokenize.TokenError, BadZipFile, ...
        raise InputError(f"{source}: not a readable numpy file ({type(exc).__name__}: {exc})") from None


def as_map(values: np.ndarray, source: str) -> np.ndarray:
    """A decoded GT array as float32 (H, W) within the pixel limit, NaN/inf/negative set to 0 (invalid)."""
    arr = np.asarray(values)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2 or arr.size == 0:
        raise InputError(f"{source}: expected a 2-D GT map (H, W), got shape {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise InputError(f"{source}: expected a numeric GT map, got dtype {arr.dtype}")
    check_pixels(arr.shape[1], arr.shape[0], MAX_GT_PIXELS, source)
    with np.errstate(over="ignore", invalid="ignore"):  # values beyond float32 become inf, then invalid
        out = arr.astype(np.float32)
        out[~np.isfinite(out) | (out < 0)] = 0.0  # NaN, inf and negatives are invalid
    return out


def decode_gt(data: bytes, encoding: str, *, source: str = "GT") -> GroundTruth:
    """Decode GT file bytes in ``encoding`` (see :data:`ENCODINGS`). Raises only :class:`InputError`."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InputError(f"{source}: expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if encoding in ("png_u16_div256", "png_u16_depth_div256"):
        image = _decode_image(data, source)
        if image.dtype != np.uint16:
            raise InputError(f"{source}: {encoding} needs a 16-bit image, got {image.dtype}")
        return GroundTruth(image.astype(np.float32) / 256.0, "disparity" if encoding == "png_u16_div256" else "depth")
    match = _U8_DIV.match(encoding) if isinstance(encoding, str) else None
    if match is not None:
        image = _decode_image(data, source)
        if image.dtype != np.uint8:
            raise InputError(f"{source}: {encoding} needs an 8-bit image, got {image.dtype}")
        return GroundTruth(image.astype(np.float32) / float(match.group(1)), "disparity")
    if encoding == "pfm_float32":
        return GroundTruth(as_map(decode_pfm(data, source=source), source), "disparity")
    if encoding == "npz_skimage":
        return GroundTruth(as_map(_load_npy(data, source, npz=True), source), "disparity")
    if encoding == "npy_depth":
        return GroundTruth(as_map(_load_npy(data, source, npz=False), source), "depth")
    raise InputError(f"{source}: unknown GT encoding {encoding!r}; expected one of {', '.join(ENCODINGS)}")


def guess_encoding(path: str | Path) -> str:
    """The encoding implied by a GT file name; 8-bit PNGs need an explicit ``png_u8_div<N>``."""
    name = checked_path(path, "GT", InputError).name.lower()
    if name.endswith(".pfm"):
        return "pfm_float32"
    if name.endswith(".npz"):
        return "npz_skimage"
    if name.endswith(".npy"):
        return "npy_depth"
    if name.endswith(".png"):
        return "png_u16_div256"
    raise InputError(f"{path}: unknown GT encoding for this file type; expected .png (uint16/256), .pfm, .npz or a depth .npy")


def read_gt(path: str | Path, encoding: str | None = None) -> GroundTruth:
    """Read a GT file; ``encoding`` defaults to :func:`guess_encoding`. Raises :class:`InputError`."""
    p = checked_path(path, "GT", InputError)
    encoding = encoding or guess_encoding(p)
    try:
        if p.stat().st_size > MAX_GT_FILE_BYTES:
            raise InputError(f"{str(path)!r}: {p.stat().st_size} bytes, larger than the GT file limit of {MAX_GT_FILE_BYTES}")
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read GT {str(path)!r}: {exc.strerror or exc}") from None
    return decode_gt(data, encoding, source=str(path))


def open_depth_stack(path: str | Path) -> np.ndarray:
    """A stacked GT depth file [N, H, W] (float, metres; the RobotCar layout), memory-mapped."""
    try:
        stack = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - see _load_npy
        raise InputError(f"cannot read GT depth file {str(path)!r}: {exc} (pickled object arrays are refused; save a float array [N, H, W])") from None
    if not isinstance(stack, np.ndarray) or stack.ndim != 3 or stack.dtype.kind != "f":
        raise InputError(f"{path}: expected float depths [N, H, W], got {getattr(stack, 'dtype', '?')} of shape {getattr(stack, 'shape', '?')}")
    return stack
