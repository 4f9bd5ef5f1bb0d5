"""Calibration formats, validation, and rectification of a synthetic raw rig."""

from __future__ import annotations

import array
import math
import re
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from dtd_testing import synthetic
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import CalibrationError, InputError
from dtd_runtime.stereo import StereoDepth


def _scene(rig):
    left, right = synthetic.render_pair(rig)
    z_true, plane = synthetic.true_rectified_depth(rig)
    return rig, left, right, z_true, plane


@pytest.fixture(scope="module")
def rig_scene():
    return _scene(synthetic.default_rig())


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
def camera_infos(rig, style="ros2 dict"):
    """Left/right CameraInfo-like records of ``rig`` in the shape a ROS 2 dict, rclpy or ROS 1 message has."""
    out = []
    for fields in synthetic.camera_infos(rig):
        if style == "ros2 dict":
            out.append(fields)
        elif style == "ros2 message":  # rclpy: numpy arrays for k, r, p; array.array for d; roi, binning
            arrays = {k: np.array(v) for k, v in fields.items() if k in ("k", "r", "p")}
            out.append(SimpleNamespace(**{**fields, **arrays, "d": array.array("d", fields["d"])}, binning_x=0,
                                       binning_y=0, roi=SimpleNamespace(x_offset=0, y_offset=0, width=0, height=0)))
        else:  # ROS 1 (rospy / rosbags ROS 1 types): upper-case tuples
            out.append(SimpleNamespace(**{k.upper() if len(k) == 1 else k: tuple(v) if isinstance(v, list) else v
                                          for k, v in fields.items()}))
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
    """A rectified pair's CameraInfo dicts: R = I, D as given, P = [K | (-fx * B, 0, 0)]."""
    return [dict(k=[fx, 0, c, 0, fx, 240.0, 0, 0, 1], d=list(d), r=[1, 0, 0, 0, 1, 0, 0, 0, 1], distortion_model=model,
                 width=640, height=480, p=[fx, 0, c, -fx * b, 0, fx, 240.0, 0, 0, 0, 1, 0])
            for c, b in zip(cx, (0.0, baseline))]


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
    (_info_case({"k": [list(range(60))] * 60}), "at most 64 numbers"),  # YAML aliases repeating one long row
    (_info_case({"distortion_model": ["plumb_bob"]}), r"distortion_model=\['plumb_bob'\] is not supported"),
    (_info_case({"width": 10 ** 400}), "width/height: image size"),
])
def test_bad_camera_info(infos, match):
    with pytest.raises(CalibrationError, match=match) as info:
        StereoCalibration.from_camera_info(*infos, source=("left_info", "right_info"))
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(("left_info", "right_info")), msg


# ---------------------------------------------------------------- ROS and Kalibr YAML files
@pytest.fixture(scope="module")
def fisheye_scene():
    return _scene(synthetic.fisheye_rig())


def _write_rig(tmp_path, rig, fmt) -> list:
    """The rig in file format ``fmt``; the paths to give (one, or left and right)."""
    if fmt == "ros":
        synthetic.write_ros_yaml(tmp_path / "left.yaml", tmp_path / "right.yaml", rig)
        return [tmp_path / "left.yaml", tmp_path / "right.yaml"]
    synthetic.write_kalibr(tmp_path / "camchain.yaml", rig)
    return [tmp_path / "camchain.yaml"]


def _load(paths):
    return StereoCalibration.from_ros_yaml(*paths) if len(paths) == 2 else StereoCalibration.from_file(paths[0])


@pytest.mark.parametrize("fmt, lens", [("ros", "pinhole"), ("ros", "fisheye"), ("kalibr", "pinhole"),
                                       ("kalibr", "fisheye"), ("camera_info", "fisheye"), ("camera_info", "rational")])
def test_yaml_rig_depths_within_3_percent(tmp_path, rig_scene, fisheye_scene, monkeypatch, fmt, lens):
    """ROS YAML pair (plumb_bob / equidistant), Kalibr camchain (radtan / equidistant), equidistant and
    rational_polynomial CameraInfo."""
    rig, left, right, z_true, plane = fisheye_scene if lens == "fisheye" else \
        _scene(synthetic.rational_rig()) if lens == "rational" else rig_scene
    if lens == "rational":
        assert camera_infos(rig)[0]["distortion_model"] == "rational_polynomial"
        lens = "pinhole"
    if fmt == "camera_info":
        calib = StereoCalibration.from_camera_info(*camera_infos(rig))
    else:
        calib = _load(_write_rig(tmp_path, rig, fmt))
    assert calib.needs_rectification and calib.distortion_model == lens and calib.image_size == rig.size
    assert calib.baseline == pytest.approx(np.linalg.norm(rig.T), rel=1e-6)
    maps = []
    name = "fisheye" if lens == "fisheye" else "pinhole"
    module = cv2.fisheye if lens == "fisheye" else cv2
    real = module.initUndistortRectifyMap
    monkeypatch.setattr(module, "initUndistortRectifyMap", lambda *a, **k: maps.append(name) or real(*a, **k))
    assert_known_depths(calib, left, right, z_true, plane)
    assert maps == [name, name]  # the lens model's maps, once per camera


