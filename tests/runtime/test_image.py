"""Image reading (limits before decoding, truncation, odd paths) and the output encoders."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from dtd_runtime.errors import InputError
from dtd_runtime.io.image import decode_image, header_size, pair_float_rgb, read_image, to_float_rgb, uint16_bits
from dtd_runtime.io.files import write_bytes_atomic
from dtd_runtime.io.outputs import colorize_disparity, encode_disparity_png16, encode_npy, encode_ply, point_cloud


def _png_header_only(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + chunk + struct.pack(">I", zlib.crc32(chunk))


def _write(path, img):
    ok, buf = cv2.imencode(path.suffix, img)
    assert ok
    buf.tofile(path)


RNG = np.random.default_rng(0)
IMAGES = {
    "gray.png": RNG.integers(0, 255, (40, 50), dtype=np.uint8),
    "rgb.png": RNG.integers(0, 255, (40, 50, 3), dtype=np.uint8),
    "rgba.png": RNG.integers(0, 255, (40, 50, 4), dtype=np.uint8),
    "gray16.png": RNG.integers(0, 65535, (40, 50), dtype=np.uint16),
    "rgb16.png": RNG.integers(0, 4095, (40, 50, 3), dtype=np.uint16),
    "img.bmp": RNG.integers(0, 255, (40, 50, 3), dtype=np.uint8),
    "img.pgm": RNG.integers(0, 255, (40, 50), dtype=np.uint8),
    "dir with space/ünïcødé 名前.png": RNG.integers(0, 255, (40, 50, 3), dtype=np.uint8),
}


@pytest.mark.parametrize("name", sorted(IMAGES))
def test_read_lossless_variants(tmp_path, name):
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    img = IMAGES[name]
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 and img.shape[2] == 3 else \
        cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA) if img.ndim == 3 else img
    _write(path, bgr)
    out = read_image(path)
    assert out.dtype == img.dtype
    np.testing.assert_array_equal(out, img)  # RGB order, like the input


def test_read_jpeg_and_header(tmp_path):
    img = RNG.integers(0, 255, (33, 47, 3), dtype=np.uint8)
    _write(tmp_path / "a.jpg", img)
    data = (tmp_path / "a.jpg").read_bytes()
    assert header_size(data) == ("JPEG", (47, 33))
    assert read_image(tmp_path / "a.jpg").shape == (33, 47, 3)


def _bad_file(tmp_path, kind):
    path = tmp_path / "bad.png"
    png = cv2.imencode(".png", RNG.integers(0, 255, (64, 64, 3), dtype=np.uint8))[1].tobytes()
    jpg = cv2.imencode(".jpg", RNG.integers(0, 255, (64, 64, 3), dtype=np.uint8))[1].tobytes()
    data = {
        "empty": b"",
        "text": b"hello, not an image\n",
        "truncated png": png[: len(png) // 2],
        "truncated png header": png[:20],
        "corrupt png": png[:40] + b"\0" * (len(png) - 52) + png[-12:],
        "truncated jpeg": jpg[: len(jpg) // 2],
        "huge png header": _png_header_only(100_000, 100_000),
        "huge bmp header": b"BM" + b"\0" * 16 + struct.pack("<ii", 100_000, 100_000) + b"\0" * 40,
        "huge pgm header": b"P5\n100000 100000\n255\n" + b"\0" * 10,
    }.get(kind)
    if kind == "missing":
        return path
    if kind == "folder":
        path.mkdir()
        return path
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("kind, match", [
    ("missing", "no such file"), ("folder", "not a file"), ("empty", "empty"), ("text", "not an image"),
    ("truncated png", "truncated"), ("truncated png header", "truncated"), ("corrupt png", "corrupt"),
    ("truncated jpeg", "truncated"), ("huge png header", "100000x100000"), ("huge bmp header", "100000x100000"),
    ("huge pgm header", "100000x100000"),
])
def test_bad_image_files(tmp_path, kind, match):
    with pytest.raises(InputError, match=match) as info:
        read_image(_bad_file(tmp_path, kind))
    assert "\n" not in str(info.value)


def test_max_pixels_is_configurable():
    data = cv2.imencode(".png", np.zeros((100, 100), np.uint8))[1].tobytes()
    assert decode_image(data, max_pixels=10_000).shape == (100, 100)
    with pytest.raises(InputError, match="exceeds the limit of 9999"):
        decode_image(data, max_pixels=9_999)


@pytest.mark.parametrize("peak, bits", [(0, 8), (255, 8), (256, 10), (1023, 10), (4095, 12), (16383, 14), (65535, 16)])
def test_uint16_bit_range(peak, bits):
    img = np.array([[peak]], np.uint16)
    assert uint16_bits(img) == bits
    assert to_float_rgb(img[:, :, None]).max() == pytest.approx(peak / (2 ** bits - 1))


@pytest.mark.parametrize("bits, expected_bits", [(None, 12), (16, 16)])
def test_a_uint16_pair_shares_one_bit_depth(bits, expected_bits):
    """The darker image of a 12-bit pair is normalised by the pair's depth, not by its own (8 here)."""
    left = np.full((4, 5), 4000, np.uint16)
    right = np.full((4, 5), 200, np.uint16)
    left_f, right_f = pair_float_rgb(left[:, :, None], right[:, :, None], bits=bits)
    scale = 2 ** expected_bits - 1
    assert left_f.shape == right_f.shape == (4, 5, 3) and left_f.dtype == np.float32
    np.testing.assert_allclose(left_f, 4000 / scale, rtol=1e-6)
    np.testing.assert_allclose(right_f, 200 / scale, rtol=1e-6)
    assert to_float_rgb(right[:, :, None]).max() == pytest.approx(200 / 255)  # alone: its own 8 bits


