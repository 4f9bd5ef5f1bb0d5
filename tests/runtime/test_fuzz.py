"""Fuzzing of every parser that reads untrusted bytes: the only outcomes are a result or a ``DTDError``.

Targets: calibration files of every format through ``StereoCalibration.from_file`` (temp files)
and the text-level readers behind it; ``io.decode_pfm``; ``gt.decode_gt`` for each encoding;
``image.decode_image`` for each accepted format; ``contract.parse_contract`` with random mappings,
mutated valid metadata and non-mappings. Inputs are random bytes/text and structured mutations
of a valid file: truncate, flip, insert or delete bytes, splice two seeds, rewrite header numbers
(binary: 2/4-byte fields near the start, PNG IHDR with a correct CRC; text: numeric tokens).

Examples per test: ``$DTD_FUZZ_EXAMPLES`` (default 60; ``benchmarks/quality/fuzz.py`` runs >= 2000).
With ``$DTD_FUZZ_OUTCOMES`` set, the outcome counts per target are written there as JSON when the
module finishes.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import struct
import tempfile
import time
import zlib
from collections import Counter, defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.calibration import formats
from dtd_runtime.calibration.formats import robotcar
from dtd_runtime.calibration.formats import ros as cal_yaml
from dtd_runtime.model.contract import REQUIRED_KEYS, build_metadata, parse_contract
from dtd_runtime.errors import DTDError
from dtd_runtime.io.gt import decode_gt
from dtd_runtime.io.image import decode_image
from dtd_runtime.io.files import decode_pfm
from dtd_runtime.io.outputs import encode_pfm

EXAMPLES = int(os.environ.get("DTD_FUZZ_EXAMPLES", "60"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=EXAMPLES <= 100,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])
#: target -> outcome ("ok" or an error class name) -> count
OUTCOMES: dict[str, Counter] = defaultdict(Counter)
SECONDS: dict[str, float] = defaultdict(float)


@pytest.fixture(scope="module", autouse=True)
def _report_outcomes():
    yield
    path = os.environ.get("DTD_FUZZ_OUTCOMES")
    if path:
        Path(path).write_text(json.dumps({"examples_setting": EXAMPLES,
                                          "targets": {k: dict(v) for k, v in sorted(OUTCOMES.items())},
                                          "seconds": {k: round(v, 2) for k, v in sorted(SECONDS.items())}}, indent=2))


def _outcome(target: str, fn):
    """Call ``fn``: count its result or DTDError under ``target``; anything else fails the test."""
    t0 = time.perf_counter()
    try:
        result = fn()
    except DTDError as exc:
        OUTCOMES[target][type(exc).__name__] += 1
        assert "\n" not in str(exc), f"multi-line error message: {exc!r}"
        return None
    except BaseException as exc:
        OUTCOMES[target][f"UNEXPECTED {type(exc).__name__}"] += 1
        raise
    finally:
        SECONDS[target] += time.perf_counter() - t0
    OUTCOMES[target]["ok"] += 1
    return result


# ---------------------------------------------------------------- mutation strategies
INTERESTING_INTS = (0, 1, 2, 7, 255, 256, 0x7FFF, 0xFFFF, 0x10000, 100_000, 0x7FFFFFFF, 0xFFFFFFFF)
INTERESTING_NUMBERS = ("0", "-0", "1", "-1", "0.5", "nan", "NaN", "inf", "-inf", ".inf", "-.nan", "1e308", "1e999",
                       "-1e308", "1e-320", "4294967296", "99999999999999999999", "1" * 400, "", "abc", "1,2", "0x10",
                       "+", "-", ".", "e5", "3.5.2", "[", "]", ";")
_NUMBER = re.compile(rb"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


@st.composite
def mutated(draw, seeds: list[bytes], *, text: bool = False) -> bytes:
    """Random bytes, or a seed file truncated / flipped / extended / spliced / with its numbers rewritten."""
    mode = draw(st.sampled_from(["random", "truncate", "flip", "insert", "delete", "splice", "numbers", "numbers",
                                 "header"]))
    if mode == "random":
        if text:
            return draw(st.text(max_size=400)).encode("utf-8", "surrogatepass")
        return draw(st.binary(max_size=600))
    base = bytearray(draw(st.sampled_from(seeds)))
    if mode == "truncate":
        return bytes(base[: draw(st.integers(0, len(base)))])
    if mode == "flip":
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, max(len(base) - 1, 0)))
            if base:
                base[i] = draw(st.integers(0, 255)) if draw(st.booleans()) else base[i] ^ (1 << draw(st.integers(0, 7)))
        return bytes(base)
    if mode == "insert":
        i = draw(st.integers(0, len(base)))
        filler = draw(st.binary(min_size=1, max_size=64)) if not text else draw(st.text(min_size=1, max_size=32)).encode()
        return bytes(base[:i]) + filler + bytes(base[i:])
    if mode == "delete":
        i = draw(st.integers(0, len(base)))
        j = draw(st.integers(i, min(len(base), i + 64)))
        return bytes(base[:i] + base[j:])
    if mode == "splice":
        other = draw(st.sampled_from(seeds))
        return bytes(base[: draw(st.integers(0, len(base)))]) + other[draw(st.integers(0, len(other))):]
    if mode == "numbers" and text:
        spans = [m.span() for m in _NUMBER.finditer(bytes(base))]
        if spans:
            for _ in range(draw(st.integers(1, 4))):
                a, b = draw(st.sampled_from(spans))
                new = draw(st.one_of(st.sampled_from(INTERESTING_NUMBERS),
                                     st.floats(allow_nan=True, allow_infinity=True).map(repr),
                                     st.integers(-(2 ** 70), 2 ** 70).map(str))).encode()
                base = base[:a] + new + base[b:]
                spans = [m.span() for m in _NUMBER.finditer(bytes(base))] or [(0, 0)]
        return bytes(base)
    # binary header numbers: rewrite a 1/2/4-byte field in the first 64 bytes, either byte order
    if len(base) < 4:
        return bytes(base)
    width = draw(st.sampled_from([1, 2, 4]))
    at = draw(st.integers(0, min(64, len(base)) - width))
    value = draw(st.one_of(st.sampled_from(INTERESTING_INTS), st.integers(0, 2 ** 32 - 1))) % (1 << (8 * width))
    base[at:at + width] = value.to_bytes(width, draw(st.sampled_from(["big", "little"])))
    return bytes(base)


@st.composite
def png_ihdr(draw, seeds: list[bytes]) -> bytes:
    """A valid PNG whose IHDR width/height/bit depth/colour type are rewritten with a correct CRC."""
    png = bytearray(draw(st.sampled_from([s for s in seeds if s[:8] == b"\x89PNG\r\n\x1a\n"])))
    w = draw(st.one_of(st.sampled_from(INTERESTING_INTS), st.integers(0, 5000)))
    h = draw(st.one_of(st.sampled_from(INTERESTING_INTS), st.integers(0, 5000)))
    depth = draw(st.sampled_from([1, 2, 4, 8, 16, 3, 0, 255]))
    ctype = draw(st.sampled_from([0, 2, 3, 4, 6, 1, 7]))
    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, png[26], png[27], png[28])
    png[16:29] = ihdr
    png[29:33] = struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return bytes(png)


# ---------------------------------------------------------------- seeds
RNG = np.random.default_rng(0)


def _enc(ext: str, img: np.ndarray, *params: int) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    assert ok, ext
    return buf.tobytes()


_IMG = RNG.integers(0, 255, (12, 17, 3), dtype=np.uint8)
IMAGE_SEEDS = {
    "PNG": [_enc(".png", _IMG), _enc(".png", _IMG[..., 0]), _enc(".png", _IMG.astype(np.uint16) * 200),
            _enc(".png", np.dstack([_IMG, _IMG[..., :1]]))],
    "JPEG": [_enc(".jpg", _IMG), _enc(".jpg", _IMG[..., 0])],
    "BMP": [_enc(".bmp", _IMG), _enc(".bmp", _IMG[..., 0])],
    "PNM": [_enc(".ppm", _IMG), _enc(".pgm", _IMG[..., 0]), _enc(".pgm", _IMG[..., 0].astype(np.uint16) * 99),
            _enc(".pbm", (_IMG[..., 0] > 128).astype(np.uint8))],
    "TIFF": [_enc(".tif", _IMG), _enc(".tiff", _IMG[..., 0].astype(np.uint16) * 100)],
    "WebP": [_enc(".webp", _IMG, cv2.IMWRITE_WEBP_QUALITY, 101), _enc(".webp", _IMG, cv2.IMWRITE_WEBP_QUALITY, 70)],
}
ALL_IMAGE_SEEDS = [s for seeds in IMAGE_SEEDS.values() for s in seeds]

_DISP = np.array([[0.0, 10.5, 20.25, 3.0], [40.0, 0.0, 63.75, 1.0], [2.0, 4.0, 8.0, 16.0]], np.float32)


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _npz(array: np.ndarray, compressed: bool = False) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, array)
    return buf.getvalue()


_PFM = encode_pfm(np.where(_DISP > 0, _DISP, np.inf).astype(np.float32))
GT_SEEDS = {
    "png_u16_div256": [_enc(".png", np.round(_DISP * 256).astype(np.uint16))],
    "png_u8_div4": [_enc(".png", np.round(_DISP * 4).clip(0, 255).astype(np.uint8)),
                    b"P5\n4 3\n255\n" + np.round(_DISP * 4).clip(0, 255).astype(np.uint8).tobytes()],
    "pfm_float32": [_PFM, b"PF\n2 1\n1.0\n" + np.ones(6, ">f4").tobytes()],
    "npz_skimage": [_npz(_DISP), _npz(_DISP, compressed=True)],
    "npy_depth": [_npy(_DISP), _npy(_DISP.astype(np.float64)), _npy(_DISP[None])],
}

_MAT = "!!opencv-matrix\n   rows: {r}\n   cols: {c}\n   dt: d\n   data: [ {d} ]\n"
_K = "600., 0., 320., 0., 600., 240., 0., 0., 1."
OPENCV_YAML = ("%YAML:1.0\n---\nimage_size: [ 640, 480 ]\nK1: " + _MAT.format(r=3, c=3, d=_K)
               + "D1: " + _MAT.format(r=1, c=5, d="0.01, -0.02, 0., 0., 0.")
               + "K2: " + _MAT.format(r=3, c=3, d=_K) + "D2: " + _MAT.format(r=1, c=5, d="0., 0., 0., 0., 0.")
               + "R: " + _MAT.format(r=3, c=3, d="1., 0., 0., 0., 1., 0., 0., 0., 1.")
               + "T: " + _MAT.format(r=3, c=1, d="-0.12, 0.001, 0.") + "T_units: m\n")
_XMAT = '<{n} type_id="opencv-matrix"><rows>{r}</rows><cols>{c}</cols><dt>d</dt><data>{d}</data></{n}>\n'
OPENCV_XML = ('<?xml version="1.0"?>\n<opencv_storage>\n<imageSize>640 480</imageSize>\n'
              + _XMAT.format(n="M1", r=3, c=3, d=_K.replace(",", " ")) + _XMAT.format(n="M2", r=3, c=3, d=_K.replace(",", " "))
              + _XMAT.format(n="R", r=3, c=1, d="0.01 0 0") + _XMAT.format(n="T", r=3, c=1, d="-120 0 0")
              + "<T_units>mm</T_units>\n</opencv_storage>\n")
KITTI = ("calib_time: 09-Jan-2012 13:57:47\nS_rect_02: 1.242000e+03 3.750000e+02\n"
         "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 "
         "2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\n"
         "P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 "
         "2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03\n")
KITTI_ODOMETRY = "P2: 7.0e+02 0 6.0e+02 0 0 7.0e+02 1.7e+02 0 0 0 1 0\nP3: 7.0e+02 0 6.0e+02 -3.8e+02 0 7.0e+02 1.7e+02 0 0 0 1 0\n"
MIDDLEBURY = ("cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]\ncam1=[999.421 0 326.96; 0 999.421 252.932; 0 0 1]\n"
              "doffs=32.778\nbaseline=193.001\nwidth=741\nheight=497\nndisp=70\n")
ROBOTCAR_LEFT = ("983.044006 983.044006 643.646973 493.378998\n0.000000 0.000000 1.000000 0.000000\n"
                 "1.000000 0.000000 0.000000 0.000000\n0.000000 1.000000 0.000000 0.000000\n"
                 "0.000000 0.000000 0.000000 1.000000\n")
ROBOTCAR_RIGHT = ROBOTCAR_LEFT.replace("1.000000 0.000000 0.000000 0.000000", "1.000000 0.000000 0.000000 0.239983")


def _cv2_written_yaml() -> str:
    """A calibration as cv2.FileStorage writes it: 1-D arrays as opencv-nd-matrix, unused extra keys, a nested map."""
    fs = cv2.FileStorage(".yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    for key, value in (("image_size", np.array([640, 480])), ("K1", np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])),
                       ("D1", np.array([0.01, -0.02, 0, 0, 0])), ("R", np.eye(3)), ("T", np.array([-0.12, 0.001, 0])),
                       ("per_view_errors", np.array([0.2, 0.3]))):
        fs.write(key, value)
    fs.write("K2", np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]]))
    fs.startWriteStruct("info", cv2.FileNode_MAP)
    fs.write("board", np.array([9, 6]))
    fs.endWriteStruct()
    return fs.releaseAndGetString()


OPENCV_YAML_CV2 = _cv2_written_yaml()
_ROS_MAT = "{k}:\n  rows: {r}\n  cols: {c}\n  data: [{d}]\n"
ROS_LEFT, ROS_RIGHT = (
    "image_width: 640\nimage_height: 480\ncamera_name: " + name + "\n"
    + _ROS_MAT.format(k="camera_matrix", r=3, c=3, d="600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0")
    + "distortion_model: plumb_bob\n" + _ROS_MAT.format(k="distortion_coefficients", r=1, c=5, d="-0.1, 0.02, 0.0, 0.0, 0.0")
    + _ROS_MAT.format(k="rectification_matrix", r=3, c=3, d="1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0")
    + _ROS_MAT.format(k="projection_matrix", r=3, c=4, d=f"600.0, 0.0, 320.0, {tx}, 0.0, 600.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0")
    for name, tx in (("left", "0.0"), ("right", "-72.0")))
KALIBR = ("cam0:\n  camera_model: pinhole\n  distortion_coeffs: [-0.28, 0.07, 0.0002, 1.7e-05]\n  distortion_model: radtan\n"
          "  intrinsics: [458.654, 457.296, 367.215, 248.375]\n  resolution: [752, 480]\n  rostopic: /cam0/image_raw\n"
          "cam1:\n  T_cn_cnm1:\n  - [0.99999, 0.00231, 0.00037, -0.11007]\n  - [-0.00231, 0.99996, 0.00814, 0.00039]\n"
          "  - [-0.00035, -0.00814, 0.99996, -0.00085]\n  - [0.0, 0.0, 0.0, 1.0]\n  camera_model: pinhole\n"
          "  distortion_coeffs: [-0.28, 0.07, -0.0001, -3.6e-05]\n  distortion_model: radtan\n"
          "  intrinsics: [457.587, 456.134, 379.999, 255.238]\n  resolution: [752, 480]\n  rostopic: /cam1/image_raw\n")
KALIBR_EQUI = KALIBR.replace("radtan", "equidistant")
CALIB_SEEDS = {
    "opencv_yaml": ("calib.yml", [OPENCV_YAML.encode(), OPENCV_YAML_CV2.encode()]),
    "ros_yaml": ("left.yaml", [ROS_LEFT.encode()]),
    "kalibr": ("camchain.yaml", [KALIBR.encode(), KALIBR_EQUI.encode()]),
    "opencv_xml": ("calib.xml", [OPENCV_XML.encode()]),
    "kitti": ("calib_cam_to_cam.txt", [KITTI.encode(), KITTI_ODOMETRY.encode()]),
    "middlebury": ("calib.txt", [MIDDLEBURY.encode()]),
    "robotcar": ("stereo_wide_left.txt", [ROBOTCAR_LEFT.encode()]),
}


def test_seeds_are_valid():
    """Every seed parses: the mutations start from real files."""
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "stereo_wide_right.txt").write_text(ROBOTCAR_RIGHT)
        (Path(tmp) / "right.yaml").write_text(ROS_RIGHT)
        for name, seeds in CALIB_SEEDS.values():
            for seed in seeds:
                (Path(tmp) / name).write_bytes(seed)
                assert StereoCalibration.from_file(Path(tmp) / name).fx > 0
    for fmt, seeds in IMAGE_SEEDS.items():
        for seed in seeds:
            assert decode_image(seed, source=fmt).shape[:2] == (12, 17)
    for encoding, seeds in GT_SEEDS.items():
        for seed in seeds:
            assert decode_gt(seed, encoding).values.ndim == 2
    assert parse_contract(_META).input_width == 96


# ---------------------------------------------------------------- calibration
@pytest.fixture(scope="module")
def calib_dir():
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "stereo_wide_right.txt").write_text(ROBOTCAR_RIGHT)
        (Path(tmp) / "right.yaml").write_text(ROS_RIGHT)
        yield Path(tmp)


@pytest.mark.parametrize("fmt", sorted(CALIB_SEEDS))
@FUZZ
@given(data=st.data())
def test_fuzz_calibration_files(calib_dir, fmt, data):
    name, seeds = CALIB_SEEDS[fmt]
    blob = data.draw(mutated(seeds, text=True))
    path = calib_dir / name
    path.write_bytes(blob)
    calib = _outcome(f"calibration.from_file[{fmt}]", lambda: StereoCalibration.from_file(path))
    if calib is not None:
        assert math.isfinite(calib.fx) and calib.fx > 0 and math.isfinite(calib.baseline) and calib.baseline > 0
        assert math.isfinite(calib.doffs)
        if calib.needs_rectification and math.prod(calib.image_size) <= 1_000_000:  # an accepted rig's maps build
            _outcome(f"calibration.rectifier[{fmt}]", lambda: calib.rectifier()._get_maps())


_TEXT_READERS = {
    "opencv": lambda text: StereoCalibration(**formats.read_opencv(text, "fuzz")),
    "kitti": lambda text: StereoCalibration(**formats.read_kitti(text, "fuzz")),
    "middlebury": lambda text: StereoCalibration(**formats.read_middlebury(text, "fuzz")),
    "robotcar_rows": lambda text: robotcar.robotcar_rows(text),
    "ros_yaml": lambda text: StereoCalibration(**cal_yaml.camera_info_fields(cal_yaml.ros_yaml_camera(text, "fuzz"),
                                                                           cal_yaml.ros_yaml_camera(ROS_RIGHT, "right"))),
    "kalibr": lambda text: StereoCalibration(**formats.read_kalibr(text, "fuzz")),
}
_ALL_CALIB_SEEDS = [s for _, seeds in CALIB_SEEDS.values() for s in seeds]


@pytest.mark.parametrize("reader", sorted(_TEXT_READERS))
@FUZZ
@given(data=st.data())
def test_fuzz_calibration_text_readers(reader, data):
    blob = data.draw(st.one_of(mutated(_ALL_CALIB_SEEDS, text=True), st.text(max_size=300).map(str.encode)))
    text = blob.decode("utf-8", "replace")
    _outcome(f"calibration.{reader}(text)", lambda: _TEXT_READERS[reader](text))


# ---------------------------------------------------------------- PFM, GT, images
@FUZZ
@given(blob=mutated(GT_SEEDS["pfm_float32"]))
def test_fuzz_decode_pfm(blob):
    arr = _outcome("io.decode_pfm", lambda: decode_pfm(blob))
    if arr is not None:
        assert arr.dtype == np.float32 and arr.ndim in (2, 3)


@pytest.mark.parametrize("encoding", sorted(GT_SEEDS))
@FUZZ
@given(data=st.data())
def test_fuzz_decode_gt(encoding, data):
    seeds = GT_SEEDS[encoding]
    strategies = [mutated(seeds)] + ([png_ihdr(seeds)] if any(s[:4] == b"\x89PNG" for s in seeds) else [])
    blob = data.draw(st.one_of(*strategies))
    gt = _outcome(f"gt.decode_gt[{encoding}]", lambda: decode_gt(blob, encoding))
    if gt is not None:
        v = gt.values
        assert v.ndim == 2 and v.dtype == np.float32 and np.isfinite(v).all() and (v >= 0).all()


@FUZZ
@given(encoding=st.one_of(st.text(max_size=20), st.sampled_from(["png_u8_div", "png_u8_div0", "png_u8_div-1",
                                                                  "png_u8_div9999999", "PFM_FLOAT32"])),
       blob=st.sampled_from([s for seeds in GT_SEEDS.values() for s in seeds]))
def test_fuzz_decode_gt_encoding_names(encoding, blob):
    _outcome("gt.decode_gt[random encoding]", lambda: decode_gt(blob, encoding))


@pytest.mark.parametrize("fmt", sorted(IMAGE_SEEDS))
@FUZZ
@given(data=st.data())
def test_fuzz_decode_image(fmt, data):
    seeds = IMAGE_SEEDS[fmt]
    strategies = [mutated(seeds), mutated(ALL_IMAGE_SEEDS)] + ([png_ihdr(seeds)] if fmt == "PNG" else [])
    blob = data.draw(st.one_of(*strategies))
    img = _outcome(f"image.decode_image[{fmt}]", lambda: decode_image(blob, max_pixels=4_000_000))
    if img is not None:
        assert img.dtype in (np.uint8, np.uint16) and img.ndim in (2, 3) and img.shape[0] * img.shape[1] <= 4_000_000


# ---------------------------------------------------------------- model metadata
_META = build_metadata(config={"encoder": "dino_vits8", "height": 48}, zeta=0.2, input_height=48, input_width=96,
                       weights="trained", package_version="0.1.0", precision="fp32", export_date="2024-01-01",
                       source_sha256={"dtd.pth": "ab" * 32}, quantization_deviation={"mean_abs_px": 0.1})
_VALUES = st.one_of(st.text(max_size=30), st.integers(), st.floats(allow_nan=True, allow_infinity=True), st.none(),
                    st.booleans(), st.lists(st.integers(), max_size=3), st.binary(max_size=10),
                    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3),
                    st.sampled_from(INTERESTING_NUMBERS + ("[" * 5000, "{" * 3000, '{"a": ' * 2000, "null",
                                                           "[]", "{}", "0.1.0", "1.0.0", "0", "1e999")))


NASTY_VALUES = (["[" * 5000, "{" * 3000, '{"a": ' * 2000, '{"a": 1}' + " " * 10, "1" * 5000, 10 ** 5000,
                          1e308, float("inf"), float("nan"), -1, 0, 2 ** 63, "48.5", 48.5, "0x30", " 48 ", "٤٨", b"48",
                          "9" * 18, "99999", True, "\n", "\x00"])
_NASTY = st.sampled_from(NASTY_VALUES)


@st.composite
def metadata(draw):
    kind = draw(st.sampled_from(["mutated", "mutated", "random dict", "not a mapping"]))
    if kind == "not a mapping":
        return draw(st.one_of(st.text(max_size=50), st.integers(), st.none(), st.lists(st.text(max_size=5), max_size=4),
                              st.binary(max_size=20)))
    if kind == "random dict":
        keys = st.one_of(st.sampled_from(sorted(_META)), st.text(max_size=12))
        return draw(st.dictionaries(keys, _VALUES, max_size=14))
    meta = dict(_META)
    for _ in range(draw(st.integers(1, 4))):
        key = draw(st.sampled_from(sorted(_META)))
        action = draw(st.sampled_from(["replace", "delete", "mutate"]))
        if action == "delete":
            meta.pop(key, None)
        elif action == "replace":
            meta[key] = draw(st.one_of(_VALUES, _NASTY))
        elif isinstance(meta.get(key), str):
            raw = meta[key].encode()
            meta[key] = draw(mutated([raw] if raw else [b"0"], text=True)).decode("utf-8", "replace")
    return meta


@FUZZ
@given(meta=metadata(), runtime=st.sampled_from([None, "0.1.0", "1.2.3", "0", "", "x"]))
def test_fuzz_parse_contract(meta, runtime):
    contract = _outcome("contract.parse_contract", lambda: parse_contract(meta, runtime_version=runtime))
    if contract is not None:
        assert contract.input_height > 0 and contract.input_width > 0 and 0 <= contract.zeta <= 2
        assert all(k in meta for k in REQUIRED_KEYS)


@pytest.mark.parametrize("key", sorted(_META))
def test_contract_nasty_values_each_key(key):
    """Every awkward value in every key, deterministically (the random search meets each one rarely)."""
    for value in NASTY_VALUES:
        meta = dict(_META)
        meta[key] = value
        _outcome("contract.parse_contract[nasty value per key]", lambda: parse_contract(meta))



def test_opencv_matrix_without_cols_does_not_corrupt_the_heap():
    """Regression (found by this fuzzer): cv2's FileNode.mat() on a matrix lacking ``cols`` corrupted the heap,
    aborting the process after a few thousand parses; the reader now checks the entries itself."""
    text = OPENCV_YAML.replace("cols: 3", "colr: 3", 1)
    for _ in range(3000):
        with pytest.raises(DTDError):
            StereoCalibration(**formats.read_opencv(text, "fuzz"))
