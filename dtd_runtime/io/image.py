"""Image reading with size limits, normalisation for the network, and resizing.

Reading: the file is read with numpy (so paths with spaces or non-ASCII
characters work everywhere) and decoded with ``cv2.imdecode``. Only PNG,
JPEG, BMP, PNM (P1-P6), TIFF (classic and BigTIFF) and WebP are accepted;
for each the image size is parsed from the header and checked against
``max_pixels`` before any pixel is decoded. Any other content (JPEG 2000,
OpenEXR, HDR, PAM, GIF, ...) is refused unread, so no decoder allocates from
a header this module has not checked. Truncated PNG (no ``IEND``) and JPEG
(no ``EOI`` marker) files are refused, since decoders fill their missing rows
silently. Arrays come back as uint8 or uint16 of shape (H, W) gray,
(H, W, 3) RGB or (H, W, 4) RGBA (channel order RGB, not OpenCV's BGR).

Normalisation (:func:`to_float_rgb`): uint8 is divided by 255; uint16 by
``2**bits - 1`` where ``bits`` is given, or else the smallest of 8, 10, 12, 14,
16 that holds the largest value of the images normalised together
(:func:`pair_float_rgb` for a stereo pair; a 12-bit
sensor stored in uint16 maps to [0, 1] like an 8-bit one); floats must be
finite and are clipped to [0, 1]. Alpha is dropped; gray is replicated to 3
channels.

Resizing: :func:`resize_bilinear` (OpenCV's bilinear sampling in numpy, float maps).

Output encoders (PNG16, preview, PLY, PFM, ...): :mod:`dtd_runtime.io.outputs`.
"""

from __future__ import annotations

import os
import struct

import cv2
import numpy as np

from dtd_runtime.errors import InputError
from dtd_runtime.io.files import checked_path
from dtd_runtime.limits import DEFAULT_MAX_PIXELS, MAX_IMAGE_FILE_BYTES, check_pixels

_BIT_DEPTHS = (8, 10, 12, 14, 16)


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        i += 2 + length
    return None


def _pnm_size(data: bytes) -> tuple[int, int] | None:
    tokens: list[bytes] = []
    for line in data[:1024].split(b"\n"):
        tokens += line.split(b"#")[0].split()
        if len(tokens) >= 3:
            break
    try:
        return int(tokens[1]), int(tokens[2])
    except (IndexError, ValueError):
        return None


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    """(ImageWidth, ImageLength) of the first IFD of a classic or Big TIFF, or None."""
    order = "<" if data[:2] == b"II" else ">"
    try:
        (magic,) = struct.unpack(order + "H", data[2:4])
        if magic == 42:
            (ifd,) = struct.unpack(order + "I", data[4:8])
            (count,) = struct.unpack(order + "H", data[ifd:ifd + 2])
            entries, size, head = ifd + 2, 12, (order + "HHI", 8)
        elif magic == 43:
            (ifd,) = struct.unpack(order + "Q", data[8:16])
            (count,) = struct.unpack(order + "Q", data[ifd:ifd + 8])
            entries, size, head = ifd + 8, 20, (order + "HHQ", 12)
        else:
            return None
        found: dict[int, int] = {}
        for k in range(min(count, 4096)):
            at = entries + k * size
            tag, typ, n = struct.unpack(head[0], data[at:at + head[1]])
            if tag in (256, 257) and n == 1 and typ in (3, 4, 16):
                fmt = {3: "H", 4: "I", 16: "Q"}[typ]
                (found[tag],) = struct.unpack(order + fmt, data[at + head[1]:at + head[1] + struct.calcsize(fmt)])
            if 256 in found and 257 in found:
                return found[256], found[257]
    except struct.error:  # the header runs past the end of the data
        return None
    return None


