"""Calibration formats, validation, and rectification of a synthetic raw rig."""

from __future__ import annotations

import math
from types import SimpleNamespace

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


def assert_known_depths(calib, left, right, z_true, plane):
    """SGM depth of the rectified pair within 3 % of the ray-cast truth on >= 90 % of each plane's pixels."""
    engine = StereoDepth(backend="sgm", calibration=calib)
    result = engine.predict(left, right)
    assert result.depth.shape == left.shape and result.depth.dtype == np.float32
    for i, pl in enumerate(synthetic.PLANES):
        region = cv2.erode(((plane == i) & result.mask).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        assert region.sum() > 5000, f"plane at {pl.z} m: only {region.sum()} valid pixels"
        rel = np.abs(result.depth[region] - z_true[region]) / z_true[region]
        assert np.median(rel) < 0.03, f"plane at {pl.z} m: median relative error {np.median(rel):.3f}"
        assert np.mean(rel < 0.03) > 0.9


@pytest.mark.parametrize("ext, t_scale, units", [(".yml", 1.0, None), (".xml", 1000.0, "mm")])
def test_synthetic_rig_depths_within_3_percent(tmp_path, rig_scene, ext, t_scale, units):
    rig, left, right, z_true, plane = rig_scene
    path = tmp_path / f"stereo{ext}"
    synthetic.write_opencv_yaml(path, rig, t_scale=t_scale, units=units)
    calib = StereoCalibration.from_file(path)
    assert calib.needs_rectification and calib.image_size == rig.size
    assert calib.baseline == pytest.approx(np.linalg.norm(rig.T), rel=1e-6)
    assert_known_depths(calib, left, right, z_true, plane)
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


# ---------------------------------------------------------------- ROS CameraInfo records
def _stereo_rectify(rig):
    return cv2.stereoRectify(rig.K1, rig.D1, rig.K2, rig.D2, rig.size, rig.R, rig.T.reshape(3, 1),
                             flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)[:4]


def camera_infos(rig, style="ros2 dict", model="plumb_bob"):
    """Left/right CameraInfo-like records of ``rig`` as ROS's camera_calibration would publish them."""
    R1, R2, P1, P2 = _stereo_rectify(rig)
    out = []
    for K, D, R, P in ((rig.K1, rig.D1, R1, P1), (rig.K2, rig.D2, R2, P2)):
        fields = dict(k=K.ravel(), d=D.copy(), r=R.ravel(), p=P.ravel(), distortion_model=model,
                      width=rig.size[0], height=rig.size[1])
        if style == "ros2 dict":
            out.append({k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in fields.items()})
        elif style == "ros2 message":  # rclpy: numpy arrays for k, r, p; array.array for d; roi, binning
            out.append(SimpleNamespace(**fields, binning_x=0, binning_y=0,
                                       roi=SimpleNamespace(x_offset=0, y_offset=0, width=0, height=0)))
        else:  # ROS 1 (rospy / rosbags ROS 1 types): upper-case tuples
            out.append(SimpleNamespace(**{k.upper() if len(k) == 1 else k: tuple(v) if isinstance(v, np.ndarray)
                                          else v for k, v in fields.items()}))
    return out


@pytest.mark.parametrize("style", ["ros2 dict", "ros2 message", "ros1 message"])
def test_camera_info_raw_rig_depths_within_3_percent(rig_scene, style):
    rig, left, right, z_true, plane = rig_scene
    calib = StereoCalibration.from_camera_info(*camera_infos(rig, style))
    ref = StereoCalibration.from_rig(rig.K1, rig.D1, rig.K2, rig.D2, rig.R, rig.T, rig.size)
    assert calib.needs_rectification and calib.image_size == rig.size
    assert (calib.fx, calib.baseline, calib.doffs) == pytest.approx((ref.fx, ref.baseline, ref.doffs), rel=1e-9)
    np.testing.assert_allclose(calib.R, rig.R, atol=1e-9)  # extrinsics recovered from R1, R2, P2
    np.testing.assert_allclose(calib.T, rig.T * calib.baseline / np.linalg.norm(rig.T), atol=1e-9)
    assert_known_depths(calib, left, right, z_true, plane)


def test_camera_info_maps_are_image_procs(rig_scene, monkeypatch):
    """initUndistortRectifyMap(K, D, R, P) with the records' own R and P, once per camera, no stereoRectify."""
    rig, left, right, _, _ = rig_scene
    infos = camera_infos(rig)
    calib = StereoCalibration.from_camera_info(*infos)
    calls = []
    real = cv2.initUndistortRectifyMap
    monkeypatch.setattr(cv2, "initUndistortRectifyMap", lambda *a, **k: calls.append(a) or real(*a, **k))
    monkeypatch.setattr(cv2, "stereoRectify", None)
    rect = calib.rectifier()
    for _ in range(2):
        rect(left, right)
    assert len(calls) == 2
    for (K, D, R, P, size, _), info in zip(calls, infos):
        np.testing.assert_array_equal(P.ravel(), info["p"])
        np.testing.assert_array_equal(R.ravel(), info["r"])
        np.testing.assert_array_equal(K.ravel(), info["k"])
        assert size == rig.size


def _rectified_infos(fx=600.0, baseline=0.12, cx=(320.0, 320.0), model="plumb_bob", d=()):
    return [dict(k=[fx, 0, c, 0, fx, 240.0, 0, 0, 1], d=list(d), r=[1, 0, 0, 0, 1, 0, 0, 0, 1], distortion_model=model, width=640, height=480,
                 p=[fx, 0, c, -fx * b, 0, fx, 240.0, 0, 0, 0, 1, 0]) for c, b in zip(cx, (0.0, baseline))]


@pytest.mark.parametrize("rectified, expected_raw", [(None, False), (True, False), (False, True)])
def test_rectified_camera_info_is_not_rectified_again(rectified, expected_raw):
    calib = StereoCalibration.from_camera_info(*_rectified_infos(), rectified=rectified, source="rect")
    assert (calib.fx, calib.baseline, calib.doffs, calib.cx, calib.cy) == pytest.approx((600, 0.12, 0, 320, 240))
    assert calib.needs_rectification is expected_raw


def test_camera_info_with_distortion_is_raw_and_forced_rectified_is_not():
    infos = _rectified_infos(d=(0.01, 0, 0, 0, 0))
    assert StereoCalibration.from_camera_info(*infos).needs_rectification
    assert not StereoCalibration.from_camera_info(*infos, rectified=True).needs_rectification


def test_camera_info_doffs_from_the_principal_points():
    calib = StereoCalibration.from_camera_info(*_rectified_infos(cx=(320.0, 331.5)))
    assert calib.doffs == pytest.approx(11.5) and not calib.needs_rectification


def _info_case(change, side=1):
    infos = _rectified_infos()
    infos[side] = {**infos[side], **change}
    return infos


@pytest.mark.parametrize("infos, match", [
    (_info_case({"p": [600.0, 0, 320, 0, 0, 600, 240, 0, 0, 0, 1, 0]}), r"zero baseline \(the right p\[0,3\]"),
    (_info_case({"p": [600.0, 0, 320, 72.0, 0, 600, 240, 0, 0, 0, 1, 0]}), "right camera is left of the left"),
    (_info_case({"p": [600.0, 0, 320, 0, 0, 600, 240, -72.0, 0, 0, 1, 0]}), "vertical stereo rig"),
    (_info_case({"p": [600.0, 0, 320, -72, 0, 600, 250, 0, 0, 0, 1, 0]}), "differ in fx, fy or cy"),
    (_info_case({"k": [float("nan")] + [0] * 8}), "k contains non-finite"),
    (_info_case({"k": [0.0, 0, 320, 0, 600, 240, 0, 0, 1]}), r"k\[0,0\] \(fx\)=0.0 must be positive"),
    (_info_case({"p": [600.0] * 9}), "p has 9 values, expected shape"),
    (_info_case({"r": [2, 0, 0, 0, 1, 0, 0, 0, 1]}), "r is not a rotation"),
    (_info_case({"distortion_model": "fov"}), "distortion_model='fov' is not supported"),
    (_info_case({"distortion_model": "equidistant", "d": [0.1, 0, 0, 0, 0]}), "d has 5 coefficients"),
    (_info_case({"d": ["a"]}), "d is not a list"),
    (_info_case({"width": 0}), "width/height: image size 0x480"),
    (_info_case({"width": 320}), "image sizes differ"),
    (_info_case({"height": "480"}), "height='480'"),
    (_info_case({"binning_x": 2}), "binning_x=2 is not supported"),
    (_info_case({"roi": {"x_offset": 10, "y_offset": 0, "width": 100, "height": 100}}), "roi 100x100"),
    ([{k: v for k, v in _rectified_infos()[0].items() if k != "p"}, _rectified_infos()[1]], "lacks p / P"),
    (_info_case({"k": list(range(1000))}), "at most 64 numbers"),
])
def test_bad_camera_info(infos, match):
    with pytest.raises(CalibrationError, match=match) as info:
        StereoCalibration.from_camera_info(*infos, source=("left_info", "right_info"))
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(("left_info", "right_info")), msg
