"""Disparity <-> depth round trips and resize scaling, checked analytically."""

from __future__ import annotations

import numpy as np
import pytest

from dtd_runtime.errors import CalibrationError, InputError
from dtd_runtime.geometry import disparity_scale, disparity_to_depth, depth_to_disparity, resize_disparity


@pytest.mark.parametrize("f, b, doffs", [(720.0, 0.54, 0.0), (994.978, 0.193001, 31.086), (983.044, 0.239983, 0.0)])
def test_round_trip(f, b, doffs):
    disp = np.linspace(0.5, 200, 1000, dtype=np.float32).reshape(20, 50)
    depth = disparity_to_depth(disp, f, b, doffs)
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth, f * b / (disp.astype(np.float64) + doffs), rtol=1e-6)
    np.testing.assert_allclose(depth_to_disparity(depth, f, b, doffs), disp, rtol=1e-5, atol=1e-4)


def test_known_values():
    # KITTI-like: 721.5 px * 0.54 m / 38.96 px = 10 m
    assert disparity_to_depth(np.array([38.961]), 721.5, 0.54)[0] == pytest.approx(10.0, rel=1e-4)
    # Middlebury: Z = f * B / (d + doffs)
    assert disparity_to_depth(np.array([40.0]), 999.421, 0.193001, 32.778)[0] == pytest.approx(
        999.421 * 0.193001 / 72.778, rel=1e-6)


def test_invalid_disparities_give_zero_without_division():
    disp = np.array([0.0, -1.0, 1e-9, np.nan, np.inf, -np.inf, 2.0], np.float32)
    with np.errstate(all="raise"):
        depth = disparity_to_depth(disp, 500.0, 0.1)
    np.testing.assert_array_equal(depth[:6], 0)
    assert depth[6] == pytest.approx(25.0)
    with np.errstate(all="raise"):
        back = depth_to_disparity(np.array([0.0, -3.0, np.nan, np.inf, 25.0]), 500.0, 0.1)
    np.testing.assert_allclose(back, [0, 0, 0, 0, 2.0])


@pytest.mark.parametrize("f, b", [(0, 0.1), (-5, 0.1), (np.nan, 0.1), (np.inf, 0.1), (500, 0), (500, -0.2), (500, np.nan)])
def test_bad_rig(f, b):
    with pytest.raises(CalibrationError, match="focal length|baseline"):
        disparity_to_depth(np.ones((2, 2)), f, b)


@pytest.mark.parametrize("w0, w1", [(1280, 640), (741, 320), (320, 741), (100, 100)])
def test_disparity_scale(w0, w1):
    # a disparity measured on the image resized from w0 to w1 is multiplied by w0 / w1
    assert disparity_scale(w1, w0) == pytest.approx(w0 / w1)
    with pytest.raises(InputError):
        disparity_scale(0, w0)


@pytest.mark.parametrize("src, dst", [((32, 64), (128, 256)), ((64, 128), (40, 50)), ((30, 40), (30, 40))])
def test_resize_disparity_constant_and_mask(src, dst):
    h, w = src
    disp = np.full((h, w), 7.0, np.float32)
    valid = np.ones((h, w), bool)
    valid[:, : w // 4] = False
    disp[~valid] = 1000.0  # garbage under invalid pixels must not leak
    out, m = resize_disparity(disp, valid, (dst[1], dst[0]))
    assert out.shape == dst and m.shape == dst and out.dtype == np.float32
    np.testing.assert_allclose(out[m], 7.0 * dst[1] / w, rtol=1e-5)
    assert not out[~m].any()
    assert 0.6 < m.mean() < 0.9


def test_resize_disparity_linear_ramp():
    # doubling the width: new pixel x' samples old x = (x' + 0.5) / 2 - 0.5, and values double
    h, w = 40, 80
    x = np.arange(w, dtype=np.float32)
    disp = np.tile(0.25 * x + 3.0, (h, 1))
    out, m = resize_disparity(disp, np.ones_like(disp, bool), (2 * w, h))
    xs = (np.arange(2 * w) + 0.5) / 2 - 0.5
    expect = 2 * (0.25 * np.clip(xs, 0, w - 1) + 3.0)
    np.testing.assert_allclose(out[5], expect, rtol=1e-5)
    assert m.all()