def _webp_size(data: bytes) -> tuple[int, int] | None:
    """Canvas size of a WebP (VP8, VP8L or VP8X chunk), or None."""
    if len(data) < 30:
        return None
    chunk, body = data[12:16], data[20:30]
    if chunk == b"VP8X":
        return 1 + int.from_bytes(body[4:7], "little"), 1 + int.from_bytes(body[7:10], "little")
    if chunk == b"VP8L" and body[0] == 0x2F:
        bits = int.from_bytes(body[1:5], "little")
        return 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF)
    if chunk == b"VP8 " and body[3:6] == b"\x9d\x01\x2a":
        w, h = struct.unpack("<HH", body[6:10])
        return w & 0x3FFF, h & 0x3FFF
    return None


#: formats :func:`decode_image` accepts; anything else is refused before decoding
FORMATS = ("PNG", "JPEG", "BMP", "PNM", "TIFF", "WebP")


def header_size(data: bytes) -> tuple[str, tuple[int, int] | None]:
    """(format, (width, height) from the header or None) without decoding pixels.

    The format is one of :data:`FORMATS` or ``"other"``.
    """
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if len(data) >= 24 and data[12:16] == b"IHDR":
            return "PNG", struct.unpack(">II", data[16:24])
        return "PNG", None
    if data[:2] == b"\xff\xd8":
        return "JPEG", _jpeg_size(data)
    if data[:2] == b"BM" and len(data) >= 26:
        w, h = struct.unpack("<ii", data[18:26])
        return "BMP", (abs(w), abs(h))
    if len(data) >= 2 and data[:1] == b"P" and data[1:2] in b"123456":
        return "PNM", _pnm_size(data)
    if data[:4] in (b"II*\0", b"MM\0*", b"II+\0", b"MM\0+"):
        return "TIFF", _tiff_size(data)
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "WebP", _webp_size(data)
    return "other", None


def decode_image(data: bytes, *, max_pixels: int = DEFAULT_MAX_PIXELS, source: str = "image") -> np.ndarray:
    """Decode image bytes to uint8/uint16 gray, RGB or RGBA; see the module docstring."""
    if not data:
        raise InputError(f"{source}: file is empty")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InputError(f"{source}: expected bytes, got {type(data).__name__}")
    data = bytes(data)
    fmt, size = header_size(data)
    if fmt == "other":
        raise InputError(f"{source}: not an image file in a supported format ({', '.join(FORMATS)})")
    if size is None:
        raise InputError(f"{source}: {fmt} header is truncated or malformed")
    check_pixels(size[0], size[1], max_pixels, source)
    if fmt == "PNG" and b"IEND" not in data[-32:]:
        raise InputError(f"{source}: PNG file is truncated (no IEND chunk)")
    if fmt == "JPEG" and b"\xff\xd9" not in data[-1024:]:
        raise InputError(f"{source}: JPEG file is truncated (no end-of-image marker)")
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise InputError(f"{source}: cannot decode image ({str(exc).strip().splitlines()[-1]})") from None
    if img is None or img.size == 0:
        raise InputError(f"{source}: {fmt} file is corrupt")
    check_pixels(img.shape[1], img.shape[0], max_pixels, source)
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{source}: {img.dtype} images are not supported (expected 8 or 16 bits per channel)")
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
        else:
            raise InputError(f"{source}: {img.shape[2]} channels are not supported")
    return np.ascontiguousarray(img)


