"""Size limits checked before anything is decoded or allocated, in one place.

Every limit is in pixels (width x height) and is checked from a file's header where the format
has one, so a hostile header never makes a decoder allocate.
"""

from __future__ import annotations

from dtd_runtime.errors import InputError

#: default limit on an input image (``read_image``, ``StereoDepth(max_pixels=...)``, ``--max-pixels``)
DEFAULT_MAX_PIXELS = 50_000_000
#: largest GT map accepted (``dtd_runtime.io.gt``)
MAX_GT_PIXELS = 100_000_000
#: largest PFM accepted (``dtd_runtime.io.decode_pfm``)
MAX_PFM_PIXELS = 100_000_000
#: image files larger than this (bytes) are refused unread
MAX_IMAGE_FILE_BYTES = 1 << 30
#: GT files larger than this (bytes) are refused unread: a float32 map at MAX_GT_PIXELS plus headers
MAX_GT_FILE_BYTES = 4 * MAX_GT_PIXELS + (1 << 20)


def check_pixels(width: int, height: int, max_pixels: int, source: str = "", kind: str = "image") -> None:
    """Refuse a ``kind`` of ``width`` x ``height`` that is empty or holds more than ``max_pixels`` pixels.

    Raises :class:`~dtd_runtime.errors.InputError` naming ``source`` (a file, topic or argument;
    left out of the message when empty), the size and the limit.
    """
    where = f"{source}: " if source else ""
    if width <= 0 or height <= 0:
        raise InputError(f"{where}{kind} size {width}x{height} must be positive")
    if width * height > max_pixels:
        raise InputError(f"{where}{kind} of {width}x{height} pixels exceeds the limit of {max_pixels} pixels")
