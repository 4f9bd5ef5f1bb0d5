"""Calibration file formats: each reader returns the fields of a :class:`~dtd_runtime.calibration.StereoCalibration`.

* OpenCV FileStorage YAML/XML as ``cv2.stereoCalibrate`` users save it (:mod:`.opencv`);
* ROS ``camera_calibration`` YAML, one file per camera, and CameraInfo records (:mod:`.ros`);
* Kalibr ``camchain.yaml`` (:mod:`.kalibr`);
* KITTI ``calib_cam_to_cam.txt`` / ``calib.txt`` and Middlebury / ETH3D ``calib.txt`` (:mod:`.text`);
* Oxford RobotCar SDK camera models (:mod:`.robotcar`);
* KAIST MS2 ``calib.npy``, read without running its pickle (:mod:`.ms2`).

:func:`read_file` detects the format of a file.
"""

from __future__ import annotations

import os
import re
from typing import Any

from dtd_runtime.calibration._checks import read_calibration_text
from dtd_runtime.calibration.formats.kalibr import read_kalibr
from dtd_runtime.calibration.formats.ms2 import is_npy, load_calib_npy, read_ms2
from dtd_runtime.calibration.formats.opencv import read_opencv
from dtd_runtime.calibration.formats.robotcar import read_robotcar, robotcar_rows
from dtd_runtime.calibration.formats.ros import camera_info_fields, ros_yaml_fields, ros_yaml_with_sibling
from dtd_runtime.calibration.formats.text import read_kitti, read_middlebury
from dtd_runtime.errors import CalibrationError
from dtd_runtime.io.files import checked_path

__all__ = ["camera_info_fields", "load_calib_npy", "read_file", "read_kalibr", "read_kitti", "read_middlebury",
           "read_ms2", "read_opencv", "read_robotcar", "ros_yaml_fields"]


def read_file(path: str | os.PathLike) -> dict[str, Any]:
    """The StereoCalibration fields of a calibration file, its format detected from its content and name
    (an ``.npy`` is an MS2 ``calib.npy``, its rgb pair)."""
    if is_npy(checked_path(path, "calibration", CalibrationError)):
        return read_ms2(path)
    p, text = read_calibration_text(path)
    source = str(path)
    head = text.lstrip()[:200]
    plain_yaml = not head.startswith("%") and "!!opencv" not in text  # PyYAML, not OpenCV's dialect
    if plain_yaml and re.search(r"^camera_matrix\s*:", text, re.M) and re.search(
            r"^(image_width|projection_matrix|rectification_matrix|distortion_model)\s*:", text, re.M):
        return ros_yaml_with_sibling(p, text, source)
    if plain_yaml and re.search(r"^cam0\s*:", text, re.M) and re.search(
            r"^\s+(intrinsics|T_cn_cnm1|camera_model|distortion_coeffs)\s*:", text, re.M):
        return read_kalibr(text, source)
    if head.startswith("%YAML") or head.startswith("<?xml") or "opencv_storage" in head \
            or p.suffix.lower() in (".yml", ".yaml", ".xml"):
        return read_opencv(text, source)
    if re.search(r"^\s*(P_rect_02|P2)\s*:", text, re.M):
        return read_kitti(text, source)
    if re.search(r"^\s*cam0\s*=", text, re.M):
        return read_middlebury(text, source)
    if robotcar_rows(text) is not None:
        return read_robotcar(p, text, source)
    raise CalibrationError(f"{source}: unrecognised calibration format (expected OpenCV YAML/XML, ROS or Kalibr "
                           "YAML, KITTI calib_cam_to_cam.txt, Middlebury calib.txt, a RobotCar camera model or an MS2 calib.npy)")