def test_ros_yaml_left_file_alone_finds_its_right_sibling(tmp_path, rig_scene):
    rig = rig_scene[0]
    left, right = _write_rig(tmp_path, rig, "ros")
    for given in (left, right):
        calib = StereoCalibration.from_file(given)
        assert calib.source == f"{left} + {right}" and calib.baseline == pytest.approx(np.linalg.norm(rig.T))
    lone = tmp_path / "cam.yaml"
    lone.write_text(left.read_text())
    with pytest.raises(CalibrationError, match="describes one camera.*--calib-right"):
        StereoCalibration.from_file(lone)


def test_ros_yaml_equals_camera_info_and_opencv(tmp_path, rig_scene):
    rig = rig_scene[0]
    ros = _load(_write_rig(tmp_path, rig, "ros"))
    info = StereoCalibration.from_camera_info(*camera_infos(rig))
    synthetic.write_opencv_yaml(tmp_path / "cv.yml", rig)
    cv = StereoCalibration.from_file(tmp_path / "cv.yml")
    for c in (info, cv):
        assert (ros.fx, ros.baseline, ros.doffs, ros.cx, ros.cy) == pytest.approx(
            (c.fx, c.baseline, c.doffs, c.cx, c.cy))


def _infer_depth(tmp_path, calib_args, left, right, monkeypatch, capsys):
    from dtd_runtime.cli.infer import main

    monkeypatch.delenv("DTD_MODEL", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "empty-cache"))
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), right)
    code = main([str(tmp_path / "l.png"), str(tmp_path / "r.png"), *map(str, calib_args), "--out-dir",
                 str(tmp_path / "out"), "--save", "depth", "--no-progress"])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("fmt, lens", [("ros", "pinhole"), ("kalibr", "fisheye"), ("cv2", "pinhole")])
