"""Datasets (folder pairs, RobotCar with its Bayer frames) and the synthetic stereo generator."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dtd_runtime.errors import CalibrationError, InputError, UsageError
from export.data import (
    GBRG_TO_RGB,
    FolderPairs,
    RobotCarStereo,
    demosaic_gbrg,
    load_distortion_lut,
    read_split,
)
from export.losses import compute_losses, warp_pixels
from export.synthetic import SyntheticStereo, render_pair
from tests.fixtures import SPLITS, require_fixture



def mosaic_gbrg(rgb: np.ndarray) -> np.ndarray:
    """RGB (H, W, 3) -> GBRG Bayer (H, W): row 0 is G B G B ..., row 1 is R G R G ..."""
    raw = np.empty(rgb.shape[:2], rgb.dtype)
    raw[0::2, 0::2] = rgb[0::2, 0::2, 1]
    raw[0::2, 1::2] = rgb[0::2, 1::2, 2]
    raw[1::2, 0::2] = rgb[1::2, 0::2, 0]
    raw[1::2, 1::2] = rgb[1::2, 1::2, 1]
    return raw


def patch_image(rows=4, cols=5, patch=16, dtype=np.uint8, seed=0):
    """Flat colour patches: the image (H, W, 3) and the colour table (rows, cols, 3)."""
    top = np.iinfo(dtype).max
    colours = np.random.default_rng(seed).integers(0, top + 1, (rows, cols, 3)).astype(dtype)
    return np.repeat(np.repeat(colours, patch, 0), patch, 1), colours


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_demosaic_gbrg_recovers_flat_colours(dtype):
    img, colours = patch_image(dtype=dtype)
    out = demosaic_gbrg(mosaic_gbrg(img))
    assert out.shape == img.shape and out.dtype == dtype
    # compare the patch interiors (3 px from each patch edge)
    interior = out.reshape(4, 16, 5, 16, 3)[:, 3:-3, :, 3:-3]  # [rows, 10, cols, 10, 3]
    expected = np.broadcast_to(colours[:, None, :, None], interior.shape)
    np.testing.assert_allclose(interior.astype(np.int64), expected.astype(np.int64), atol=1)


def test_opencv_bayer_naming_is_offset():
    # the name that looks right for GBRG swaps red and blue: the offset the constant documents
    img, _ = patch_image()
    naive = cv2.cvtColor(mosaic_gbrg(img), cv2.COLOR_BayerGB2RGB)
    assert GBRG_TO_RGB != cv2.COLOR_BayerGB2RGB
    np.testing.assert_allclose(naive[20:28, 20:28, ::-1].astype(int), img[20:28, 20:28].astype(int), atol=1)


def test_demosaic_rejects_colour_input():
    with pytest.raises(InputError, match="one channel"):
        demosaic_gbrg(np.zeros((4, 4, 3), np.uint8))


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _flat(h, w, colour):
    return np.broadcast_to(np.array(colour, np.uint8), (h, w, 3)).copy()


@pytest.fixture()
def folder(tmp_path):
    red, blue = _flat(20, 30, (255, 0, 0)), _flat(20, 30, (0, 0, 255))
    for name in ("a.png", "b.png"):
        _write_rgb(tmp_path / "left" / name, red)
        _write_rgb(tmp_path / "right" / name, blue)
    _write_rgb(tmp_path / "left" / "c.png", red)  # no right frame
    _write_rgb(tmp_path / "right" / "f.png", blue)  # no left frame
    _write_rgb(tmp_path / "left" / "d.png", red)
    (tmp_path / "right" / "d.png").write_bytes(b"not an image at all")  # unreadable
    _write_rgb(tmp_path / "left" / "e.png", red)
    _write_rgb(tmp_path / "right" / "e.png", _flat(20, 31, (0, 0, 255)))  # wrong size
    return tmp_path


def test_folder_pairs_reports_and_skips_bad_entries(folder, caplog):
    with caplog.at_level(logging.WARNING, logger="export.data"):
        ds = FolderPairs(folder, size=(8, 12))
    assert len(ds) == 2 and [p[0] for p in ds.pairs] == ["a", "b"]
    assert ds.summary() == {"total": 6, "kept": 2, "skipped": 4,
                            "by_reason": {"missing right frame": 1, "missing left frame": 1,
                                          "unreadable": 1, "wrong size": 1}}
    text = caplog.text
    for path in ("right/c.png", "left/f.png", "right/d.png", "right/e.png"):
        assert str(folder / path) in text
    assert "kept 2 of 6 pairs" in text
    item = ds[0]
    assert item["name"] == "a" and item["left"].shape == (3, 8, 12) and item["left"].dtype == torch.float32
    # RGB order, [0, 1], no normalisation
    torch.testing.assert_close(item["left"][:, 4, 6], torch.tensor([1.0, 0.0, 0.0]))
    torch.testing.assert_close(item["right"][:, 4, 6], torch.tensor([0.0, 0.0, 1.0]))


def test_folder_pairs_expected_size_and_keep_top(folder):
    with pytest.raises(InputError, match="no usable stereo pairs"):
        FolderPairs(folder, image_size=(10, 10))
    ds = FolderPairs(folder, size=None, image_size=(20, 30), keep_top=0.5)
    assert ds[1]["right"].shape == (3, 10, 30)


def test_folder_pairs_truncated_png_full_check_and_load_time(folder, caplog):
    data = (folder / "left" / "a.png").read_bytes()
    (folder / "left" / "a.png").write_bytes(data[:40])  # valid header, no image data
    assert len(FolderPairs(folder, check="full")) == 1
    ds = FolderPairs(folder)  # header check passes it ...
    assert len(ds) == 2
    with caplog.at_level(logging.WARNING, logger="export.data"):
        item = ds[0]  # ... and loading reports it and moves on to the next pair
    assert item["name"] == "b"
    assert str(folder / "left" / "a.png") in caplog.text and ds.summary()["skipped"] == 5
    assert [it["name"] for it in ds] == ["b", "b"]  # iteration ends: out-of-range is an IndexError
    assert ds.summary()["skipped"] == 5 and ds.summary()["kept"] == 1  # reported once


def test_folder_pairs_bad_root(tmp_path):
    with pytest.raises(InputError, match="left/ and right/"):
        FolderPairs(tmp_path)
    with pytest.raises(UsageError):
        FolderPairs(tmp_path, check="quick")


RAW = (40, 64)


def _robotcar(tmp_path, colour=(200, 90, 30)):
    """A tiny RobotCar layout; returns (root, split file)."""
    stereo = tmp_path / "trav" / "stereo"
    raw = mosaic_gbrg(_flat(*RAW, colour))
    for side in ("left", "right"):
        (stereo / side).mkdir(parents=True)
        for t in (1000, 1001, 1004):
            cv2.imwrite(str(stereo / side / f"{t:010d}.png"), raw)
    cv2.imwrite(str(stereo / "left" / f"{1002:010d}.png"), raw)  # 1002: right frame missing
    cv2.imwrite(str(stereo / "left" / f"{1003:010d}.png"), raw)
    cv2.imwrite(str(stereo / "right" / f"{1003:010d}.png"), _flat(*RAW, colour))  # 1003: demosaiced, not raw
    cv2.imwrite(str(stereo / "left" / f"{1005:010d}.png"), raw[:20])  # 1005: wrong size
    cv2.imwrite(str(stereo / "right" / f"{1005:010d}.png"), raw[:20])
    split = tmp_path / "split.txt"
    split.write_text("".join(f"{t - 1} {t} {t + 1}\n" for t in range(1000, 1006)))
    return tmp_path / "trav", split


def test_robotcar_demosaic_crop_resize_and_skips(tmp_path, caplog):
    root, split = _robotcar(tmp_path)
    with caplog.at_level(logging.WARNING, logger="export.data"):
        ds = RobotCarStereo(root, split, size=(8, 16), raw_size=RAW, keep_rows=32)
    assert [p[0] for p in ds.pairs] == ["0000001000", "0000001001", "0000001004"]
    assert ds.summary()["by_reason"] == {"missing right frame": 1, "not a raw Bayer frame": 1, "wrong size": 1}
    assert f"{1002:010d}.png" in caplog.text and f"{1003:010d}.png" in caplog.text
    item = ds[0]
    assert item["left"].shape == (3, 8, 16) and item["K"].shape == (3, 3)
    np.testing.assert_allclose(item["left"][:, 2:-2, 2:-2].mean((1, 2)).numpy(), np.array([200, 90, 30]) / 255,
                               atol=2 / 255)


def test_robotcar_undistort_lut_orientation(tmp_path):
    root, split = _robotcar(tmp_path)
    rng = np.random.default_rng(0)
    textured = mosaic_gbrg(rng.integers(0, 256, (*RAW, 3)).astype(np.uint8))
    for side in ("left", "right"):
        cv2.imwrite(str(root / "stereo" / side / f"{1000:010d}.png"), textured)
    ys, xs = np.mgrid[0 : RAW[0], 0 : RAW[1]].astype(np.float64)
    models = tmp_path / "models"
    models.mkdir()
    for side in ("left", "right"):  # undistorted (y, x) samples distorted (y + 1, x + 2)
        np.stack([xs + 2, ys + 1]).tofile(models / f"stereo_wide_{side}_distortion_lut.bin")
    kw = dict(size=(32, RAW[1]), raw_size=RAW, keep_rows=32)
    plain = RobotCarStereo(root, split, **kw)[0]["left"]
    undist = RobotCarStereo(root, split, undistort=True, models_dir=models, **kw)[0]["left"]
    torch.testing.assert_close(undist[:, :-1, :-2], plain[:, 1:, 2:])
    with pytest.raises(CalibrationError, match="2 x 10 x 10"):
        load_distortion_lut(models / "stereo_wide_left_distortion_lut.bin", (10, 10))
    with pytest.raises(CalibrationError, match="not found"):
        RobotCarStereo(root, split, undistort=True, models_dir=tmp_path, **kw)
    with pytest.raises(UsageError, match="models_dir"):
        RobotCarStereo(root, split, undistort=True, **kw)


def test_read_split_columns(tmp_path):
    (tmp_path / "t.txt").write_text("5 4\n7 5\n")
    assert read_split(tmp_path / "t.txt") == [5, 7]
    (tmp_path / "bad.txt").write_text("5 x\n")
    with pytest.raises(InputError, match="bad.txt"):
        read_split(tmp_path / "bad.txt")


def test_read_authors_split_files():
    require_fixture(SPLITS, "RobotCar split files")
    train_rows = (SPLITS / "2014-12-16-18-44-24_train.txt").read_text().split()
    test_rows = (SPLITS / "2014-12-16-18-44-24_test.txt").read_text().split()
    train = read_split(SPLITS / "2014-12-16-18-44-24_train.txt")
    test = read_split(SPLITS / "2014-12-16-18-44-24_test.txt")
    # 19,613 rows (the README's 19,612 counts newlines; the last row has none), 709 test rows
    assert train == [int(t) for t in train_rows[1::3]] and len(train) > 19000
    assert test == [int(t) for t in test_rows[0::2]] and len(test) == 709


def _interior(pair):
    """Left pixels whose right-view bilinear neighbours see the same layer (no edge mixing)."""
    h, w = pair.disp.shape
    y, x = np.mgrid[0:h, 0:w]
    x0 = np.clip(np.floor(x - pair.disp).astype(int), 0, w - 1)
    x1 = np.clip(x0 + 1, 0, w - 1)
    same = (pair.labels_right[y, x0] == pair.labels) & (pair.labels_right[y, x1] == pair.labels)
    return pair.valid & same


@pytest.mark.parametrize("seed,h,w,max_disp", [(0, 192, 320, 24.0), (1, 192, 320, 24.0), (7, 96, 160, 12.0)])
def test_synthetic_gt_disparity_is_consistent(seed, h, w, max_disp):
    pair = render_pair(h, w, seed=seed, min_disp=2.0, max_disp=max_disp)
    assert pair.left.shape == pair.right.shape == (3, h, w) and pair.left.dtype == np.float32
    assert 0 <= pair.left.min() and pair.left.max() <= 1
    assert 2.0 <= pair.disp.min() and pair.disp.max() <= max_disp
    assert pair.valid.mean() > 0.75
    assert (pair.left.std((1, 2)) > 0.08).all()  # strongly textured
    warped = warp_pixels(torch.from_numpy(pair.right)[None], torch.from_numpy(pair.disp)[None])[0].numpy()
    err = np.abs(warped - pair.left).mean(0)  # [H, W]
    m = _interior(pair)
    assert m.mean() > 0.7
    assert err[m].mean() < 0.02 and err[m].max() < 0.12  # bilinear resampling of the texture only
    # a wrong disparity (off by 3 px) does not reproduce the left image
    wrong = warp_pixels(torch.from_numpy(pair.right)[None], torch.from_numpy(pair.disp + 3)[None])[0].numpy()
    assert np.abs(wrong - pair.left).mean(0)[m].mean() > 5 * err[m].mean()


def test_synthetic_pixel_loss_lowest_at_gt():
    item = SyntheticStereo(1, 96, 160, seed=3, max_disp=12.0)[0]
    left, right, disp = item["left"][None], item["right"][None], item["disp"][None]
    loss = lambda d: float(compute_losses([d] * 4, left, right, None, units="pixels")["photo_sum"])  # noqa: E731
    assert loss(disp) < 0.6 * loss(torch.zeros_like(disp)) and loss(disp) < loss(disp + 2)


def test_synthetic_deterministic_by_seed():
    a, b, c = render_pair(64, 96, seed=5, max_disp=10), render_pair(64, 96, seed=5, max_disp=10), \
        render_pair(64, 96, seed=6, max_disp=10)
    for field in ("left", "right", "disp", "valid"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.disp, c.disp)
    ds = SyntheticStereo(4, 64, 96, seed=2, max_disp=10)
    later = ds[3]
    again = SyntheticStereo(4, 64, 96, seed=2, max_disp=10)[3]  # order of access does not matter
    assert later["name"] == again["name"] == "synthetic_2_000003"
    for key in ("left", "right", "disp", "valid"):
        assert torch.equal(later[key], again[key])
    assert later["disp"].shape == (1, 64, 96) and later["valid"].dtype == torch.bool
    assert not torch.equal(ds[0]["left"], ds[1]["left"])
    assert not torch.equal(later["left"], SyntheticStereo(4, 64, 96, seed=3, max_disp=10)[3]["left"])
    cached = SyntheticStereo(4, 64, 96, seed=2, max_disp=10, cache=True)
    assert torch.equal(cached[3]["disp"], later["disp"]) and cached[3]["left"] is cached[3]["left"]


@pytest.mark.parametrize("kwargs", [dict(max_disp=200.0), dict(min_disp=5.0, max_disp=4.0), dict(height=4)])
def test_synthetic_bad_arguments(kwargs):
    with pytest.raises(UsageError):
        SyntheticStereo(2, **{"height": 64, "width": 96, **kwargs})
    with pytest.raises(IndexError):
        SyntheticStereo(2, 64, 96)[2]
