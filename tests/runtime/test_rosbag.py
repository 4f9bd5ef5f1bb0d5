"""ROS bags in and out (dtd_runtime.ros, dtd_runtime.ros, dtd-infer --bag) on a small synthetic raw rig.

Bags are written with rosbags (ROS 2 MCAP and sqlite3, ROS 1) holding distorted raw images of
the synthetic rig of dtd_testing/synthetic.py (scaled to 320x240) and the CameraInfo pair
ROS's camera_calibration would publish; dtd-infer --bag runs SGM over them and the output bag
is read back: the known depths must be found at the known pixels within the tolerance of the
rig test in test_calibration.py (median relative error < 3 %, 90 % of pixels within 3 %).
"""

from __future__ import annotations

import array
import os
import sys
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from dtd_runtime.ros import messages as ros  # noqa: E402
from dtd_runtime.cli.infer import main as infer_main  # noqa: E402
from dtd_runtime.calibration import StereoCalibration  # noqa: E402
from dtd_runtime.errors import InputError  # noqa: E402
from dtd_runtime.ros import bag_kind, match_stamps, process_bag  # noqa: E402
from dtd_runtime.sgm import SGMParams  # noqa: E402
from dtd_runtime.stereo import StereoDepth  # noqa: E402
from dtd_testing import synthetic  # noqa: E402
from dtd_testing.bags import (LEFT, LEFT_INFO, MS, RIGHT, RIGHT_INFO, camera_infos, compressed_msg,  # noqa: E402
                                           image_msg, read_bag, scaled_rig, stereo_messages, write_bag)

KINDS = ("mcap", "sqlite3", "ros1")
SGM = ["--backend", "sgm", "--num-disparities", "48", "--no-progress"]
T0 = 1_700_000_000 * 1_000_000_000  # stamps of a 2023 drive


# ---------------------------------------------------------------- the scene
@pytest.fixture(scope="module")
def scene():
    """320x240 version of the synthetic rig (K scaled by 1/2), its raw views, true depth and CameraInfo pair."""
    rig = scaled_rig(320, 240)
    left, right = synthetic.render_pair(rig)
    z_true, plane = synthetic.true_rectified_depth(rig)
    infos = camera_infos(rig)
    return SimpleNamespace(rig=rig, left=left, right=right, z_true=z_true, plane=plane, infos=infos,
                           P1=infos[0]["p"].reshape(3, 4))


def messages(scene, stamps_left, stamps_right=None, *, infos=True, **kwargs):
    return stereo_messages(scene.left, scene.right, scene.infos, scene.rig.size, stamps_left, stamps_right,
                           with_infos=infos, **kwargs)


def run_cli(bag, out, *extra):
    return infer_main(["--bag", str(bag), "--left-topic", LEFT, "--right-topic", RIGHT, "--out-bag", str(out),
                       *SGM, *extra])


def engine():
    return StereoDepth(backend="sgm", sgm_params=SGMParams(num_disparities=48))


# ---------------------------------------------------------------- checking outputs
def _array(img_msg, dtype):
    return np.frombuffer(np.asarray(img_msg.data, np.uint8).tobytes(), dtype).reshape(img_msg.height, img_msg.width)


