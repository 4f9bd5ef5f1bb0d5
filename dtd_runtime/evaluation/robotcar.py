"""The Oxford RobotCar rig and the DTD authors' conventions on it, in one place (numpy-free).

Camera: the Bumblebee XB3 wide pair of the RobotCar SDK (``models/stereo_wide_*.txt``), raw frames
of 960 x 1280 px. The authors keep the top 4/5 of the rows (768 of 960; the car bonnet fills the
rest) for training and testing, and their network works in "reference" units: depth =
100 / (disparity + 1e-6) with a unit baseline, warped with fx = 245.761 px at 320 px wide.
"""

from __future__ import annotations

#: focal length fx = fy of the rectified wide pair, px at the raw 1280 px width (SDK value)
FX_PX = 983.044006
#: principal point, px at the raw 1280 x 960 size (SDK values)
CX_PX = 643.646973
CY_PX = 493.378998
#: baseline of the wide pair, metres
BASELINE_M = 0.239983
#: (H, W) of a raw frame, px
RAW_SIZE = (960, 1280)
WIDTH = RAW_SIZE[1]

#: the authors keep this fraction of the rows, from the top (the car bonnet fills the bottom fifth)
KEEP_FRACTION = 0.8
#: rows kept of a raw frame: keep_top_rows(960)
KEEP_ROWS = 768
#: (H, W) after the crop
CROPPED_SIZE = (KEEP_ROWS, WIDTH)

#: fx as the authors' code writes it (983.044, SDK value rounded)
FX_PX_ROUNDED = 983.044
#: network width of the authors' RobotCar model, px
REFERENCE_WIDTH = 320
#: fx at REFERENCE_WIDTH in the authors' warp: 983.044 / 4 (1280 / 320), exactly 245.761
REFERENCE_FOCAL_PX = FX_PX_ROUNDED / 4
#: reference units: depth = REFERENCE_DEPTH_SCALE / (disp + 1e-6), in baseline units
REFERENCE_DEPTH_SCALE = 100.0
#: the authors' test script: depth in metres = AUTHORS_SCALE_FACTOR / (disp + 1e-6)
#: (100 x the 0.239983 m baseline, as they round it)
AUTHORS_SCALE_FACTOR = 23.998


def keep_top_rows(height: int) -> int:
    """Rows kept from the top of an image ``height`` rows tall: ``(4 * height) // 5``, as the authors
    crop (960 -> 768)."""
    return (4 * int(height)) // 5
