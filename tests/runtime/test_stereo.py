"""StereoDepth with the SGM and ONNX backends: resize scaling, crop, inputs, model checks, threads."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from dtd_testing.onnx_models import build_model, contract_metadata, with_external_data, write_model
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.errors import InputError, ModelError, UsageError
from dtd_runtime.backends import find_model, user_cache_model_path
from dtd_runtime.model.file import external_data_locations
from dtd_runtime.backends.onnxruntime import OnnxBackend
from dtd_runtime.stereo import StereoDepth, StereoResult

CALIB = StereoCalibration.from_focal_baseline(500.0, 0.2)


@pytest.fixture(scope="module")
def textured_pair():
    rng = np.random.default_rng(3)
    import cv2

    tex = cv2.GaussianBlur(rng.random((180, 380)).astype(np.float32), (0, 0), 1.2)
    tex = ((tex - tex.min()) / (tex.max() - tex.min()) * 255).astype(np.uint8)
    left, right = tex[:, :360], tex[:, 20:380]  # disparity 20 px everywhere
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("models")


@pytest.mark.parametrize("width, height, crop", [(360, 180, 0.0), (200, 100, 0.0), (360, 180, 0.2), (97, 61, 0.25)])
def test_onnx_constant_model_scales_disparity(model_dir, width, height, crop):
    net_h, net_w, k = 48, 96, 6.0
    path = write_model(model_dir / f"const_{width}_{height}_{crop}.onnx", net_h, net_w, kind="constant", scale=k)
    engine = StereoDepth(model=path, calibration=CALIB, crop_bottom=crop)
    img = np.full((height, width, 3), 128, np.uint8)
    res = engine.predict(img, img)
    keep = height - int(round(height * crop))
    assert res.disparity.shape == (height, width) and res.disparity.dtype == np.float32
    # disparity on the network input times (image width / network width)
    np.testing.assert_allclose(res.disparity[:keep], k * width / net_w, rtol=1e-5)
    assert res.mask[:keep].all() and not res.mask[keep:].any() and not res.disparity[keep:].any()
    np.testing.assert_allclose(res.depth[:keep], 500 * 0.2 / (k * width / net_w), rtol=1e-5)
    assert not res.depth[keep:].any()
    assert res.backend == "onnx" and set(res.timings) >= {"rectify", "inference", "total"}


def test_result_is_frozen_and_read_only(textured_pair):
    res = StereoDepth(backend="sgm", calibration=CALIB, sgm_params=None).predict(*textured_pair)
    assert isinstance(res, StereoResult)
    with pytest.raises(AttributeError):
        res.depth = None
    with pytest.raises(ValueError):
        res.disparity[0, 0] = 1
    valid = res.mask[:, 160:]
    assert valid.mean() > 0.9
    np.testing.assert_allclose(np.median(res.disparity[:, 160:][valid]), 20, atol=0.2)
    np.testing.assert_allclose(np.median(res.depth[:, 160:][valid]), 5.0, rtol=0.01)


@pytest.mark.parametrize("variant", ["gray", "gray3d", "rgb", "bgr", "rgba", "u16", "u16_12bit", "float"])
def test_valid_image_variants_agree(textured_pair, variant):
    left, right = textured_pair
    ref = StereoDepth(backend="sgm").predict(left, right)
    order = "rgb"
    if variant == "gray3d":
        left, right = left[:, :, None], right[:, :, None]
    elif variant in ("rgb", "bgr", "rgba"):
        left, right = (np.repeat(x[:, :, None], 4 if variant == "rgba" else 3, axis=2) for x in (left, right))
        order = variant if variant == "bgr" else "rgb"
    elif variant == "u16":
        left, right = left.astype(np.uint16) * 257, right.astype(np.uint16) * 257
    elif variant == "u16_12bit":  # a 12-bit sensor in uint16: values above 8 bits, scaled by 4095
        left, right = left.astype(np.uint16) * 16, right.astype(np.uint16) * 16
    elif variant == "float":
        left, right = left.astype(np.float32) / 255, right.astype(np.float32) / 255
    res = StereoDepth(backend="sgm", color_order=order).predict(left, right)
    agree = (res.disparity == ref.disparity).mean()
    assert agree > 0.98, agree
    assert res.depth is None


BAD = {
    "size mismatch": (np.zeros((100, 300), np.uint8), np.zeros((100, 301), np.uint8), "must match"),
    "dtype mismatch": (np.zeros((100, 300), np.uint8), np.zeros((100, 300), np.uint16), "must match"),
    "too small": (np.zeros((20, 300), np.uint8), np.zeros((20, 300), np.uint8), "too small"),
    "too narrow for sgm": (np.zeros((100, 120), np.uint8), np.zeros((100, 120), np.uint8), "too small for SGM"),
    "nan": (np.full((100, 300), np.nan, np.float32), np.zeros((100, 300), np.float32), "NaN or inf"),
    "inf": (np.zeros((100, 300), np.float32), np.full((100, 300), np.inf, np.float32), "NaN or inf"),
    "int32": (np.zeros((100, 300), np.int32), np.zeros((100, 300), np.int32), "dtype"),
    "5 channels": (np.zeros((100, 300, 5), np.uint8), np.zeros((100, 300, 5), np.uint8), "shape"),
    "1-d": (np.zeros(300, np.uint8), np.zeros(300, np.uint8), "shape"),
    "list": ([[0]], [[0]], "numpy array"),
    "too many pixels": (np.zeros((3000, 3000), np.uint8), np.zeros((3000, 3000), np.uint8), "exceeds the limit"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_inputs(case):
    left, right, match = BAD[case]
    with pytest.raises(InputError, match=match):
        StereoDepth(backend="sgm", max_pixels=5_000_000).predict(left, right)


def test_image_too_small_for_model(model_dir):
    path = write_model(model_dir / "big.onnx", 256, 512)
    with pytest.raises(InputError, match="too small for the model"):
        StereoDepth(model=path).predict(np.zeros((40, 100), np.uint8), np.zeros((40, 100), np.uint8))


@pytest.mark.parametrize("kwargs, match", [
    (dict(), "no model"), (dict(backend="gpu"), "backend"), (dict(backend="sgm", color_order="yuv"), "color_order"),
    (dict(backend="sgm", crop_bottom=0.95), "crop_bottom"), (dict(backend="sgm", bits=9), "bits"),
    (dict(backend="sgm", model="x.onnx"), "not both"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(UsageError, match=match):
        StereoDepth(**kwargs)


def _bad_model(path, kind):
    if kind == "missing":
        return path
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("this is not an onnx model\n")
    elif kind == "png":
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 64)
    elif kind == "truncated":
        data = build_model().SerializeToString()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "no contract":
        write_model(path, metadata=None)
    elif kind == "old major version":
        write_model(path, metadata=contract_metadata(48, 96, **{"dtd.package_version": "7.0.0"}))
    elif kind == "wrong input names":
        write_model(path, input_names=("a", "b"))
    elif kind == "no mask output":
        write_model(path, output_names=("disparity", "confidence"))
    elif kind == "size mismatch with contract":
        write_model(path, metadata=contract_metadata(64, 96))
    elif kind == "folder":
        path.mkdir()
    return path


@pytest.mark.parametrize("kind, match", [
    ("missing", "no such file"), ("empty", "empty"), ("text", "ONNX"), ("png", "ONNX"), ("truncated", "ONNX|DTD"),
    ("no contract", "not a DTD model"), ("old major version", "7.0.0"), ("wrong input names", "inputs"),
    ("no mask output", "lack mask"), ("size mismatch with contract", "expected float32"), ("folder", "not a file"),
])
def test_bad_models(tmp_path, kind, match):
    path = _bad_model(tmp_path / "model.onnx", kind)
    with pytest.raises(ModelError, match=match) as info:
        StereoDepth(model=path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("location, ok", [("../outside.bin", False), ("/etc/passwd", False),
                                          ("sub/../../x.bin", False), ("weights.bin", True)])
def test_external_data_must_stay_in_model_folder(tmp_path, location, ok):
    data = with_external_data(location)
    assert external_data_locations(data) == [location]
    folder = tmp_path / "m"
    folder.mkdir()
    (folder / "model.onnx").write_bytes(data)
    (folder / "weights.bin").write_bytes(np.float32(10).tobytes())
    (tmp_path / "outside.bin").write_bytes(np.float32(10).tobytes())
    if ok:
        assert OnnxBackend(folder / "model.onnx").contract.input_width == 96
    else:
        with pytest.raises(ModelError, match="external data|outside|absolute"):
            OnnxBackend(folder / "model.onnx")


def test_session_threads_and_contract(model_dir):
    path = write_model(model_dir / "t.onnx")
    backend = OnnxBackend(path, threads=3)
    assert backend.session.get_session_options().intra_op_num_threads == 3
    assert backend.session.get_session_options().inter_op_num_threads == 1
    assert backend.input_size == (96, 48) and backend.contract.weights == "random"


def test_find_model_order(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv("DTD_MODEL", raising=False)
    assert user_cache_model_path() == tmp_path / "cache" / "dtd-runtime" / "model.onnx"
    assert find_model(None) is None
    user_cache_model_path().parent.mkdir(parents=True)
    user_cache_model_path().write_bytes(b"x")
    assert find_model(None) == user_cache_model_path()
    monkeypatch.setenv("DTD_MODEL", str(tmp_path / "env.onnx"))
    assert find_model(None) == tmp_path / "env.onnx"
    assert find_model("cli.onnx").name == "cli.onnx"


@pytest.mark.parametrize("backend", ["sgm", "onnx", "openvino"])
def test_four_threads_match_serial(model_dir, textured_pair, backend):
    rng = np.random.default_rng(1)
    if backend != "sgm":
        if backend == "openvino":
            pytest.importorskip("openvino")
        engine = StereoDepth(model=write_model(model_dir / "abs.onnx", kind="absdiff", scale=30.0), backend=backend,
                             calibration=CALIB)
        pairs = [tuple(rng.integers(0, 255, (120, 240, 3), dtype=np.uint8) for _ in range(2)) for _ in range(8)]
    else:
        engine = StereoDepth(backend="sgm", calibration=CALIB, sgm_params=None)
        left, right = textured_pair
        pairs = [(np.roll(left, i * 3, axis=0), np.roll(right, i * 3, axis=0)) for i in range(8)]
    serial = [engine.predict(l, r) for l, r in pairs]
    results: dict[tuple[int, int, int], StereoResult] = {}
    errors = []

    def work(worker: int) -> None:
        try:
            for rep in range(2):
                for i in range(worker, len(pairs), 4) if rep == 0 else range(len(pairs)):
                    results[(worker, rep, i)] = engine.predict(*pairs[i])
        except Exception as exc:  # collected for the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(results) > len(pairs)
    for (_, _, i), res in results.items():
        np.testing.assert_array_equal(res.disparity, serial[i].disparity)
        np.testing.assert_array_equal(res.mask, serial[i].mask)
        np.testing.assert_array_equal(res.depth, serial[i].depth)


def test_feature_mask_does_not_invalidate_the_dense_disparity(tmp_path):
    """DTD's disparity is dense (propagation fills masked features): mask = valid, feature_mask = the network's."""
    from dtd_testing.onnx_models import write_model

    path = write_model(tmp_path / "m.onnx", 48, 96, kind="constant", scale=6.0, mask_above=0.01)
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (48, 96, 3), dtype=np.uint8)
    right = left.copy()
    right[:, 48:] = 255 - right[:, 48:]  # differs on the right half only
    res = StereoDepth(model=path).predict(left, right)
    np.testing.assert_allclose(res.disparity, 6.0, rtol=1e-6)
    assert res.mask.all()
    assert res.feature_mask is not None and not res.feature_mask[:, :48].any() and res.feature_mask[:, 48:].all()
    wide = np.tile(left, (1, 3, 1))
    assert StereoDepth(backend="sgm").predict(wide, wide).feature_mask is None


@pytest.mark.parametrize("size,interp", [((40, 30), "area"), ((160, 120), "linear"), ((40, 120), "linear")])
def test_network_input_resizes_as_predict(size, interp):
    """An 80x60 image to (W, H): area interpolation only when both sides shrink, else bilinear."""
    import cv2

    from dtd_runtime.stereo import network_input

    rng = np.random.default_rng(0)
    image = rng.random((60, 80, 3)).astype(np.float32)
    out = network_input(image, size)
    assert out.shape == (size[1], size[0], 3)
    flag = cv2.INTER_AREA if interp == "area" else cv2.INTER_LINEAR
    np.testing.assert_array_equal(out, cv2.resize(image, size, interpolation=flag))


def test_image_disparity_rescales_and_drops_tiny_values():
    """Network disparity 2 px at width 8 -> 6 px at width 24; a value at or below DISPARITY_EPS is invalid."""
    from dtd_runtime.stereo import DISPARITY_EPS, image_disparity

    disp = np.full((4, 8), 2.0, np.float32)
    disp[:, :4] = DISPARITY_EPS / 4  # 0.75 eps once scaled by 24 / 8: invalid
    disp_i, mask_i = image_disparity(disp, np.ones((4, 8), bool), (24, 12))
    assert disp_i.shape == mask_i.shape == (12, 24)
    np.testing.assert_allclose(disp_i[:, 14:], 6.0, rtol=1e-6)
    assert mask_i[:, 14:].all() and not mask_i[:, :10].any() and np.all(disp_i[:, :10] == 0)
