"""Calibration formats, validation, and rectification of a synthetic raw rig."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from tests.runtime import synthetic
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import CalibrationError, InputError
from dtd_runtime.stereo import StereoDepth


@pytest.fixture(scope="module")
def rig_scene():
    rig = synthetic.default_rig()
    left, right = synthetic.render_pair(rig)
    z_true, plane = synthetic.true_rectified_depth(rig)
    return rig, left, right, z_true, plane


@pytest.mark.parametrize("ext, t_scale, units", [(".yml", 1.0, None), (".xml", 1000.0, "mm")])
def test_synthetic_rig_depths_within_3_percent(tmp_path, rig_scene, ext, t_scale, units):
    rig, left, right, z_true, plane = rig_scene
    path = tmp_path / f"stereo{ext}"
    synthetic.write_opencv_yaml(path, rig, t_scale=t_scale, units=units)
    calib = StereoCalibration.from_file(path)
    assert calib.needs_rectification and calib.image_size == rig.size
    assert calib.baseline == pytest.approx(np.linalg.norm(rig.T), rel=1e-6)
    engine = StereoDepth(backend="sgm", calibration=calib)
    result = engine.predict(left, right)
    assert result.depth.shape == left.shape and result.depth.dtype == np.float32
    for i, pl in enumerate(synthetic.PLANES):
        region = cv2.erode(((plane == i) & result.mask).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        assert region.sum() > 5000, f"plane at {pl.z} m: only {region.sum()} valid pixels"
        rel = np.abs(result.depth[region] - z_true[region]) / z_true[region]
        assert np.median(rel) < 0.03, f"plane at {pl.z} m: median relative error {np.median(rel):.3f}"
        assert np.mean(rel < 0.03) > 0.9
    # without rectification the same pair is far off: the test can fail
    raw = StereoDepth(backend="sgm", calibration=StereoCalibration.from_focal_baseline(calib.fx, calib.baseline))
    r2 = raw.predict(left, right)
    near = (plane == 0) & r2.mask
    assert not near.any() or np.median(np.abs(r2.depth[near] - z_true[near]) / z_true[near]) > 0.03


def test_rectification_maps_computed_once(tmp_path, rig_scene, monkeypatch):
    rig, left, right, _, _ = rig_scene
    synthetic.write_opencv_yaml(tmp_path / "rig.yml", rig)
    calls = []
    real = cv2.initUndistortRectifyMap
    monkeypatch.setattr(cv2, "initUndistortRectifyMap", lambda *a, **k: calls.append(1) or real(*a, **k))
    engine = StereoDepth(backend="sgm", calibration=tmp_path / "rig.yml")
    for _ in range(3):
        engine.rectifier(left, right)
    assert len(calls) == 2  # one map per camera, once
    assert engine.rectifier.map_computations == 1
    with pytest.raises(InputError, match="does not match the calibration"):
        engine.rectifier(left[:-2], right[:-2])


def test_from_focal_baseline():
    c = StereoCalibration.from_focal_baseline(721.5, 0.54, 1.5)
    assert (c.fx, c.baseline, c.doffs, c.needs_rectification) == (721.5, 0.54, 1.5, False)


@pytest.mark.parametrize("f, b", [(0, 0.5), (-700, 0.5), (math.nan, 0.5), (math.inf, 0.5), (700, 0), (700, -0.5),
                                  (700, math.nan), ("abc", 0.5)])
def test_bad_focal_baseline(f, b):
    with pytest.raises(CalibrationError, match="focal length|baseline") as info:
        StereoCalibration.from_focal_baseline(f, b)
    assert str(f)[:3] in str(info.value) or str(b)[:3] in str(info.value)


KITTI = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_rect_02: 1.242000e+03 3.750000e+02
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_rect_03: 1.242000e+03 3.750000e+02
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""
MIDDLEBURY = """cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]
cam1=[999.421 0 326.96; 0 999.421 252.932; 0 0 1]
doffs=32.778
baseline=193.001
width=741
height=497
ndisp=70
"""
ROBOTCAR_LEFT = """983.044006 983.044006 643.646973 493.378998
0.000000 0.000000 1.000000 0.000000
1.000000 0.000000 0.000000 0.000000
0.000000 1.000000 0.000000 0.000000
0.000000 0.000000 0.000000 1.000000
"""
ROBOTCAR_RIGHT = ROBOTCAR_LEFT.replace("1.000000 0.000000 0.000000 0.000000", "1.000000 0.000000 0.000000 0.239983")


def test_kitti(tmp_path):
    (tmp_path / "calib_cam_to_cam.txt").write_text(KITTI)
    c = StereoCalibration.from_file(tmp_path / "calib_cam_to_cam.txt")
    assert c.fx == pytest.approx(721.5377)
    assert c.baseline == pytest.approx((4.485728e01 + 3.395242e02) / 721.5377, rel=1e-6)  # ~0.532 m
    assert (c.doffs, c.image_size, c.needs_rectification) == (0.0, (1242, 375), False)


def test_middlebury(tmp_path):
    (tmp_path / "calib.txt").write_text(MIDDLEBURY)
    c = StereoCalibration.from_file(tmp_path / "calib.txt")
    assert (c.fx, c.baseline, c.doffs, c.cx) == pytest.approx((999.421, 0.193001, 32.778, 294.182))
    assert c.image_size == (741, 497)


@pytest.mark.parametrize("given", ["stereo_wide_left.txt", "stereo_wide_right.txt"])
def test_robotcar(tmp_path, given):
    (tmp_path / "stereo_wide_left.txt").write_text(ROBOTCAR_LEFT)
    (tmp_path / "stereo_wide_right.txt").write_text(ROBOTCAR_RIGHT)
    c = StereoCalibration.from_file(tmp_path / given)
    assert (c.fx, c.baseline, c.doffs, c.cx, c.cy) == pytest.approx((983.044006, 0.239983, 0.0, 643.646973, 493.378998))


def test_real_middlebury_calib(stereo_dir):
    c = StereoCalibration.from_file(stereo_dir / "middlebury2014Q_motorcycle" / "calib.txt")
    assert (c.fx, c.baseline, c.doffs) == pytest.approx((999.421, 0.193001, 32.778))
    eth = StereoCalibration.from_file(stereo_dir / "eth3d_playground_1l" / "calib.txt")
    assert eth.baseline == pytest.approx(0.0595549)


YAML_HEAD = "%YAML:1.0\nimage_size: [640, 480]\n"
MAT = "!!opencv-matrix\n   rows: {r}\n   cols: {c}\n   dt: d\n   data: [{d}]\n"


def _yaml(K1="600, 0, 320, 0, 600, 240, 0, 0, 1", T="-0.1, 0, 0", R="1, 0, 0, 0, 1, 0, 0, 0, 1", head=YAML_HEAD):
    return (head + "K1: " + MAT.format(r=3, c=3, d=K1) + "K2: " + MAT.format(r=3, c=3, d=K1)
            + "R: " + MAT.format(r=3, c=3, d=R) + "T: " + MAT.format(r=3, c=1, d=T))


@pytest.mark.parametrize("name, content, match", [
    ("missing.yml", None, "cannot read"),
    ("empty.txt", "", "empty"),
    ("binary.txt", b"\x89PNG\r\n\x1a\n\x00\xff\xfe", "not a text"),
    ("garbage.txt", "hello calibration\n", "unrecognised"),
    ("broken.yml", "%YAML:1.0\nK1: [1, 2\n", "malformed"),
    ("nok2.yml", YAML_HEAD + "K1: " + MAT.format(r=3, c=3, d="600, 0, 320, 0, 600, 240, 0, 0, 1"), "lacks K2"),
    ("nosize.yml", _yaml(head="%YAML:1.0\n"), "image_size"),
    ("zerofocal.yml", _yaml(K1="0, 0, 320, 0, 0, 240, 0, 0, 1"), "focal length"),
    ("negfocal.yml", _yaml(K1="-600, 0, 320, 0, 600, 240, 0, 0, 1"), "focal length"),
    ("nanT.yml", _yaml(T=".nan, 0, 0"), "non-finite"),
    ("zeroT.yml", _yaml(T="0, 0, 0"), "baseline"),
    ("swapped.yml", _yaml(T="0.1, 0, 0"), "swap"),
    ("vertical.yml", _yaml(T="0, -0.1, 0"), "vertical"),
    ("badR.yml", _yaml(R="2, 0, 0, 0, 1, 0, 0, 0, 1"), "rotation"),
    ("kitti_zero.txt", KITTI.replace("P_rect_02: 7.215377e+02", "P_rect_02: 0.0"), "focal length"),
    ("kitti_nan.txt", KITTI.replace("P_rect_02: 7.215377e+02", "P_rect_02: nan"), "non-finite"),
    ("kitti_short.txt", "P_rect_02: 1 2 3\nP_rect_03: 1 2 3\n", "12 values|3 values"),
    ("kitti_no3.txt", "P_rect_02: " + " ".join(["1"] * 12) + "\n", "P_rect_03"),
    ("kitti_samecam.txt", KITTI.replace("-3.395242e+02", "4.485728e+01"), "baseline"),
    ("mb_zero_baseline.txt", MIDDLEBURY.replace("baseline=193.001", "baseline=0"), "baseline"),
    ("mb_neg_baseline.txt", MIDDLEBURY.replace("baseline=193.001", "baseline=-193"), "baseline"),
    ("mb_inf_focal.txt", MIDDLEBURY.replace("cam0=[999.421", "cam0=[inf"), "non-finite|focal"),
    ("mb_text.txt", MIDDLEBURY.replace("doffs=32.778", "doffs=abc"), "non-numeric"),
    ("mb_nobaseline.txt", MIDDLEBURY.replace("baseline=193.001\n", ""), "lacks baseline"),
    ("stereo_wide_left.txt", ROBOTCAR_LEFT, "stereo_wide_right.txt"),
])
def test_bad_calibration_files(tmp_path, name, content, match):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    with pytest.raises(CalibrationError, match=match) as info:
        StereoCalibration.from_file(path)
    assert "\n" not in str(info.value)
