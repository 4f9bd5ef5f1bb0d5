"""GT readers (every encoding, bad files, fuzzing) and dataset discovery (cases, KITTI, RobotCar)."""

from __future__ import annotations

import io
import json
import logging
import struct
import zlib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from dtd_runtime.errors import DTDError, InputError
from dtd_runtime.evaluation.datasets import discover, load_gt_depth
from dtd_runtime.io.gt import ENCODINGS, decode_gt, guess_encoding, read_gt
from dtd_runtime.io.outputs import encode_pfm

DISP = np.array([[0.0, 10.5, 20.25], [40.0, 0.0, 63.75]], np.float32)


def _png(array: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", array)
    assert ok
    return buf.tobytes()


def _pgm(array: np.ndarray) -> bytes:
    return b"P5\n%d %d\n255\n" % (array.shape[1], array.shape[0]) + array.astype(np.uint8).tobytes()


def _npz(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, array)
    return buf.getvalue()


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _samples() -> dict:
    pfm = DISP.copy()
    pfm[pfm == 0] = np.inf  # PFM marks invalid with inf
    npz = DISP.copy()
    npz[npz == 0] = np.nan
    return {
        "png_u16_div256": _png(np.round(DISP * 256).astype(np.uint16)),
        "png_u8_div4": _png(np.round(DISP * 4).clip(0, 255).astype(np.uint8)),
        "pfm_float32": encode_pfm(pfm),
        "npz_skimage": _npz(npz),
        "npy_depth": _npy(DISP),
    }


@pytest.mark.parametrize("encoding", sorted(_samples()))
def test_decode_each_encoding(encoding):
    gt = decode_gt(_samples()[encoding], encoding)
    expected = DISP if encoding != "png_u8_div4" else np.round(DISP * 4).clip(0, 255) / 4
    np.testing.assert_allclose(gt.values, expected, rtol=1e-6)
    assert gt.values.dtype == np.float32
    assert gt.kind == ("depth" if encoding == "npy_depth" else "disparity")


def test_pgm_u8_div16():
    raw = np.array([[0, 80, 224]], np.uint8)
    np.testing.assert_allclose(decode_gt(_pgm(raw), "png_u8_div16").values, [[0, 5, 14]])


@pytest.mark.parametrize("encoding, data, match", [
    ("png_u16_div512", b"\x89PNG", "unknown GT encoding"),
    ("exr_half", b"", "unknown GT encoding"),
    ("png_u8_div0", b"", "unknown GT encoding"),
    ("png_u16_div256", _png(np.zeros((4, 4), np.uint8)), "16-bit"),
    ("png_u8_div4", _png(np.zeros((4, 4), np.uint16)), "8-bit"),
    ("png_u16_div256", _png(np.zeros((4, 4, 3), np.uint16) + np.array([1, 2, 3], np.uint16)), "one channel"),
    ("png_u16_div256", b"not a png at all", "decode|not"),
    ("pfm_float32", b"PF\n2 2\n-1\n" + b"\0" * 4, "truncated"),
    ("npz_skimage", _npy(DISP), "archive"),
    ("npz_skimage", b"PK\x03\x04garbage", "numpy"),
    ("npy_depth", _npy(np.array(["a", "b"])), "numeric|2-D"),
    ("npy_depth", _npy(np.zeros((2, 3, 4))), "2-D"),
    ("npy_depth", _npy(np.array([{"x": 1}], dtype=object)), "numpy"),  # pickles are refused
])
def test_bad_gt_bytes(encoding, data, match):
    with pytest.raises(InputError, match=match):
        decode_gt(data, encoding)


def test_png_header_announcing_huge_image_is_refused_before_decoding():
    ihdr = struct.pack(">IIBBBBB", 100_000, 100_000, 16, 0, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    data = b"\x89PNG\r\n\x1a\n" + chunk + b"\0\0\0\0IEND\xaeB`\x82"
    with pytest.raises(InputError, match="exceeds"):
        decode_gt(data, "png_u16_div256")


@pytest.mark.parametrize("name, encoding", [("d.pfm", "pfm_float32"), ("d.npz", "npz_skimage"), ("depth_gt.npy", "npy_depth"), ("disp.png", "png_u16_div256")])
def test_guess_encoding(name, encoding):
    assert guess_encoding(name) == encoding


def test_guess_encoding_unknown_and_missing_file(tmp_path):
    with pytest.raises(InputError, match="unknown GT encoding"):
        guess_encoding("gt.exr")
    with pytest.raises(InputError, match="cannot read"):
        read_gt(tmp_path / "missing.png")


@pytest.mark.parametrize("encoding", ["png_u16_div256", "png_u8_div4", "pfm_float32", "npz_skimage", "npy_depth"])
@hsettings(max_examples=60, deadline=None)
@given(data=st.data())
def test_fuzz_decoders_raise_only_input_error(encoding, data):
    base = _samples()[encoding if encoding in _samples() else "png_u16_div256"]
    mode = data.draw(st.sampled_from(["random", "truncate", "flip"]))
    if mode == "random":
        blob = data.draw(st.binary(max_size=512))
    elif mode == "truncate":
        blob = base[: data.draw(st.integers(0, len(base)))]
    else:
        blob = bytearray(base)
        for _ in range(data.draw(st.integers(1, 8))):
            blob[data.draw(st.integers(0, len(blob) - 1))] = data.draw(st.integers(0, 255))
        blob = bytes(blob)
    try:
        gt = decode_gt(blob, encoding)
    except InputError:
        return
    assert gt.values.ndim == 2 and gt.values.dtype == np.float32 and np.isfinite(gt.values).all()


def test_encodings_are_listed():
    assert "png_u8_div<N>" in ENCODINGS and "pfm_float32" in ENCODINGS


# ----------------------------------------------------------------- discovery


def _write_pair(folder, size=(48, 64)):
    folder.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(0).integers(0, 255, (*size, 3), dtype=np.uint8)
    cv2.imwrite(str(folder / "left.png"), img)
    cv2.imwrite(str(folder / "right.png"), img)


MIDDLEBURY_CALIB = "cam0=[500 0 32; 0 500 24; 0 0 1]\ncam1=[500 0 34; 0 500 24; 0 0 1]\ndoffs=2\nbaseline=100\nwidth=64\nheight=48\n"


def test_folder_of_cases(tmp_path, caplog):
    disp = np.full((48, 64), 10.0, np.float32)
    _write_pair(tmp_path / "a_png")
    cv2.imwrite(str(tmp_path / "a_png" / "disp_gt.png"), np.round(disp * 256).astype(np.uint16))
    (tmp_path / "a_png" / "calib.txt").write_text(MIDDLEBURY_CALIB)
    _write_pair(tmp_path / "b_depth")
    np.save(tmp_path / "b_depth" / "depth_gt.npy", np.full((48, 64), 7.0, np.float32))
    _write_pair(tmp_path / "c_manifest")
    cv2.imwrite(str(tmp_path / "c_manifest" / "gt.pgm"), np.full((48, 64), 40, np.uint8))
    (tmp_path / "c_manifest" / "manifest.json").write_text(json.dumps({
        "ground_truth": {"format": "png_u8_div4"},
        "calibration": {"fx_px": 100.0, "baseline_m": 0.5},
        "files": {"left": {"file": "left.png"}, "right": {"file": "right.png"}, "gt": {"file": "gt.pgm"}}}))
    _write_pair(tmp_path / "d_no_gt")
    _write_pair(tmp_path / "e_no_calib")
    cv2.imwrite(str(tmp_path / "e_no_calib" / "disp_gt.png"), np.ones((48, 64), np.uint16))
    _write_pair(tmp_path / "f_bad_manifest")
    (tmp_path / "f_bad_manifest" / "manifest.json").write_text("{not json")
    (tmp_path / "not_a_case").mkdir()
    with caplog.at_level(logging.WARNING):
        ds = discover(tmp_path)
    assert ds.layout == "cases"
    assert [c.name for c in ds.cases] == ["a_png", "b_depth", "c_manifest"]
    assert [n for n, _ in ds.skipped] == ["d_no_gt", "e_no_calib", "f_bad_manifest"]
    for name in ("d_no_gt", "e_no_calib", "f_bad_manifest"):
        assert name in caplog.text
    depth_a, depth_b, depth_c = (load_gt_depth(c) for c in ds.cases)
    np.testing.assert_allclose(depth_a, 500 * 0.1 / (10 + 2), rtol=1e-6)  # fx * B / (d + doffs), B in mm in calib.txt
    np.testing.assert_allclose(depth_b, 7.0)
    np.testing.assert_allclose(depth_c, 100 * 0.5 / 10, rtol=1e-6)


def test_case_with_unknown_gt_encoding_fails_at_load(tmp_path):
    _write_pair(tmp_path / "x")
    (tmp_path / "x" / "gt.bin").write_bytes(b"\0" * 10)
    (tmp_path / "x" / "manifest.json").write_text(json.dumps({
        "ground_truth": {"format": "exr_half"}, "calibration": {"fx_px": 1.0, "baseline_m": 1.0},
        "files": {"gt": {"file": "gt.bin"}}}))
    (case,) = discover(tmp_path).cases
    with pytest.raises(InputError, match="unknown GT encoding"):
        load_gt_depth(case)


def test_no_usable_case_and_not_a_folder(tmp_path):
    _write_pair(tmp_path / "only_images")
    with pytest.raises(InputError, match="no usable evaluation case"):
        discover(tmp_path)
    with pytest.raises(InputError, match="not a folder"):
        discover(tmp_path / "missing")


def test_kitti_layout(tmp_path):
    for d in ("image_2", "image_3"):
        (tmp_path / d).mkdir()
    (tmp_path / "disp_occ_0").mkdir()
    (tmp_path / "calib_cam_to_cam").mkdir()
    img = np.zeros((40, 60, 3), np.uint8)
    for frame in ("000000", "000001"):
        cv2.imwrite(str(tmp_path / "image_2" / f"{frame}_10.png"), img)
        cv2.imwrite(str(tmp_path / "image_3" / f"{frame}_10.png"), img)
    cv2.imwrite(str(tmp_path / "disp_occ_0" / "000000_10.png"), np.full((40, 60), 20 * 256, np.uint16))
    (tmp_path / "calib_cam_to_cam" / "000000.txt").write_text(
        "P_rect_02: 700 0 30 0 0 700 20 0 0 0 1 0\nP_rect_03: 700 0 30 -350 0 700 20 0 0 0 1 0\n")
    ds = discover(tmp_path)
    assert ds.layout == "kitti" and [c.name for c in ds.cases] == ["000000_10"]
    assert [n for n, _ in ds.skipped] == ["000001_10"]
    np.testing.assert_allclose(load_gt_depth(ds.cases[0]), 700 * 0.5 / 20, rtol=1e-6)


def test_robotcar_layout(tmp_path):
    (tmp_path / "left").mkdir()
    (tmp_path / "right").mkdir()
    stamps = ["1418756715923425", "1418756716173391"]
    for s in stamps:
        cv2.imwrite(str(tmp_path / "left" / f"{s}.png"), np.zeros((60, 80, 3), np.uint8))
        cv2.imwrite(str(tmp_path / "right" / f"{s}.png"), np.zeros((60, 80, 3), np.uint8))
    (tmp_path / "2014-12-16-18-44-24_test.txt").write_text("".join(f"{s} 4\n" for s in stamps))
    np.save(tmp_path / "gt_depths.npy", np.stack([np.full((48, 80), 5.0), np.full((48, 80), 9.0)]).astype(np.float32))
    ds = discover(tmp_path)
    assert ds.layout == "robotcar" and [c.name for c in ds.cases] == stamps
    assert ds.cases[1].keep_rows == 0.8
    np.testing.assert_allclose(load_gt_depth(ds.cases[1]), 9.0)
    np.save(tmp_path / "gt_depths.npy", np.zeros((3, 48, 80), np.float32))
    with pytest.raises(InputError, match="3 GT depth maps but 2 frames"):
        discover(tmp_path)


def test_shared_stereo_cases(stereo_dir):
    ds = discover(stereo_dir)
    index = json.loads((stereo_dir / "index.json").read_text())["cases"]
    with_depth = {c["case"] for c in index if c["gt"] and c["calib"]}
    assert {c.name for c in ds.cases} == with_depth
    assert len(ds.cases) + len(ds.skipped) == len(index)
    for case in ds.cases:
        manifest = json.loads((stereo_dir / case.name / "manifest.json").read_text())
        lo, hi = manifest["ground_truth"]["implied_depth_range_m"]
        depth = load_gt_depth(case)
        valid = depth[depth > 0]
        assert valid.min() == pytest.approx(lo, rel=2e-3) and valid.max() == pytest.approx(hi, rel=2e-3)


def test_errors_are_package_errors():
    assert issubclass(InputError, DTDError)
