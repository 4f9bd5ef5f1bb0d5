"""The RobotCar rig constants and the authors' conventions agree with each other and with the numbers
the authors' code writes out."""

from __future__ import annotations

from pathlib import Path

import pytest

from dtd_runtime import limits
from dtd_runtime.evaluation import robotcar


@pytest.mark.parametrize("height, kept", [(960, 768), (820, 656), (5, 4), (4, 3), (1, 0)])
def test_keep_top_rows_is_the_authors_integer_crop(height, kept):
    assert robotcar.keep_top_rows(height) == kept == (4 * height) // 5


def test_robotcar_conventions():
    assert robotcar.keep_top_rows(robotcar.RAW_SIZE[0]) == robotcar.KEEP_ROWS
    assert robotcar.CROPPED_SIZE == (768, 1280)
    assert robotcar.KEEP_FRACTION * robotcar.RAW_SIZE[0] == robotcar.KEEP_ROWS
    assert robotcar.REFERENCE_FOCAL_PX == 245.761  # exactly what the authors' warp writes
    assert robotcar.FX_PX * robotcar.REFERENCE_WIDTH / robotcar.WIDTH == pytest.approx(245.761, abs=1e-5)
    # their test script's depth factor is 100 x the baseline, rounded to 3 decimals
    assert robotcar.AUTHORS_SCALE_FACTOR == round(robotcar.REFERENCE_DEPTH_SCALE * robotcar.BASELINE_M, 3)


def test_pixel_limits_in_one_place():
    from dtd_runtime import stereo
    from dtd_runtime.io import gt
    from dtd_runtime.io import image
    from dtd_runtime.io import files as io

    assert image.DEFAULT_MAX_PIXELS is limits.DEFAULT_MAX_PIXELS is stereo.DEFAULT_MAX_PIXELS
    assert gt.MAX_GT_PIXELS is limits.MAX_GT_PIXELS and io.MAX_PFM_PIXELS is limits.MAX_PFM_PIXELS


def test_the_package_version_is_pyproject_s():
    import tomllib

    from dtd_runtime import __version__

    project = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["project"]
    assert __version__ == project["version"]
