"""Kalibr ``camchain.yaml`` -> StereoCalibration fields (cam0 left, cam1 right, pinhole cameras)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from dtd_runtime.calibration._checks import _distortion, _image_size, _positive, _rotation
from dtd_runtime.calibration.formats._yaml import numbers, safe_yaml
from dtd_runtime.calibration.rectify import rig_fields
from dtd_runtime.errors import CalibrationError

#: Kalibr distortion model -> lens model of StereoCalibration
KALIBR_DISTORTION_MODELS = {"radtan": "pinhole", "equidistant": "fisheye", "none": "pinhole"}
#: most numbers one calibration value may hold (matrices here are at most 4x4)


def _kalibr_camera(data: Mapping, name: str, source: str) -> tuple[np.ndarray, np.ndarray, str, tuple[int, int]]:
    """(K [3, 3], D, lens model, (width, height)) of Kalibr camera ``name``."""
    cam = data.get(name)
    if not isinstance(cam, Mapping):
        raise CalibrationError(f"{source}: Kalibr camchain lacks {name} (a stereo pair needs cam0 and cam1)")
    model = cam.get("camera_model", "pinhole")
    if model != "pinhole":
        raise CalibrationError(f"{source}: {name}.camera_model={model!r} is not supported (expected pinhole)")
    dist = cam.get("distortion_model", "none")
    if not isinstance(dist, str) or dist not in KALIBR_DISTORTION_MODELS:
        raise CalibrationError(f"{source}: {name}.distortion_model={dist!r} is not supported (expected one of "
                               f"{', '.join(KALIBR_DISTORTION_MODELS)})")
    lens = KALIBR_DISTORTION_MODELS[dist]
    fu, fv, pu, pv = numbers(f"{name}.intrinsics", cam.get("intrinsics"), (4,), source)
    _positive(f"{name}.intrinsics fu", fu, source)
    _positive(f"{name}.intrinsics fv", fv, source)
    coeffs = cam.get("distortion_coeffs") or None
    D = _distortion(f"{name}.distortion_coeffs", None if coeffs is None or dist == "none" else
                    numbers(f"{name}.distortion_coeffs", coeffs, None, source), lens, source)
    res = numbers(f"{name}.resolution", cam.get("resolution"), (2,), source)
    K = np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1]])
    return K, D, lens, _image_size(res, f"{source}: {name}.resolution")


def read_kalibr(text: str, source: str) -> dict[str, Any]:
    """StereoCalibration fields of a Kalibr ``camchain.yaml``: cam0 left, cam1 right, ``cam1.T_cn_cnm1`` =
    cam1 from cam0 (metres)."""
    data = safe_yaml(text, source)
    if not isinstance(data, Mapping):
        raise CalibrationError(f"{source}: not a Kalibr camchain (expected cam0 and cam1 entries)")
    K0, D0, lens0, size0 = _kalibr_camera(data, "cam0", source)
    K1, D1, lens1, size1 = _kalibr_camera(data, "cam1", source)
    if size0 != size1:
        raise CalibrationError(f"{source}: cam0.resolution {list(size0)} and cam1.resolution {list(size1)} differ")
    if lens0 != lens1:
        raise CalibrationError(f"{source}: cam0 and cam1 distortion models differ ({lens0} vs {lens1})")
    key = "cam1.T_cn_cnm1"
    T = numbers(key, data["cam1"].get("T_cn_cnm1"), (4, 4), source)  # [4, 4] X_cam1 = T X_cam0
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise CalibrationError(f"{source}: {key} last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    _rotation(f"{key} rotation", T[:3, :3], source)
    t = T[:3, 3]  # cam0's origin in cam1 coordinates: x < 0 when cam1 is right of cam0
    with np.errstate(over="ignore"):
        _positive(f"{key} translation |t| (baseline)", float(np.linalg.norm(t)), source)
    if abs(t[1]) > abs(t[0]):
        raise CalibrationError(f"{source}: {key} translation {t.tolist()} is mostly vertical; only horizontal "
                               "rigs are supported")
    if t[0] >= 0:
        raise CalibrationError(f"{source}: {key} translation x={t[0]:g} >= 0: cam1 is left of cam0; cam0 must be "
                               "the left camera (swap cam0 and cam1)")
    return rig_fields(K0, D0, K1, D1, T[:3, :3], T[:3, 3], size0, source=source, distortion_model=lens0)
