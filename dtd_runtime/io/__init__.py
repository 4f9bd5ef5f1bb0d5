"""Files in and out: images, ground truth, the output encoders, atomic writes and progress bars.

:mod:`~dtd_runtime.io.files` (atomic writes, PFM, path checks), :mod:`~dtd_runtime.io.image`
(decoding and preparing stereo images), :mod:`~dtd_runtime.io.gt` (ground-truth depth and
disparity files), :mod:`~dtd_runtime.io.outputs` (disparity/depth/mask/PLY encoders),
:mod:`~dtd_runtime.io.pairs` (the stereo pairs of dtd-infer's inputs), :mod:`~dtd_runtime.io.ms2` (the
KAIST MS2 folder layout) and :mod:`~dtd_runtime.io.progress` (tqdm bars on stderr).
"""

from dtd_runtime.io.files import (atomic_output, checked_path, decode_pfm, read_pfm, write_bytes_atomic,
                                  write_files_atomic)
from dtd_runtime.io.gt import GroundTruth, decode_gt, read_gt
from dtd_runtime.io.image import decode_image, pair_float_rgb, read_image, resize_bilinear, to_float_rgb
from dtd_runtime.io.outputs import (colorize_disparity, encode_disparity_png16, encode_mask_png, encode_npy,
                                    encode_pfm, encode_ply, encode_preview_png, point_cloud)
from dtd_runtime.io.progress import progress_bar, progress_write

__all__ = ["GroundTruth", "atomic_output", "checked_path", "colorize_disparity", "decode_gt", "decode_image",
           "decode_pfm", "encode_disparity_png16", "encode_mask_png", "encode_npy", "encode_pfm", "encode_ply",
           "encode_preview_png", "pair_float_rgb", "point_cloud", "progress_bar", "progress_write", "read_gt",
           "read_image", "read_pfm", "resize_bilinear", "to_float_rgb", "write_bytes_atomic", "write_files_atomic"]