def assert_known_depths(depth, scene):
    """The tolerance of test_calibration.py's synthetic rig test, on every plane."""
    valid = np.isfinite(depth)
    for i, pl in enumerate(synthetic.PLANES):
        region = cv2.erode(((scene.plane == i) & valid).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        assert region.sum() > 1000, f"plane at {pl.z} m: only {region.sum()} valid pixels"
        rel = np.abs(depth[region] - scene.z_true[region]) / scene.z_true[region]
        assert np.median(rel) < 0.03, f"plane at {pl.z} m: median relative error {np.median(rel):.3f}"
        assert np.mean(rel < 0.03) > 0.9


def check_outputs(out_bag, scene, stamps, ns="/dtd", gray=True):
    topics = read_bag(out_bag)
    for name, msgtype in (("depth", "sensor_msgs/msg/Image"), ("disparity", "stereo_msgs/msg/DisparityImage"),
                          ("points", "sensor_msgs/msg/PointCloud2"), ("mask", "sensor_msgs/msg/Image")):
        got = topics[f"{ns}/{name}"]
        assert [m[0] for m in got] == [msgtype] * len(stamps)
        assert [ros.stamp_ns(m[2].header) for m in got] == stamps  # the left image's header
        assert {m[2].header.frame_id for m in got} == {"left_optical"}
    depth_msg = topics[f"{ns}/depth"][0][2]
    assert (depth_msg.encoding, depth_msg.is_bigendian, depth_msg.step) == ("32FC1", 0, 4 * depth_msg.width)
    depth = _array(depth_msg, "<f4")
    assert_known_depths(depth, scene)
    assert not (depth <= 0).any()  # invalid is NaN (REP 118), never 0
    mask_msg = topics[f"{ns}/mask"][0][2]
    assert mask_msg.encoding == "mono8"
    mask = _array(mask_msg, np.uint8)
    assert set(np.unique(mask)) <= {0, 255}
    np.testing.assert_array_equal(mask == 255, np.isfinite(depth))
    disp = topics[f"{ns}/disparity"][0][2]
    d = _array(disp.image, "<f4")
    t = disp.t if hasattr(disp, "t") else disp.T  # ROS 2 t, ROS 1 T
    assert disp.f == pytest.approx(scene.P1[0, 0], rel=1e-6) and t == pytest.approx(np.linalg.norm(scene.rig.T))
    valid = mask == 255
    np.testing.assert_allclose(disp.f * t / d[valid], depth[valid], rtol=1e-4)  # Z = f T / d
    assert (d[~valid] < disp.min_disparity).all() and (d[valid] >= disp.min_disparity).all()
    assert (disp.min_disparity, disp.max_disparity, disp.delta_d) == (0.0, 48.0, 1 / 16)
    rows, cols = np.nonzero(valid)
    win = disp.valid_window
    assert (win.x_offset, win.y_offset, win.width, win.height) == (cols.min(), rows.min(), cols.max() - cols.min() + 1,
                                                                   rows.max() - rows.min() + 1)
    cloud = topics[f"{ns}/points"][0][2]
    assert (cloud.height, cloud.width, cloud.point_step, cloud.is_dense) == (*depth.shape, 16, False)
    assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("rgb", 12, 7, 1)]
    pts = np.frombuffer(np.asarray(cloud.data, np.uint8).tobytes(), "<f4").reshape(*depth.shape, 4)
    np.testing.assert_array_equal(pts[..., 2], depth)
    v, u = rows[len(rows) // 2], cols[len(cols) // 2]
    fx, cx, cy = scene.P1[0, 0], scene.P1[0, 2], scene.P1[1, 2]
    assert pts[v, u, 0] == pytest.approx((u - cx) * depth[v, u] / fx, rel=1e-5)
    assert pts[v, u, 1] == pytest.approx((v - cy) * depth[v, u] / fx, rel=1e-5, abs=1e-6)
    rgb = pts[..., 3].copy().view("<u4")
    r, g, b = (rgb >> 16) & 255, (rgb >> 8) & 255, rgb & 255
    if gray:
        np.testing.assert_array_equal(r, g)
        np.testing.assert_array_equal(g, b)
    assert 40 < np.median(g[valid]) < 230  # the texture's range, not black or white
    return topics


# ---------------------------------------------------------------- round trips
@pytest.mark.parametrize("kind", KINDS)
def test_bag_round_trip_finds_the_known_depths(tmp_path, scene, kind, capsys):
    stamps = [T0, T0 + 100 * MS]
    bag = write_bag(tmp_path / "drive", kind, messages(scene, stamps, [s + MS for s in stamps]))
    assert bag_kind(bag).ros_version == (1 if kind == "ros1" else 2)
    out = tmp_path / ("out.bag" if kind == "ros1" else "out")
    assert run_cli(bag, out) == 0
    line = capsys.readouterr().out
    assert "2 pairs done, 0 skipped, unmatched frames: 0 left, 0 right" in line and "mean latency" in line
    assert bag_kind(out) == bag_kind(bag)  # same kind and storage plugin
    check_outputs(out, scene, stamps)
    assert sorted(os.listdir(tmp_path)) == sorted([bag.name, out.name])  # no temporary left behind


@pytest.mark.parametrize("encode, gray", [
    (lambda img, t, f: compressed_msg(img, "png", t, f), True),
    (lambda img, t, f: compressed_msg(img, "mono8; jpeg compressed mono8", t, f), True),
    (lambda img, t, f: image_msg(cv2.cvtColor(img, cv2.COLOR_GRAY2RGB), "bgr8", t, f, pad=3), True),
    (lambda img, t, f: image_msg(img.astype(np.uint16) * 16, "mono16", t, f, bigendian=True), True),
    (lambda img, t, f: image_msg(mosaic(tint(img), "gbrg"), "bayer_gbrg8", t, f), False),
], ids=["png", "jpeg", "bgr8 padded", "mono16 big-endian", "bayer_gbrg8"])
def test_compressed_padded_16_bit_and_bayer_inputs(tmp_path, scene, encode, gray):
    stamps = [T0]
    bag = write_bag(tmp_path / "in", "mcap", messages(scene, stamps, encode=encode))
    summary = process_bag(bag, tmp_path / "out", engine(), LEFT, RIGHT, progress=False)
    assert summary.pairs_done == 1 and not summary.skipped
    check_outputs(tmp_path / "out", scene, stamps, gray=gray)


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_calib_file_overrides_camera_info_and_copy_input(tmp_path, scene, kind):
    """--calib FILE wins over the bag's (here wrong: fx 5 % off) camera_info; --copy-input makes the output self-contained."""
    stamps = [T0, T0 + 50 * MS]
    bag = write_bag(tmp_path / "in", kind, messages(scene, stamps, info_scale={0: 1.05, 1: 1.05}))
    calib = tmp_path / "rig.yml"
    synthetic.write_opencv_yaml(calib, scene.rig)
    out = tmp_path / ("out.bag" if kind == "ros1" else "out")
    assert run_cli(bag, out, "--calib", str(calib), "--copy-input", "--output-ns", "/depth_net") == 0
    topics = check_outputs(out, scene, stamps, ns="/depth_net")
    copied = read_bag(bag)
    for topic in (LEFT, RIGHT, LEFT_INFO, RIGHT_INFO):
        assert [(m[0], m[1]) for m in topics[topic]] == [(m[0], m[1]) for m in copied[topic]]


def test_engine_with_its_own_calibration(tmp_path, scene):
    """A StereoDepth built with a calibration needs no camera_info (library call)."""
    stamps = [T0]
    bag = write_bag(tmp_path / "in", "sqlite3", messages(scene, stamps, infos=False))
    calib = StereoCalibration.from_camera_info(*[dict(i, distortion_model="plumb_bob", width=320, height=240)
                                                 for i in scene.infos])
    eng = StereoDepth(backend="sgm", sgm_params=SGMParams(num_disparities=48), calibration=calib)
    summary = process_bag(bag, tmp_path / "out", eng, LEFT, RIGHT, progress=False)
    assert summary.pairs_done == 1 and summary.calibration == calib.source
    check_outputs(tmp_path / "out", scene, stamps)


def test_no_camera_info_and_no_calib_is_a_calibration_error(tmp_path, scene, capsys):
    bag = write_bag(tmp_path / "in", "mcap", messages(scene, [T0], infos=False))
    assert run_cli(bag, tmp_path / "out") == 4
    err = capsys.readouterr().err
    assert "no calibration" in err and LEFT_INFO in err and "--calib" in err
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------- pairing and skipping
@pytest.mark.parametrize("left, right, tol, expected", [
    ([0, 100, 200], [1, 140, 203], 5, [(0, 0), (2, 2)]),
    ([0, 100], [0, 100], 0, [(0, 0), (1, 1)]),
    ([0, 3], [2], 5, [(1, 0)]),  # the nearer left wins, the other stays unmatched
    ([0, None, 100], [None, 99], 5, [(2, 1)]),
    ([50], [0, 100], 10, []),  # never paired with a far-off frame
    ([200, 100, 0], [0, 100, 200], 1, [(0, 2), (1, 1), (2, 0)]),
])
def test_match_stamps(left, right, tol, expected):
    assert sorted(match_stamps(left, right, tol)) == expected


def test_unmatched_frames_are_counted_not_paired(tmp_path, scene, capsys):
    left = [T0, T0 + 100 * MS, T0 + 200 * MS]
    right = [T0 + MS // 2, T0 + 140 * MS, T0 + 200 * MS + MS // 3]
    bag = write_bag(tmp_path / "in", "mcap", messages(scene, left, right))
    assert run_cli(bag, tmp_path / "out", "--sync-tolerance-ms", "5") == 0
    assert "2 pairs done, 0 skipped, unmatched frames: 1 left, 1 right" in capsys.readouterr().out
    check_outputs(tmp_path / "out", scene, [left[0], left[2]])


def test_corrupt_messages_skip_their_pair_and_go_on(tmp_path, scene, capsys):
    stamps = [T0, T0 + 100 * MS, T0 + 200 * MS]
    msgs = messages(scene, stamps)
    short = image_msg(scene.left, "mono8", stamps[1], data=np.zeros(1000, np.uint8))  # valid header, short data
    msgs = [(topic, short if topic == LEFT and t == stamps[1] else m, t) for topic, m, t in msgs]
    msgs.append((RIGHT, ("sensor_msgs/msg/Image", b"\x00\x01\x00\x00garbage"), T0 + 300 * MS))  # undecodable
    bag = write_bag(tmp_path / "in", "sqlite3", msgs)
    assert run_cli(bag, tmp_path / "out") == 3  # the skipped pairs' InputError
    out, err = capsys.readouterr()
    assert "2 pairs done, 2 skipped" in out
    assert "image data holds 1000 bytes, expected 76800" in err and "cannot deserialise" in err
    check_outputs(tmp_path / "out", scene, [stamps[0], stamps[2]])  # finished pairs complete


def test_camera_info_changing_mid_bag_skips_the_affected_frames(tmp_path, scene, capsys):
    stamps = [T0, T0 + 100 * MS, T0 + 200 * MS]
    bag = write_bag(tmp_path / "in", "mcap", messages(scene, stamps, info_scale={1: 1.05}))
    assert run_cli(bag, tmp_path / "out") == 4
    out, err = capsys.readouterr()
    assert "2 pairs done, 1 skipped" in out and f"{LEFT_INFO} changed at bag time" in err
    check_outputs(tmp_path / "out", scene, [stamps[0], stamps[2]])  # the info changed back for the third


def test_interrupted_run_leaves_no_output_bag(tmp_path, scene, monkeypatch):
    bag = write_bag(tmp_path / "in", "mcap", messages(scene, [T0, T0 + 100 * MS]))
    real = ros.result_messages
    calls = []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)
    monkeypatch.setattr(ros, "result_messages", flaky)
    with pytest.raises(KeyboardInterrupt):
        process_bag(bag, tmp_path / "out", engine(), LEFT, RIGHT, progress=False)
    assert sorted(os.listdir(tmp_path)) == ["in"]


# ---------------------------------------------------------------- bad bags
def _truncated(tmp_path, scene):
    bag = write_bag(tmp_path / "in", "mcap", messages(scene, [T0]))
    f = bag / "in.mcap"
    os.truncate(f, f.stat().st_size // 2)
    return bag, []


def _bad(encoding_or_size):
    def make(tmp_path, scene):
        if encoding_or_size == "size":
            enc = lambda img, t, f: image_msg(img if f == "left_optical" else img[:200], "mono8", t, f)  # noqa: E731
        else:
            enc = lambda img, t, f: image_msg(img, encoding_or_size, t, f)  # noqa: E731
        return write_bag(tmp_path / "in", "mcap", messages(scene, [T0], encode=enc)), []
    return make


def _compressed_size_mismatch(tmp_path, scene):
    enc = lambda img, t, f: compressed_msg(img if f == "left_optical" else img[:200], "png", t, f)  # noqa: E731
    return write_bag(tmp_path / "in", "mcap", messages(scene, [T0], encode=enc)), []


def _calib_for_another_size(tmp_path, scene):
    synthetic.write_opencv_yaml(tmp_path / "rig640.yml", synthetic.default_rig())  # 640x480, the bag is 320x240
    bag = write_bag(tmp_path / "in", "ros1", messages(scene, [T0], infos=False))
    return bag, ["--calib", str(tmp_path / "rig640.yml")]


def _bag_with(extra):
    def make(tmp_path, scene):
        return write_bag(tmp_path / "in", "mcap", messages(scene, [T0])), extra
    return make


def _not_a_bag(tmp_path, scene):
    (tmp_path / "in.bag").write_text("not a bag\n")
    return tmp_path / "in.bag", ["--out-bag", str(tmp_path / "out.bag")]


@pytest.mark.parametrize("make, code, message", [
    (_truncated, 3, "cannot read the bag (File end magic is invalid.)"),
    (_not_a_bag, 3, "cannot read the bag"),
    (_bag_with(["--left-topic", "/stereo/left/image_rect"]), 3,
     f"no topic '/stereo/left/image_rect' (left); the bag has: {LEFT_INFO} (sensor_msgs/msg/CameraInfo), {LEFT} "
     "(sensor_msgs/msg/Image)"),
    (_bag_with(["--left-topic", LEFT_INFO]), 3, f"topic {LEFT_INFO} holds sensor_msgs/msg/CameraInfo, not "
     "sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage"),
    (_bad("size"), 3, f"left {LEFT} is 320x240 but right {RIGHT} is 320x200"),
    (_compressed_size_mismatch, 3, f"left {LEFT} is 320x240 but right {RIGHT} is 320x200; they must match"),
    (_calib_for_another_size, 4, f"rig640.yml: calibration is for 640x480 images but {LEFT} is 320x240"),
    (_bad("yuv422"), 3, f"{LEFT}: image encoding 'yuv422' is not supported"),
    (_bad("32FC1"), 3, "image encoding '32FC1' is not supported"),
    (_bag_with(["--sync-tolerance-ms", "-1"]), 2, "sync tolerance -1.0 ms must be in [0, 1e6)"),
    (_bag_with(["--left-info-topic", LEFT_INFO]), 2, "give both --left-info-topic and --right-info-topic"),
    (_bag_with(["--left-info-topic", LEFT_INFO, "--right-info-topic", "/right/info"]), 3,
     "no topic '/right/info' (right info); the bag has: "),
    (_bag_with(["--left-info-topic", LEFT_INFO, "--right-info-topic", RIGHT]), 3,
     f"topic {RIGHT} holds sensor_msgs/msg/Image, not sensor_msgs/msg/CameraInfo"),
    (_bag_with(["--out-dir", "x"]), 2, "--bag writes a bag (--out-bag); drop --out-dir"),
], ids=["truncated", "not a bag", "missing topic", "non-image topic", "size mismatch", "compressed size mismatch",
        "calibration size mismatch", "encoding yuv422",
        "encoding 32FC1", "negative tolerance", "one info topic", "missing info topic", "info topic not CameraInfo",
        "out-dir"])
def test_bad_bags_one_line_exit_code_no_output(tmp_path, scene, capsys, make, code, message):
    bag, extra = make(tmp_path, scene)
    before = sorted(os.listdir(tmp_path))
    out = tmp_path / ("out.bag" if bag.suffix == ".bag" else "out")
    assert run_cli(bag, out, *extra) == code
    err = capsys.readouterr().err
    assert message in err, err
    assert len(err.strip().splitlines()) == 1
    assert sorted(os.listdir(tmp_path)) == before  # no output bag, no temporary


def test_existing_output_and_wrong_output_name(tmp_path, scene, capsys):
    bag = write_bag(tmp_path / "in", "ros1", messages(scene, [T0]))
    (tmp_path / "taken.bag").write_bytes(b"keep me")
    assert run_cli(bag, tmp_path / "taken.bag") == 6
    assert (tmp_path / "taken.bag").read_bytes() == b"keep me"
    assert run_cli(bag, tmp_path / "out_folder") == 2
    assert "must end in .bag" in capsys.readouterr().err


def test_bag_options_without_bag_and_without_rosbags(tmp_path, monkeypatch, capsys):
    assert infer_main(["--left-topic", LEFT, *SGM]) == 2
    assert "--left-topic needs --bag" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)  # as if the [ros] extra were not installed
    assert infer_main(["--bag", str(tmp_path / "x"), "--left-topic", LEFT, "--right-topic", RIGHT,
                       "--out-bag", str(tmp_path / "y"), *SGM]) == 2
    assert 'pip install "dtd-runtime[ros]"' in capsys.readouterr().err


# ---------------------------------------------------------------- conversion helpers
def mosaic(rgb, pattern):
    """Bayer mosaic (H, W) of an RGB image in the 2x2 ``pattern`` (e.g. "gbrg": G B on even rows, R G on odd)."""
    out = np.zeros(rgb.shape[:2], rgb.dtype)
    for k, (dy, dx) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, "rgb".index(pattern[k])]
    return out


