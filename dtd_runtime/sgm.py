"""The classical baseline: OpenCV StereoSGBM configured as 8-path semi-global matching.

``mode=cv2.STEREO_SGBM_MODE_HH`` aggregates costs along all 8 directions (the
full SGM of Hirschmueller 2008); the default ``MODE_SGBM`` uses only 5 and
``SGBM_3WAY`` 3. Matching runs on the grayscale image (``cn = 1``), so gray,
RGB and RGBA inputs are treated alike, with the smoothness penalties of the
OpenCV samples: ``P1 = 8 * cn * block_size**2`` for disparity changes of
1 px and ``P2 = 32 * cn * block_size**2`` for larger jumps.

StereoSGBM matches 8-bit images only: inputs are normalised to [0, 1] first
(:func:`dtd_runtime.io.image.to_float_rgb`) and quantised to 8-bit gray, so a
16-bit input loses its low bits here (the ONNX backend keeps them).

A new matcher is created per call: OpenCV's matcher keeps scratch buffers on
itself, so sharing one between threads is unsafe, and creating it is cheap.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dtd_runtime.errors import InputError


@dataclass(frozen=True)
class SGMParams:
    """Parameters of :func:`sgm_disparity` (OpenCV StereoSGBM names in brackets)."""

    #: smallest disparity searched, px [minDisparity]
    min_disparity: int = 0
    #: number of disparities searched, a multiple of 16 [numDisparities]; the
    #: leftmost ``min_disparity + num_disparities`` columns get no match
    num_disparities: int = 128
    #: odd matching window side, px [blockSize]
    block_size: int = 5
    #: max left-right consistency difference, px; < 0 disables the check [disp12MaxDiff]
    disp12_max_diff: int = 1
    #: best cost must beat the second best by this many percent [uniquenessRatio]
    uniqueness_ratio: int = 10
    #: connected blobs of fewer pixels are removed as speckles; 0 disables [speckleWindowSize]
    speckle_window_size: int = 100
    #: max disparity variation inside a blob, px (multiplied by 16 for OpenCV) [speckleRange]
    speckle_range: int = 2
    #: clip of the x-derivative prefilter [preFilterCap]
    prefilter_cap: int = 63
    #: aggregation mode; MODE_HH = all 8 paths [mode]
    mode: int = cv2.STEREO_SGBM_MODE_HH

    def __post_init__(self) -> None:
        for name in ("min_disparity", "num_disparities", "block_size", "disp12_max_diff", "uniqueness_ratio",
                     "speckle_window_size", "speckle_range", "prefilter_cap", "mode"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
                raise InputError(f"SGMParams.{name}={value!r} must be an integer")
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise InputError(f"num_disparities={self.num_disparities} must be a positive multiple of 16")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise InputError(f"block_size={self.block_size} must be odd and >= 1")

    @property
    def p1(self) -> int:
        """Penalty for a disparity change of 1 px between neighbours (8 * cn * bs^2, cn = 1)."""
        return 8 * self.block_size ** 2

    @property
    def p2(self) -> int:
        """Penalty for larger disparity changes (32 * cn * bs^2, cn = 1)."""
        return 32 * self.block_size ** 2

    @property
    def min_width(self) -> int:
        """Narrowest image matched: the search range plus one window."""
        return self.min_disparity + self.num_disparities + self.block_size


def to_gray_u8(image: np.ndarray) -> np.ndarray:
    """float RGB [0, 1] of shape (H, W, 3) to uint8 gray (H, W)."""
    gray = image @ np.array([0.299, 0.587, 0.114], np.float32)  # [H, W]
    return np.clip(gray * 255.0 + 0.5, 0, 255).astype(np.uint8)


def sgm_disparity(left: np.ndarray, right: np.ndarray, params: SGMParams = SGMParams()) -> tuple[np.ndarray, np.ndarray]:
    """SGM on a rectified pair of float RGB [0, 1] images of shape (H, W, 3).

    Returns (disparity float32 px of shape (H, W), positive, left-referenced,
    0 where invalid; mask bool (H, W), True where a match passed the checks).
    """
    if np.shape(left) != np.shape(right) or np.ndim(left) != 3 or np.shape(left)[2] != 3:
        raise InputError(f"SGM needs two float RGB images (H, W, 3) of the same shape, got {np.shape(left)} and {np.shape(right)}")
    if left.shape[1] < params.min_width:
        raise InputError(f"image width {left.shape[1]} too small for SGM with {params.num_disparities} "
                         f"disparities (needs >= {params.min_width} px)")
    matcher = cv2.StereoSGBM_create(
        minDisparity=params.min_disparity, numDisparities=params.num_disparities, blockSize=params.block_size,
        P1=params.p1, P2=params.p2, disp12MaxDiff=params.disp12_max_diff, preFilterCap=params.prefilter_cap,
        uniquenessRatio=params.uniqueness_ratio, speckleWindowSize=params.speckle_window_size,
        speckleRange=params.speckle_range, mode=params.mode)
    raw = matcher.compute(to_gray_u8(left), to_gray_u8(right))  # int16 [H, W], 16 * disparity
    mask = raw >= params.min_disparity * 16
    disp = np.where(mask, raw.astype(np.float32) / 16.0, np.float32(0)).astype(np.float32)
    mask &= disp > 0
    return disp, mask
