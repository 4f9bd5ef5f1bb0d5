"""The KAIST MS2 benchmark as the DTD authors evaluate it (Table II of the paper), in one place.

Their protocol (``datasets/ms2/depth_test_dataloader.py`` and ``read_depth.py`` of madhubabuv/dtd):

- the split: ``test_night_list.txt`` (sequence names, one per line), a model trained on RobotCar;
- images and GT centre-cropped to 384 x 640 (:func:`centre_crop`: 48 rows off the top and off the
  bottom of the 480 x 640 rgb frames, no column);
- GT = ``proj_depth/<seq>/rgb/depth_filtered/<id>.png`` / 256, metres, 0 = no GT; scored to 50 m
  with the paper's U and W metrics (:mod:`dtd_runtime.evaluation.metrics`, unchanged);
- the network at half that resolution (192 x 320) with K scaled by 0.5, after overriding cx with
  :data:`AUTHORS_CX_PX`.

Here the runtime does the resizing: :class:`dtd_runtime.stereo.StereoDepth` resizes the 384 x 640
crop to the model's input size, rescales the disparity it returns by (640 / network width) and
resizes it back to 384 x 640, so depth is fx * B / d with fx of the full-resolution ``K_rgbL`` and d
in full-resolution pixels: the same depth as fx/2 * B / (d/2) at half resolution. SGM matches the
crop at full resolution. Neither scaling K by 0.5 nor the cx override changes any depth: depth from
disparity uses fx and the baseline only, never cx. The override would matter only where cx is used
(a point cloud, a warp); the evaluation uses neither, and ``dtd-infer`` on a sequence keeps the
file's own cx (and the whole uncropped frame).
"""

from __future__ import annotations

import numpy as np

from dtd_runtime.errors import InputError

#: (H, W) the authors centre-crop images and GT to
CROP_SIZE = (384, 640)
#: the split that reproduces Table II; the first of these names present in the root is the default
DEFAULT_SPLITS = ("test_night_list.txt", "test_nighttime_list.txt")  # the official name, the authors' own copy
#: the principal point the authors' dataloader writes over K_rgbL[0, 2] before scaling K by 0.5 (px at 640 wide);
#: recorded here, used nowhere: no depth depends on cx (see the module docstring)
AUTHORS_CX_PX = 303.03


def crop_window(shape: tuple[int, ...], size: tuple[int, int] = CROP_SIZE) -> tuple[slice, slice]:
    """Rows and columns of the centre ``size`` = (h, w) window of an image of ``shape`` (H, W, ...),
    as the authors' ``center_crop``: top = (H - h) // 2, left = (W - w) // 2."""
    height, width = int(shape[0]), int(shape[1])
    h, w = size
    if height < h or width < w:
        raise InputError(f"image of {width}x{height} px is smaller than the {w}x{h} centre crop of the MS2 protocol")
    top, left = (height - h) // 2, (width - w) // 2
    return slice(top, top + h), slice(left, left + w)


def centre_crop(array: np.ndarray, size: tuple[int, int] = CROP_SIZE) -> np.ndarray:
    """The centre ``size`` window of an image or map (H, W[, C]): 480 x 640 -> rows 48:432."""
    rows, cols = crop_window(array.shape, size)
    return array[rows, cols]