def read_image(path: str | os.PathLike, *, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Read an image file; raises :class:`InputError` naming the file and the problem."""
    p = checked_path(path, "image", InputError)
    try:
        if not p.is_file():
            raise InputError(f"{str(path)!r}: no such file" if not p.exists() else f"{str(path)!r}: not a file")
        if p.stat().st_size > MAX_IMAGE_FILE_BYTES:
            raise InputError(f"{str(path)!r}: file larger than {MAX_IMAGE_FILE_BYTES} bytes")
        data = np.fromfile(p, np.uint8).tobytes()
    except OSError as exc:
        raise InputError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    return decode_image(data, max_pixels=max_pixels, source=str(path))


def uint16_bits(*images: np.ndarray) -> int:
    """Smallest of 8, 10, 12, 14, 16 bits holding every value of the uint16 ``images``."""
    peak = max(int(im.max()) if im.size else 0 for im in images)
    return next(b for b in _BIT_DEPTHS if peak < (1 << b))


def pair_float_rgb(left: np.ndarray, right: np.ndarray, *, bits: int | None = None,
                   color_order: str = "rgb") -> tuple[np.ndarray, np.ndarray]:
    """A checked pair as float32 RGB in [0, 1], each of shape (H, W, 3) (:func:`to_float_rgb`); a uint16
    pair shares one bit depth: ``bits``, or else the smallest holding both (:func:`uint16_bits`)."""
    if left.dtype == np.uint16 and bits is None:
        bits = uint16_bits(left, right)
    return (to_float_rgb(left, bits=bits, color_order=color_order),
            to_float_rgb(right, bits=bits, color_order=color_order))


def check_image(image: np.ndarray, name: str) -> np.ndarray:
    """Validate an image array (uint8/uint16/float, gray/RGB/RGBA); returns it as (H, W, C)."""
    if not isinstance(image, np.ndarray):
        raise InputError(f"{name}: expected a numpy array, got {type(image).__name__}")
    if image.ndim == 2:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
        raise InputError(f"{name}: shape {image.shape}, expected (H, W), (H, W, 3) or (H, W, 4)")
    if image.dtype not in (np.uint8, np.uint16) and not np.issubdtype(image.dtype, np.floating):
        raise InputError(f"{name}: dtype {image.dtype}, expected uint8, uint16 or float in [0, 1]")
    if np.issubdtype(image.dtype, np.floating) and not np.all(np.isfinite(image)):
        raise InputError(f"{name}: float image contains NaN or inf")
    return image


def to_float_rgb(image: np.ndarray, *, bits: int | None = None, color_order: str = "rgb") -> np.ndarray:
    """Normalise a checked (H, W[, C]) image to float32 RGB in [0, 1] of shape (H, W, 3)."""
    if image.ndim == 2:
        image = image[:, :, None]
    if image.dtype == np.uint8:
        out = image.astype(np.float32) / 255.0
    elif image.dtype == np.uint16:
        b = bits if bits is not None else uint16_bits(image)
        out = image.astype(np.float32) / float((1 << b) - 1)
    else:
        with np.errstate(over="ignore"):  # beyond float32 becomes +-inf, clipped to [0, 1] below
            out = image.astype(np.float32)
    out = np.clip(out, 0.0, 1.0)
    channels = out.shape[2]
    if channels == 1:
        return np.repeat(out, 3, axis=2)
    out = out[:, :, :3]
    if color_order == "bgr":
        out = out[:, :, ::-1]
    return np.ascontiguousarray(out)


def _axis_weights(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source indices and weights of a 1-D bilinear resize with half-pixel centres (OpenCV's)."""
    x = (np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out) - 0.5
    x = np.clip(x, 0.0, n_in - 1)
    i0 = np.floor(x).astype(np.intp)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, x - i0


def resize_bilinear(array: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Resize a float map of shape (h, w) to ``shape`` = (H, W), bilinear, values not rescaled.

    Same sampling as ``cv2.resize(..., interpolation=cv2.INTER_LINEAR)`` (half-pixel centres,
    edge clamp), to float32 rounding. Returns float32 of shape (H, W).
    """
    arr = np.asarray(array)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise InputError(f"resize_bilinear: expected a 2-D map, got shape {arr.shape}")
    height, width = int(shape[0]), int(shape[1])
    if height < 1 or width < 1:
        raise InputError(f"resize_bilinear: target size {shape} must be positive")
    if arr.shape == (height, width):
        return arr.astype(np.float32, copy=False)
    y0, y1, fy = _axis_weights(arr.shape[0], height)
    x0, x1, fx = _axis_weights(arr.shape[1], width)
    src = arr.astype(np.float64, copy=False)
    rows = src[y0] * (1.0 - fy)[:, None] + src[y1] * fy[:, None]  # [H, w]
    return (rows[:, x0] * (1.0 - fx) + rows[:, x1] * fx).astype(np.float32)  # [H, W]