def test_png16_kitti_convention():
    disp = np.array([[0.0, 1.0, 10.5], [300.0, np.nan, -2.0]], np.float32)
    mask = np.array([[True, True, False], [True, True, True]])
    out = cv2.imdecode(np.frombuffer(encode_disparity_png16(disp, mask), np.uint8), cv2.IMREAD_UNCHANGED)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, [[0, 256, 0], [65535, 0, 0]])  # 300 px clips at 65535


def test_preview_near_is_bright():
    disp = np.tile(np.linspace(1, 50, 64, dtype=np.float32), (8, 1))
    mask = np.ones_like(disp, bool)
    mask[:, :4] = False
    img = colorize_disparity(disp, mask)
    lum = img.astype(float).sum(axis=2)
    assert img.dtype == np.uint8 and img.shape == (8, 64, 3)
    assert lum[0, -1] > lum[0, 10] and not img[:, :4].any()


@pytest.mark.parametrize("binary", [True, False])
def test_ply(binary):
    depth = np.zeros((4, 5), np.float32)
    depth[1, 2], depth[3, 4] = 2.0, 4.0
    pts, rgb = point_cloud(depth, 100.0, 2.0, 1.0, np.ones((4, 5, 3), np.float32))
    np.testing.assert_allclose(pts, [[0, 0, 2], [0.08, 0.08, 4]], atol=1e-6)
    data = encode_ply(pts, rgb, binary=binary)
    head, body = data.split(b"end_header\n")
    assert b"element vertex 2" in head
    if binary:
        rec = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
        np.testing.assert_allclose(rec["z"], [2, 4])
        assert (rec["r"] == 255).all()
    else:
        rows = body.decode().split("\n")
        assert rows[1].split() == ["0.08", "0.08", "4", "255", "255", "255"]


def test_npy_round_trip(tmp_path):
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    write_bytes_atomic(tmp_path / "a b.npy", encode_npy(arr))
    np.testing.assert_array_equal(np.load(tmp_path / "a b.npy"), arr)