def tint(gray):
    """An RGB image whose channels differ (so a wrong Bayer pattern shows) and keep the texture."""
    g = gray.astype(np.float32)
    return np.clip(np.stack([g * 0.9 + 20, g, g * 0.7 + 10], axis=2), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_patterns_demosaic_to_rgb(pattern, bits):
    rng = np.random.default_rng(1)
    rgb = cv2.resize(rng.integers(0, 256, (6, 8, 3)).astype(np.uint8), (64, 48), interpolation=cv2.INTER_CUBIC)
    if bits == 16:
        rgb = rgb.astype(np.uint16) * 257
    msg = SimpleNamespace(height=48, width=64, encoding=f"bayer_{pattern}{bits}", is_bigendian=0,
                          step=64 * bits // 8, data=mosaic(rgb, pattern).astype(f"<u{bits // 8}").tobytes())
    out = ros.image_to_numpy(msg, "/cam")
    assert out.shape == (48, 64, 3) and out.dtype == rgb.dtype
    err = np.abs(out.astype(float) - rgb)[2:-2, 2:-2].mean() / (257 if bits == 16 else 1)
    assert err < 4, f"{pattern}: mean error {err:.1f}"
    wrong = ros.image_to_numpy(SimpleNamespace(**{**vars(msg), "encoding": f"bayer_{pattern[::-1]}{bits}"}), "/cam")
    assert np.abs(wrong.astype(float) - rgb)[2:-2, 2:-2].mean() / (257 if bits == 16 else 1) > 4 * err


@pytest.mark.parametrize("encoding, make, expected", [
    ("mono8", lambda a: a[..., 0], lambda a: a[..., 0]),
    ("rgb8", lambda a: a[..., :3], lambda a: a[..., :3]),
    ("bgr8", lambda a: a[..., 2::-1], lambda a: a[..., :3]),
    ("rgba8", lambda a: a, lambda a: a),
    ("bgra8", lambda a: a[..., [2, 1, 0, 3]], lambda a: a),
    ("mono16", lambda a: a[..., 0].astype(np.uint16) * 200, lambda a: a[..., 0].astype(np.uint16) * 200),
])
@pytest.mark.parametrize("pad, bigendian", [(0, False), (5, False), (6, True)])
def test_image_encodings_step_padding_and_byte_order(encoding, make, expected, pad, bigendian):
    rgba = np.random.default_rng(2).integers(0, 256, (6, 7, 4)).astype(np.uint8)
    a = np.ascontiguousarray(make(rgba))
    if a.dtype == np.uint16:
        a = a.astype(">u2" if bigendian else "<u2")
    rows = np.concatenate([a.reshape(6, -1).view(np.uint8), np.full((6, pad), 9, np.uint8)], axis=1)
    # rclpy hands data as array.array('B'); rosbags as a numpy array; both work
    msg = SimpleNamespace(height=6, width=7, encoding=encoding, is_bigendian=int(bigendian), step=rows.shape[1],
                          data=array.array("B", rows.tobytes()), header=None)
    out = ros.image_to_numpy(msg)
    np.testing.assert_array_equal(out, expected(rgba))
    assert out.dtype.isnative and out.flags.c_contiguous


@pytest.mark.parametrize("change, match", [
    (dict(encoding="yuv422"), "/cam: image encoding 'yuv422' is not supported"),
    (dict(step=5), "step 5 is less than width 7 x 1 bytes = 7"),
    (dict(data=b"\x00" * 20), "image data holds 20 bytes, expected 42"),
    (dict(width=0), "image size 0x6 must be positive"),
])
def test_bad_image_messages(change, match):
    msg = SimpleNamespace(**{**dict(height=6, width=7, encoding="mono8", is_bigendian=0, step=7, data=bytes(42)),
                             **change})
    with pytest.raises(InputError, match=match):
        ros.image_to_numpy(msg, "/cam")


@pytest.mark.parametrize("fmt", ["tiff", "16UC1; compressedDepth png", "h264"])
def test_unsupported_compressed_formats(fmt):
    with pytest.raises(ros.UnsupportedEncodingError, match="compressed image format"):
        ros.message_to_numpy(SimpleNamespace(format=fmt, data=b"\x89PNG"), "/cam/compressed")


def test_output_messages_on_plain_objects():
    """The output helpers build messages from any constructors (here SimpleNamespace, as rclpy classes would be)."""
    ns = SimpleNamespace
    types = ros.MessageTypes(Image=ns, DisparityImage=ns, PointCloud2=ns, PointField=ns, RegionOfInterest=ns,
                             data=lambda a: array.array("B", a.tobytes()))
    header = ns(stamp=ns(sec=3, nanosec=4), frame_id="cam")
    disp = np.zeros((4, 5), np.float32)
    disp[1:3, 2:4] = 10.0
    mask = disp > 0
    depth = np.where(mask, 1.0, 0.0).astype(np.float32)
    calib = SimpleNamespace(fx=100.0, baseline=0.1, doffs=0.0, cx=2.0, cy=1.5)
    msgs = ros.result_messages(disp, mask, depth, header, calib, types)
    assert msgs["depth"].header is header and msgs["depth"].encoding == "32FC1"
    assert np.isnan(np.frombuffer(msgs["depth"].data, "<f4")).sum() == 16
    assert (msgs["disparity"].t, msgs["disparity"].f) == (0.1, 100.0)
    w = msgs["disparity"].valid_window
    assert (w.x_offset, w.y_offset, w.width, w.height) == (2, 1, 2, 2)
    assert bytes(msgs["mask"].data) == np.where(mask, 255, 0).astype(np.uint8).tobytes()
    pts = np.frombuffer(msgs["points"].data, "<f4").reshape(4, 5, 4)
    np.testing.assert_allclose(pts[1, 2, :3], [0.0, -0.5 * 1.0 / 100.0, 1.0], rtol=1e-6)  # ((u - cx) z / fx, ...)
    assert ros.stamp_ns(ns(stamp=ns(secs=1, nsecs=2))) == 1_000_000_002  # rospy field names


def test_ros_modules_import_without_torch(tmp_path, scene):
    """dtd_runtime.ros / dtd_runtime.ros and a bag run need neither torch nor ROS."""
    import subprocess

    bag = write_bag(tmp_path / "in", "mcap", messages(scene, [T0]))
    script = ("import sys; sys.modules['torch'] = None; sys.modules['rclpy'] = None\n"
              "from dtd_runtime.cli.infer import main\n"
              f"rc = main(['--bag', {str(bag)!r}, '--left-topic', {LEFT!r}, '--right-topic', {RIGHT!r}, "
              f"'--out-bag', {str(tmp_path / 'out')!r}, *{SGM!r}])\n"
              "assert rc == 0 and 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "1 pairs done" in proc.stdout
