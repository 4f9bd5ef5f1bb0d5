"""Stereo calibration: :class:`StereoCalibration` (what depth needs), its file formats and rectification.

``StereoCalibration.from_file`` reads OpenCV YAML/XML, ROS camera_calibration YAML, Kalibr camchain,
KITTI, Middlebury/ETH3D, RobotCar and MS2 ``calib.npy`` files (:mod:`dtd_runtime.calibration.formats`);
:class:`Rectifier` undistorts and rectifies raw frames (:mod:`dtd_runtime.calibration.rectify`).
"""

from dtd_runtime.calibration._checks import MAX_CALIB_BYTES, MAX_IMAGE_SIDE, read_calibration_text
from dtd_runtime.calibration.core import StereoCalibration
from dtd_runtime.calibration.rectify import Rectifier, stereo_rectify

__all__ = ["MAX_CALIB_BYTES", "MAX_IMAGE_SIDE", "Rectifier", "StereoCalibration", "read_calibration_text",
           "stereo_rectify"]
