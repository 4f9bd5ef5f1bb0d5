"""Oxford RobotCar SDK stereo camera models -> StereoCalibration fields (rectified pairs)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dtd_runtime.calibration._checks import _finite_matrix
from dtd_runtime.errors import CalibrationError


def robotcar_rows(text: str) -> list[list[float]] | None:
    """The 5 rows of 4 numbers of a RobotCar camera model, or None when ``text`` is not one."""
    try:
        rows = [[float(x) for x in line.split()] for line in text.splitlines() if line.strip()]
    except ValueError:
        return None
    if len(rows) == 5 and all(len(r) == 4 for r in rows):
        return rows
    return None


def read_robotcar(path: Path, text: str, source: str) -> dict[str, Any]:
    """StereoCalibration fields of an Oxford RobotCar SDK camera model pair (``*_left.txt`` / ``*_right.txt``:
    ``fx fy cx cy`` then the 4x4 ``G_camera_image``); the baseline is the distance between their translations."""
    name = path.name
    if "left" in name:
        other = path.with_name(name.replace("left", "right"))
    elif "right" in name:
        other = path.with_name(name.replace("right", "left"))
    else:
        raise CalibrationError(f"{source}: RobotCar camera model name must contain 'left' or 'right' "
                               "(e.g. stereo_wide_left.txt) to find its pair")
    try:
        other_text = other.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{source}: the RobotCar stereo pair model {str(other)!r} cannot be read "
                               f"({getattr(exc, 'strerror', None) or exc})") from None
    other_rows = robotcar_rows(other_text)
    if other_rows is None:
        raise CalibrationError(f"{other}: not a RobotCar camera model (expected 'fx fy cx cy' and a 4x4 matrix)")
    left, right = (robotcar_rows(text), other_rows) if "left" in name else (other_rows, robotcar_rows(text))
    fx, fy, cx, cy = left[0]
    G_left = _finite_matrix("G_camera_image", left[1:], (4, 4), source)
    G_right = _finite_matrix("G_camera_image", right[1:], (4, 4), str(other))
    if abs(right[0][0] - fx) > 1e-3 * abs(fx):
        raise CalibrationError(f"{source}: left and right focal lengths differ ({fx} vs {right[0][0]}); "
                               "RobotCar stereo images are expected rectified")
    with np.errstate(over="ignore", invalid="ignore"):  # an overflowing baseline is inf, refused below
        baseline = float(np.linalg.norm(G_right[:3, 3] - G_left[:3, 3]))
    return dict(fx=fx, baseline=baseline, doffs=right[0][2] - cx, cx=cx, cy=cy, source=source)
