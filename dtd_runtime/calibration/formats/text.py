"""KITTI and Middlebury / ETH3D text calibrations -> StereoCalibration fields (rectified pairs)."""

from __future__ import annotations

from typing import Any

from dtd_runtime.calibration._checks import _finite_matrix, _image_size, _positive
from dtd_runtime.errors import CalibrationError


def _numbers(text: str, source: str, key: str) -> list[float]:
    try:
        return [float(x) for x in text.replace(";", " ").replace("[", " ").replace("]", " ").split()]
    except ValueError:
        raise CalibrationError(f"{source}: {key} holds non-numeric values") from None


def _one_number(text: str, source: str, key: str) -> float:
    values = _numbers(text, source, key)
    if len(values) != 1:
        raise CalibrationError(f"{source}: {key} holds {len(values)} values, expected one number")
    return values[0]


def _key_values(text: str, sep: str) -> dict[str, str]:
    out = {}
    for line in text.splitlines():
        if sep in line:
            k, v = line.split(sep, 1)
            out[k.strip()] = v.strip()
    return out


def read_kitti(text: str, source: str) -> dict[str, Any]:
    """StereoCalibration fields of KITTI ``calib_cam_to_cam.txt`` (``P_rect_02``/``P_rect_03``) or ``calib.txt`` (``P2``/``P3``)."""
    kv = _key_values(text, ":")
    name_l, name_r = ("P_rect_02", "P_rect_03") if "P_rect_02" in kv else ("P2", "P3")
    if name_l not in kv:
        raise CalibrationError(f"{source}: KITTI calibration lacks P_rect_02 (or P2)")
    if name_r not in kv:
        raise CalibrationError(f"{source}: KITTI calibration has {name_l} but no {name_r}")
    P2 = _finite_matrix(name_l, _numbers(kv[name_l], source, name_l), (3, 4), source)
    P3 = _finite_matrix(name_r, _numbers(kv[name_r], source, name_r), (3, 4), source)
    fx = _positive(f"{name_l} focal length", P2[0, 0], source)
    _positive(f"{name_r} focal length", P3[0, 0], source)
    # P[0, 3] = -fx * (camera x position relative to the reference camera)
    baseline = P2[0, 3] / P2[0, 0] - P3[0, 3] / P3[0, 0]
    size = None
    if "S_rect_02" in kv:
        s = _numbers(kv["S_rect_02"], source, "S_rect_02")
        if len(s) == 2:
            size = _image_size(s, source)
    return dict(fx=fx, baseline=baseline, doffs=P3[0, 2] - P2[0, 2], cx=P2[0, 2], cy=P2[1, 2],
                image_size=size, source=source)


def read_middlebury(text: str, source: str) -> dict[str, Any]:
    """StereoCalibration fields of a Middlebury / ETH3D ``calib.txt`` (``cam0``, ``cam1``, ``doffs``, ``baseline`` mm)."""
    kv = _key_values(text, "=")
    for key in ("cam0", "cam1", "baseline"):
        if key not in kv:
            raise CalibrationError(f"{source}: Middlebury calib.txt lacks {key}")
    cam0 = _finite_matrix("cam0", _numbers(kv["cam0"], source, "cam0"), (3, 3), source)
    cam1 = _finite_matrix("cam1", _numbers(kv["cam1"], source, "cam1"), (3, 3), source)
    baseline_mm = _positive("baseline", _one_number(kv["baseline"], source, "baseline"), source)
    doffs = _one_number(kv["doffs"], source, "doffs") if kv.get("doffs") else cam1[0, 2] - cam0[0, 2]
    size = None
    if kv.get("width") and kv.get("height"):
        size = _image_size((_one_number(kv["width"], source, "width"), _one_number(kv["height"], source, "height")),
                           source)
    return dict(fx=_positive("cam0 focal length", cam0[0, 0], source), baseline=baseline_mm / 1000.0,
                doffs=doffs, cx=cam0[0, 2], cy=cam0[1, 2], image_size=size, source=source)
