"""The authors' training losses (export.losses): parity with their recorded values, and analytic checks.

Our additions (export.standin_losses) are tested in test_standin_losses.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dtd_runtime.errors import InputError, UsageError
from export.losses import (
    UNITS,
    check_units,
    compute_losses,
    distance_regulariser,
    photometric_loss,
    reference_intrinsics,
    smoothness_loss,
    ssim_loss,
    unit_baseline_pose,
    warp_authors,
    warp_pixels,
)

REL_TOL = 1e-4  # issue 3: each term and the total to relative error <= 1e-4


@pytest.fixture(scope="module")
def ref(reference_dir):
    with np.load(reference_dir / "dtd_reference.npz") as z:
        return {k: z[k] for k in z.files if k.startswith(("train_", "input_"))}


@pytest.fixture(scope="module")
def ref_losses(ref):
    preds = [torch.from_numpy(ref[f"train_pred_disp_{i}"]) for i in range(4)]  # 4 x [1, 192, 320]
    out = compute_losses(preds, torch.from_numpy(ref["input_left_0"]), torch.from_numpy(ref["input_right_0"]),
                         torch.from_numpy(ref["train_nn_distance_fine"]), units="reference")
    return {k: v.detach().numpy() for k, v in out.items()}


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float64) - b) / np.abs(b)))


@pytest.mark.parametrize("i", range(4))
def test_photo_parity(ref, ref_losses, i):
    assert _rel(ref_losses["photo"][i], ref["train_loss_photo"][i]) <= REL_TOL


@pytest.mark.parametrize("i", range(4))
def test_smooth_parity(ref, ref_losses, i):
    assert _rel(ref_losses["smooth"][i], ref["train_loss_smooth"][i]) <= REL_TOL


def test_distance_and_total_parity(ref, ref_losses):
    assert _rel(ref_losses["distance"], ref["train_loss_distance"][0]) <= REL_TOL
    assert _rel(ref_losses["total"], ref["train_loss_total"][0]) <= REL_TOL
    weighted = ref["train_smooth_weight"] * ref["train_loss_smooth"]
    assert _rel(ref_losses["smooth_sum"], weighted.sum()) <= REL_TOL


def test_reference_camera_matches_recorded(ref):
    np.testing.assert_allclose(reference_intrinsics(192, 320).numpy(), ref["train_K"], rtol=1e-7)
    np.testing.assert_array_equal(unit_baseline_pose(1).numpy(), ref["train_pose"])
    k = reference_intrinsics(384, 640, batch=2)
    assert k.shape == (2, 3, 3)
    np.testing.assert_allclose(k[1].numpy(), ref["train_K"][0] * np.array([[2], [2], [1]]), rtol=1e-6)


def test_warped_right_parity(ref):
    warped = warp_authors(torch.from_numpy(ref["input_right_0"]), torch.from_numpy(ref["train_pred_disp_3"]),
                          torch.from_numpy(ref["train_K"]), torch.from_numpy(ref["train_pose"]))
    np.testing.assert_allclose(warped.numpy(), ref["train_warped_right_3"], atol=5e-4, rtol=0)


def test_predictions_of_shape_b1hw_give_the_same_losses(ref, ref_losses):
    """(B, 1, H, W) predictions (the model's) and (B, H, W) ones (the recording's) are the same loss."""
    preds = [torch.from_numpy(ref[f"train_pred_disp_{i}"]).unsqueeze(1) for i in range(4)]  # [1, 1, H, W]
    out = compute_losses(preds, torch.from_numpy(ref["input_left_0"]), torch.from_numpy(ref["input_right_0"]),
                         torch.from_numpy(ref["train_nn_distance_fine"]), units="reference")
    assert set(out) == set(ref_losses)
    for key, value in out.items():
        np.testing.assert_array_equal(value.detach().numpy(), ref_losses[key])


def _image(seed, b=1, c=3, h=24, w=32):
    return torch.from_numpy(np.random.default_rng(seed).random((b, c, h, w), dtype=np.float32))


@pytest.mark.parametrize("img", [_image(0), torch.full((2, 3, 10, 12), 0.3), torch.zeros(1, 3, 5, 5)])
def test_ssim_of_identical_images_is_zero_loss(img):
    assert float(ssim_loss(img, img).abs().max()) < 1e-6
    assert float(photometric_loss(img, img)) < 1e-6


def test_photometric_l1_part_on_flat_images():
    # flat images: SSIM numerator/denominator differ only in the means term
    a, b = torch.full((1, 3, 8, 8), 0.2), torch.full((1, 3, 8, 8), 0.6)
    ssim = 1 - (2 * 0.2 * 0.6 + 1e-4) / (0.2**2 + 0.6**2 + 1e-4)
    expected = 0.15 * 0.4 + 0.85 * ssim / 2
    # float32 E[x^2] - mu^2 leaves ~3e-8 of variance noise against C2 = 9e-4
    assert math.isclose(float(photometric_loss(a, b)), expected, rel_tol=2e-4)


@pytest.mark.parametrize("d", [0, 1, 3, 7])
def test_warp_pixels_integer_shift_reproduces_left(d):
    right = _image(1, b=2, h=16, w=40)
    left = torch.zeros_like(right)
    left[..., d:] = right[..., : right.shape[-1] - d]  # left(x) = right(x - d)
    out = warp_pixels(right, torch.full((2, 16, 40), float(d)))
    torch.testing.assert_close(out[..., d:], left[..., d:], atol=1e-5, rtol=0)
    # border padding: columns with x - d < 0 read column 0
    torch.testing.assert_close(out[..., :d], right[..., :1].expand_as(out[..., :d]), atol=1e-5, rtol=0)


def test_warp_pixels_per_pixel_and_fractional():
    h, w = 6, 30
    ramp = torch.arange(w, dtype=torch.float32).expand(1, 2, h, w).clone()  # I(x) = x
    disp = torch.linspace(0.25, 5.5, h * w).reshape(1, 1, h, w)
    out = warp_pixels(ramp, disp)
    xs = torch.arange(w, dtype=torch.float32)
    expected = (xs - disp[:, 0]).clamp(min=0)  # bilinear is exact on a ramp
    torch.testing.assert_close(out[:, 0], expected, atol=1e-4, rtol=0)


def test_warp_authors_half_pixel_quirk():
    # with disp ~ 0 the authors' warp samples column x * W / (W - 1) - 0.5 (border clamped)
    h, w = 8, 20
    ramp = torch.arange(w, dtype=torch.float32).expand(1, 1, h, w).clone()
    k = reference_intrinsics(h, w)
    out = warp_authors(ramp, torch.zeros(1, h, w), k, unit_baseline_pose(1))
    xs = torch.arange(w, dtype=torch.float32)
    expected = (xs * w / (w - 1) - 0.5).clamp(0, w - 1)
    torch.testing.assert_close(out[0, 0, h // 2], expected, atol=1e-3, rtol=0)


def test_warp_authors_shift_is_fx_times_disp_over_100():
    h, w = 8, 64
    ramp = torch.arange(w, dtype=torch.float32).expand(1, 1, h, w).clone()
    k = reference_intrinsics(h, w)
    fx = float(k[0, 0, 0])
    disp = 2.0
    out = warp_authors(ramp, torch.full((1, h, w), disp), k, unit_baseline_pose(1))
    xs = torch.arange(w, dtype=torch.float32)
    expected = ((xs - fx * disp / 100) * w / (w - 1) - 0.5).clamp(0, w - 1)
    torch.testing.assert_close(out[0, 0, h // 2], expected, atol=1e-3, rtol=0)


def test_distance_regulariser_safe_at_zero():
    p = torch.zeros(2, 10, requires_grad=True)
    loss = distance_regulariser(p)
    assert torch.isfinite(loss)
    assert math.isclose(float(loss.detach()), -math.log(1e-6), rel_tol=1e-6)
    loss.backward()
    assert torch.isfinite(p.grad).all()


@pytest.mark.parametrize("p", [0.5, 1.0, 0.02])
def test_distance_regulariser_values(p):
    expected = -((1 - p) ** 2) * math.log(p + 1e-6)
    assert math.isclose(float(distance_regulariser(torch.full((3, 7), p))), expected, rel_tol=1e-5, abs_tol=1e-7)
    g3 = -((1 - p) ** 3) * math.log(p + 1e-6)
    assert math.isclose(float(distance_regulariser(torch.full((4,), p), gamma=3)), g3, rel_tol=1e-5, abs_tol=1e-7)


@pytest.mark.parametrize("value", [0.0, 3.5, 100.0])
def test_smoothness_of_constant_disparity_is_zero(value):
    assert float(smoothness_loss(torch.full((2, 1, 9, 11), value), _image(2, b=2, h=9, w=11))) == 0.0


def test_smoothness_of_ramp_on_flat_image():
    h, w, a = 9, 11, 0.7
    disp = (a * torch.arange(w, dtype=torch.float32)).expand(1, h, w)  # [1, H, W], slope a in x
    # flat image: exp(-0) = 1, so the loss is the mean |d_x disp| = a (and d_y = 0)
    assert math.isclose(float(smoothness_loss(disp, torch.full((1, 3, h, w), 0.5))), a, rel_tol=1e-6)
    # an image edge of height e damps it by exp(-e) at that column
    img = torch.zeros(1, 3, h, w)
    img[..., 5:] = 1.0
    expected = a * ((w - 2) + math.exp(-1.0)) / (w - 1)
    assert math.isclose(float(smoothness_loss(disp, img)), expected, rel_tol=1e-6)


def test_pixels_units_zero_loss_at_true_disparity():
    right = _image(3, h=16, w=40)
    left = warp_pixels(right, torch.full((1, 16, 40), 4.0))
    preds = [torch.full((1, 1, 16, 40), 4.0)] * 4
    out = compute_losses(preds, left, right, None, units="pixels")
    assert float(out["total"]) < 1e-5 and float(out["distance"]) == 0.0
    wrong = compute_losses([torch.full((1, 1, 16, 40), 1.0)] * 4, left, right, None, units="pixels")
    assert float(wrong["photo_sum"]) > 0.1


def test_bad_arguments_raise_typed_errors():
    img = _image(4, h=8, w=8)
    preds = [torch.ones(1, 8, 8)] * 4
    with pytest.raises(UsageError, match="units"):
        compute_losses(preds, img, img, None, units="metres")
    with pytest.raises(UsageError, match="K and pose"):
        compute_losses(preds, img, img, None, units="pixels", K=reference_intrinsics(8, 8))
    with pytest.raises(InputError, match="3 predictions"):
        compute_losses(preds[:3], img, img, None)
    with pytest.raises(InputError, match="shape"):
        compute_losses([torch.ones(1, 2, 8, 8)] * 4, img, img, None)
    for units in UNITS:
        check_units(units)
    with pytest.raises(UsageError, match="'px'"):
        check_units("px")