def test_dtd_infer_with_ros_and_kalibr_files(tmp_path, rig_scene, fisheye_scene, monkeypatch, capsys, fmt, lens):
    """dtd-infer --calib [--calib-right] finds the known depths (cv2: a cv2.FileStorage-written calib.yml)."""
    rig, left, right, z_true, plane = fisheye_scene if lens == "fisheye" else rig_scene
    if fmt == "cv2":
        _write_cv2(tmp_path / "calib.yml", rig, "everything")
    paths = [tmp_path / "calib.yml"] if fmt == "cv2" else _write_rig(tmp_path, rig, fmt)
    args = ["--calib", paths[0]] + (["--calib-right", paths[1]] if len(paths) == 2 else [])
    code, err = _infer_depth(tmp_path, args, left, right, monkeypatch, capsys)
    assert code == 0, err
    depth = np.load(tmp_path / "out" / "l_depth.npy")
    for i, pl in enumerate(synthetic.PLANES):
        region = cv2.erode(((plane == i) & (depth > 0)).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        rel = np.abs(depth[region] - z_true[region]) / z_true[region]
        assert region.sum() > 5000 and np.median(rel) < 0.03 and np.mean(rel < 0.03) > 0.9, (pl.z, np.median(rel))


def test_calib_right_without_calib_is_a_usage_error(tmp_path, rig_scene, monkeypatch, capsys):
    rig, left, right, _, _ = rig_scene
    paths = _write_rig(tmp_path, rig, "ros")
    code, err = _infer_depth(tmp_path, ["--calib-right", paths[1]], left, right, monkeypatch, capsys)
    assert code == 2 and "--calib-right needs --calib" in err and not (tmp_path / "out").exists()


# ---------------------------------------------------------------- OpenCV FileStorage as cv2 writes it
def _write_cv2(path, rig, variant):
    """A calib file written by cv2.FileStorage; ``variant`` adds what cv2 users commonly save."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    one_d = variant in ("1-D arrays", "everything")
    fs.write("image_size", np.array(rig.size) if one_d else np.array(rig.size, np.int32).reshape(1, 2))
    for name, value in (("K1", rig.K1), ("D1", rig.D1), ("K2", rig.K2), ("D2", rig.D2), ("R", rig.R), ("T", rig.T)):
        if not one_d and value.ndim == 1:  # as write_opencv_yaml: D as 1xN, T as 3x1 (2-D opencv-matrix)
            value = value.reshape(3, 1) if name == "T" else value.reshape(1, -1)
        fs.write(name, value)
    if variant in ("extra 1-D array", "everything"):
        fs.write("per_view_errors", np.array([0.21, 0.18, 0.25]))
        fs.write("rms", 0.21)
        fs.write("E", np.eye(3))
    if variant in ("nested map", "everything"):
        fs.startWriteStruct("calibration_info", cv2.FileNode_MAP)
        fs.write("date", "2026-12-15")
        fs.write("board", np.array([9, 6]))
        fs.startWriteStruct("deeper", cv2.FileNode_MAP)
        fs.write("square_mm", 25.0)
        fs.endWriteStruct()
        fs.endWriteStruct()
        fs.startWriteStruct("views", cv2.FileNode_SEQ)
        fs.write("", np.eye(3))
        fs.endWriteStruct()
    fs.release()


@pytest.mark.parametrize("ext", [".yml", ".xml"])
@pytest.mark.parametrize("variant", ["1-D arrays", "extra 1-D array", "nested map", "everything"])
def test_cv2_written_filestorage_loads(tmp_path, rig_scene, ext, variant):
    """Issue 15 item 3: image_size = np.array([640, 480]), 1-D D1/T (!!opencv-nd-matrix), extra keys ignored."""
    rig = rig_scene[0]
    _write_cv2(tmp_path / f"calib{ext}", rig, variant)
    if variant in ("1-D arrays", "everything"):
        assert "opencv-nd-matrix" in (tmp_path / f"calib{ext}").read_text()  # what cv2 writes for 1-D arrays
    calib = StereoCalibration.from_file(tmp_path / f"calib{ext}")
    ref = StereoCalibration.from_rig(rig.K1, rig.D1, rig.K2, rig.D2, rig.R, rig.T, rig.size)
    assert calib.image_size == rig.size
    assert (calib.fx, calib.baseline, calib.doffs) == pytest.approx((ref.fx, ref.baseline, ref.doffs), rel=1e-12)


def test_cv2_written_filestorage_depths_within_3_percent(tmp_path, rig_scene):
    rig, left, right, z_true, plane = rig_scene
    _write_cv2(tmp_path / "calib.yml", rig, "everything")
    assert_known_depths(StereoCalibration.from_file(tmp_path / "calib.yml"), left, right, z_true, plane)


_ND = "!!opencv-nd-matrix\n   sizes: [ {s} ]\n   dt: d\n   data: [ {d} ]\n"


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace("K1: " + MAT.format(r=3, c=3, d="600, 0, 320, 0, 600, 240, 0, 0, 1"),
                         "K1: !!opencv-matrix\n   rows: 3\n   dt: d\n   data: [1, 2, 3]\n"),
     "K1: malformed opencv-matrix \\(needs integer rows, cols and a data list\\)"),
    (lambda t: t + "D1: " + _ND.format(s="x", d="0.1, 0, 0, 0, 0"), "D1: malformed opencv-nd-matrix"),
    (lambda t: t + "D1: " + _ND.format(s="5", d="0.1, 0, 0"), "D1: opencv-matrix of 5 with 3 values"),
    (lambda t: t + "D2: " + _ND.format(s="5", d="0.1, a, 0, 0, 0"), "D2: opencv-matrix data holds non-numeric"),
    (lambda t: t.replace("image_size: [640, 480]", "image_size:\n   width: 640\n   height: 480"),
     "image_size is a map of width, height, expected a matrix"),
    (lambda t: t + "per_view_errors: " + _ND.format(s="x", d="1") + "extra:\n   a: 1\n", None),  # unused: ignored
    (lambda t: t + "size:\n   board: 1\nwidth: [ ]\n", None),  # aliases after a key found are never read
])
def test_opencv_malformed_matrix_names_its_key(tmp_path, edit, match):
    path = tmp_path / "calib.yml"
    path.write_text(edit(_yaml()))
    if match is None:
        assert StereoCalibration.from_file(path).fx == 600
        return
    with pytest.raises(CalibrationError, match=match):
        StereoCalibration.from_file(path)


def _drop_block(key):
    """Remove a top-level (ROS) or camera-level (Kalibr) YAML entry and its indented lines."""
    def edit(text):
        out, skipping = [], None
        for line in text.splitlines(keepends=True):
            indent = len(line) - len(line.lstrip())
            if skipping is not None and (indent > skipping or line.lstrip().startswith("- ")):
                continue
            skipping = None
            if line.strip().startswith(f"{key}:"):
                skipping = indent
                continue
            out.append(line)
        return "".join(out)
    return edit


def _sub(old, new, count=1):
    return lambda text: text.replace(old, new, count)


_TX = repr(float(synthetic.camera_infos(synthetic.default_rig())[1]["p"][3]))
#: (format, file edited, edit, message regex naming the key)
BAD_YAML = {
    "ROS missing projection_matrix": ("ros", "right.yaml", _drop_block("projection_matrix"),
                                      "lacks .*projection_matrix"),
    "ROS camera_matrix wrong shape": ("ros", "left.yaml", _sub("rows: 3\n  cols: 3", "rows: 2\n  cols: 3"),
                                      "camera_matrix is 2x3 but its data holds 9 values"),
    "ROS non-finite camera_matrix": ("ros", "left.yaml", _sub("data: [600.0", "data: [.nan"),
                                     "camera_matrix contains non-finite"),
    "ROS zero baseline": ("ros", "right.yaml", _sub(_TX, "0.0"), r"zero baseline \(the right projection_matrix\[0,3\]"),
    "ROS unknown distortion model": ("ros", "left.yaml", _sub("plumb_bob", "fov"),
                                     "distortion_model='fov' is not supported"),
    "ROS malformed YAML": ("ros", "right.yaml", _sub("data: [603.0,", "data: [603.0, ["), "malformed YAML"),
    "Kalibr missing cam1": ("kalibr", "camchain.yaml", lambda t: t[:t.index("cam1:")], "lacks cam1"),
    "Kalibr missing T_cn_cnm1": ("kalibr", "camchain.yaml", _drop_block("T_cn_cnm1"), "cam1.T_cn_cnm1 is missing"),
    "Kalibr missing intrinsics": ("kalibr", "camchain.yaml", _drop_block("intrinsics"), "cam0.intrinsics is missing"),
    "Kalibr T_cn_cnm1 wrong shape": ("kalibr", "camchain.yaml", _sub("  - [0.0, 0.0, 0.0, 1.0]\n", ""),
                                     r"cam1.T_cn_cnm1 has 12 values, expected shape \(4, 4\)"),
    "Kalibr non-finite intrinsics": ("kalibr", "camchain.yaml", _sub("intrinsics: [600.0", "intrinsics: [.inf"),
                                     "cam0.intrinsics contains non-finite"),
    "Kalibr zero baseline": ("kalibr", "camchain.yaml", lambda t: t.replace(", -0.2]", ", 0.0]").replace(
        ", 0.003]", ", 0.0]").replace(", 0.002]", ", 0.0]"), r"cam1.T_cn_cnm1 translation \|t\| \(baseline\)=0.0"),
    "Kalibr swapped cameras": ("kalibr", "camchain.yaml", _sub(", -0.2]", ", 0.2]"),
                               r"cam1.T_cn_cnm1 translation x=0.2 >= 0: cam1 is left of cam0"),
    "Kalibr vertical rig": ("kalibr", "camchain.yaml", _sub(", 0.003]", ", -0.5]"),
                            r"cam1.T_cn_cnm1 translation \[-0.2, -0.5, 0.002\] is mostly vertical"),
    "Kalibr unknown distortion model": ("kalibr", "camchain.yaml", _sub("radtan", "fov"),
                                        "cam0.distortion_model='fov' is not supported"),
    "Kalibr distortion model a list": ("kalibr", "camchain.yaml", _sub("model: radtan", "model: [radtan]"),
                                       r"cam0.distortion_model=\['radtan'\] is not supported"),
    "Kalibr 400-digit coefficient": ("kalibr", "camchain.yaml", _sub("coeffs: [-0.08", "coeffs: [" + "1" * 400),
                                     "cam0.distortion_coeffs is not numeric"),
    "Kalibr omni camera": ("kalibr", "camchain.yaml", _sub("camera_model: pinhole", "camera_model: omni"),
                           "cam0.camera_model='omni' is not supported"),
}


@pytest.mark.parametrize("case", sorted(BAD_YAML))
def test_bad_ros_and_kalibr_files(tmp_path, rig_scene, monkeypatch, capsys, case):
    """Library and dtd-infer: CalibrationError naming the file and the key, exit code 4, no output."""
    fmt, name, edit, match = BAD_YAML[case]
    rig, left, right, _, _ = rig_scene
    paths = _write_rig(tmp_path, rig, fmt)
    bad = tmp_path / name
    text = bad.read_text()
    bad.write_text(edit(text))
    assert bad.read_text() != text
    with pytest.raises(CalibrationError, match=match) as info:
        _load(paths)
    assert str(info.value).startswith(str(bad)) and "\n" not in str(info.value)
    args = ["--calib", paths[0]] + (["--calib-right", paths[1]] if len(paths) == 2 else [])
    code, err = _infer_depth(tmp_path, args, left, right, monkeypatch, capsys)
    lines = [ln for ln in err.strip().splitlines() if "using the SGM backend" not in ln]
    assert code == 4 and len(lines) == 1 and lines[0].startswith(f"dtd-infer: error: {bad}"), err
    assert re.search(match, lines[0]) and not (tmp_path / "out").exists()
