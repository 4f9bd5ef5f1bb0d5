"""SGM backend: parameters, a shifted-texture pair with known disparity, real pairs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dtd_runtime.errors import InputError
from dtd_runtime.sgm import SGMParams, sgm_disparity


def _shifted_pair(shift: int, h: int = 120, w: int = 320, seed: int = 0):
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((h, w + shift)).astype(np.float32), (0, 0), 1.0)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    left = np.repeat(tex[:, :w, None], 3, axis=2)  # left pixel x sees texture at x
    right = np.repeat(tex[:, shift:, None], 3, axis=2)  # right pixel x - shift sees texture at x
    return left, right


def test_defaults_are_8_path_sgm():
    p = SGMParams()
    assert p.mode == cv2.STEREO_SGBM_MODE_HH
    assert (p.p1, p.p2) == (8 * p.block_size ** 2, 32 * p.block_size ** 2)


@pytest.mark.parametrize("shift", [7, 23, 40])
def test_constant_shift_recovered(shift):
    left, right = _shifted_pair(shift)
    params = SGMParams(num_disparities=64)
    disp, mask = sgm_disparity(left, right, params)
    assert disp.dtype == np.float32 and mask.dtype == bool and disp.shape == left.shape[:2]
    inner = mask[10:-10, params.min_width:-10]
    assert inner.mean() > 0.95
    np.testing.assert_allclose(np.median(disp[10:-10, params.min_width:-10][inner]), shift, atol=0.1)
    assert not disp[~mask].any()
    assert not mask[:, :params.num_disparities].any()  # no match possible left of the search range


@pytest.mark.parametrize("kwargs", [dict(num_disparities=0), dict(num_disparities=40), dict(block_size=4),
                                    dict(block_size=0)])
def test_bad_params(kwargs):
    with pytest.raises(InputError):
        SGMParams(**kwargs)


def test_too_narrow():
    left, right = _shifted_pair(5, w=100)
    with pytest.raises(InputError, match="too small for SGM"):
        sgm_disparity(left, right, SGMParams(num_disparities=128))


def test_motorcycle_accuracy():
    skdata = pytest.importorskip("skimage.data")
    left, right, gt = skdata.stereo_motorcycle()
    disp, mask = sgm_disparity(left.astype(np.float32) / 255, right.astype(np.float32) / 255, SGMParams(num_disparities=80))
    both = mask & np.isfinite(gt)
    err = np.abs(disp - gt)[both]
    assert both.sum() / np.isfinite(gt).sum() > 0.75
    assert err.mean() < 1.5 and (err > 3).mean() < 0.08


@pytest.mark.parametrize("case, max_epe, max_bad3", [("kitti2015_000046_10", 1.0, 0.04),
                                                     ("middlebury2014Q_motorcycle", 1.6, 0.08)])
def test_real_pairs_with_gt(stereo_dir, case, max_epe, max_bad3):
    import json

    from dtd_runtime.io.gt import read_gt
    from dtd_runtime.io.image import read_image
    from dtd_runtime.stereo import StereoDepth

    folder = stereo_dir / case
    manifest = json.loads((folder / "manifest.json").read_text())
    gt = read_gt(folder / manifest["files"]["gt"]["file"], manifest["ground_truth"]["format"]).values
    res = StereoDepth(backend="sgm").predict(read_image(folder / "left.png"), read_image(folder / "right.png"))
    both = res.mask & (gt > 0)
    err = np.abs(res.disparity - gt)[both]
    assert both.sum() > 0.6 * (gt > 0).sum()
    assert err.mean() < max_epe and (err > 3).mean() < max_bad3
