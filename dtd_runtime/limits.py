"""Size limits checked before anything is decoded or allocated, in one place.

Every limit is in pixels (width x height) and is checked from a file's header where the format
has one, so a hostile header never makes a decoder allocate.
"""

from __future__ import annotations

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
