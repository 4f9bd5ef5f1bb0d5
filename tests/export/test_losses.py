"""Training losses: parity with the authors' recorded values, and analytic checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dtd_runtime.errors import InputError, UsageError
from export.losses import (
    DTDLoss,
    block_match_cost,
    compute_losses,
    distance_regulariser,
    match_photometric_loss,
    match_teacher_loss,
    photometric_loss,
    pyramid_photometric_loss,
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


def test_module_form_matches_function(ref, ref_losses):
    preds = [torch.from_numpy(ref[f"train_pred_disp_{i}"]).unsqueeze(1) for i in range(4)]  # [1, 1, H, W]
    out = DTDLoss()(preds, torch.from_numpy(ref["input_left_0"]), torch.from_numpy(ref["input_right_0"]),
                    torch.from_numpy(ref["train_nn_distance_fine"]))
    np.testing.assert_allclose(out["total"].detach().numpy(), ref_losses["total"], rtol=1e-6)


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
    with pytest.raises(UsageError):
        DTDLoss(units="px")


@pytest.mark.parametrize("beta_coarse", [0.5, 2.0])
def test_coarse_distance_term_adds_the_regulariser_of_the_coarse_distances(beta_coarse):
    right = _image(5, h=16, w=40)
    left = warp_pixels(right, torch.full((1, 16, 40), 3.0))
    preds = [torch.full((1, 1, 16, 40), 2.0)] * 4
    fine = torch.rand(1, 40, generator=torch.Generator().manual_seed(0))
    coarse = torch.tensor([[0.0, 0.1, 0.5, 1.0]])
    base = compute_losses(preds, left, right, fine, units="pixels")
    out = compute_losses(preds, left, right, fine, units="pixels", nn_distance_coarse=coarse, beta_coarse=beta_coarse)
    # hand-computed: -mean((1 - p)^2 * log(p + 1e-6)) over the four coarse distances
    expected = -sum((1 - p) ** 2 * math.log(p + 1e-6) for p in (0.0, 0.1, 0.5, 1.0)) / 4
    assert math.isclose(float(out["distance_coarse"]), expected, rel_tol=1e-6)
    assert math.isclose(float(out["total"]), float(base["total"]) + beta_coarse * expected, rel_tol=1e-6)
    for key in ("photo_sum", "smooth_sum", "distance"):
        assert torch.equal(out[key], base[key])
    module = DTDLoss(units="pixels", beta_coarse=beta_coarse)(preds, left, right, fine, nn_distance_coarse=coarse)
    assert torch.equal(module["total"], out["total"]) and f"beta_coarse={beta_coarse}" in repr(DTDLoss(beta_coarse=beta_coarse))


def test_coarse_distance_term_is_off_by_default_and_checked():
    img = _image(6, h=8, w=8)
    preds = [torch.ones(1, 8, 8)] * 4
    coarse = torch.full((1, 4), 0.05)
    default = compute_losses(preds, img, img, None, units="pixels", nn_distance_coarse=coarse)
    assert "distance_coarse" not in default  # the authors' loss: the coarse distances are not regularised
    assert torch.equal(default["total"], compute_losses(preds, img, img, None, units="pixels")["total"])
    with pytest.raises(UsageError, match="nn_distance_coarse"):
        compute_losses(preds, img, img, None, units="pixels", beta_coarse=1.0)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(UsageError, match="beta_coarse"):
            compute_losses(preds, img, img, None, units="pixels", nn_distance_coarse=coarse, beta_coarse=bad)
        with pytest.raises(UsageError, match="beta_coarse"):
            DTDLoss(units="pixels", beta_coarse=bad)
    with pytest.raises(UsageError, match="nn_distance_coarse"):
        DTDLoss(units="pixels", beta_coarse=1.0)(preds, img, img, None)


def _two_scale_texture(seed: int, h: int, w: int) -> torch.Tensor:
    """Half fine noise, half noise of 8-px cells (bilinear, smoothed): (1, 3, h, w) in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    fine = torch.rand(1, 3, h, w, generator=g)
    cells = torch.rand(1, 3, h // 8, w // 8, generator=g)
    coarse = torch.nn.functional.avg_pool2d(torch.nn.functional.interpolate(cells, scale_factor=8, mode="bilinear"),
                                            5, 1, 2)
    return 0.5 * fine + 0.5 * coarse


@pytest.mark.parametrize("factor", [2, 4])
def test_pyramid_term_is_the_photometric_loss_of_block_means(factor):
    g = torch.Generator().manual_seed(factor)
    left, right = torch.rand(2, 3, 16, 24, generator=g), torch.rand(2, 3, 16, 24, generator=g)
    disp = torch.rand(2, 1, 16, 24, generator=g) * 6  # pixels of the full image
    # by hand: block means with numpy, disparity in pixels of the small image
    def blocks(t):
        a = t.numpy()
        b, c, h, w = a.shape
        return torch.from_numpy(a.reshape(b, c, h // factor, factor, w // factor, factor).mean((3, 5)))
    expected = photometric_loss(blocks(left), warp_pixels(blocks(right), blocks(disp) / factor))
    assert math.isclose(float(pyramid_photometric_loss(left, right, disp, factor)), float(expected), rel_tol=1e-5)
    assert torch.equal(pyramid_photometric_loss(left, right, disp, 1), photometric_loss(left, warp_pixels(right, disp)))


def test_pyramid_term_has_the_wider_basin():
    """Truth 12 px: at full resolution the loss is not monotone on the way up from 2 px (the
    fine texture decorrelates within a pixel or two), at 1/4 it falls all the way to the truth."""
    h, w = 32, 96
    tex = _two_scale_texture(3, h, w + 40)
    right = tex[..., 20:20 + w].contiguous()
    left = warp_pixels(right, torch.full((1, h, w), 12.0))

    def curve(factor):
        return [float(pyramid_photometric_loss(left, right, torch.full((1, 1, h, w), float(d)), factor))
                for d in range(2, 13, 2)]

    full, quarter = curve(1), curve(4)
    assert any(b > a for a, b in zip(full[:-1], full[1:]))  # full resolution: a local minimum on the way
    assert all(b < a for a, b in zip(quarter[:-1], quarter[1:]))  # 1/4: downhill to the truth
    assert quarter[-1] < 0.05 and full[-1] < 1e-6


def test_pyramid_terms_add_to_the_total_and_are_checked():
    right = _image(7, h=16, w=32)
    left = warp_pixels(right, torch.full((1, 16, 32), 4.0))
    preds = [torch.full((1, 1, 16, 32), v) for v in (1.0, 2.0, 3.0, 4.0)]
    fine = torch.rand(1, 32, generator=torch.Generator().manual_seed(1))
    base = compute_losses(preds, left, right, fine, units="pixels")
    assert "photo_pyramid" not in base  # the authors' loss by default
    out = compute_losses(preds, left, right, fine, units="pixels", pyramid=(2, 4), beta_pyramid=0.5)
    table = torch.tensor([[float(pyramid_photometric_loss(left, right, p, s)) for s in (2, 4)] for p in preds])
    assert out["photo_pyramid"].shape == (4, 2)
    assert torch.allclose(out["photo_pyramid"], table, rtol=1e-6)
    assert math.isclose(float(out["total"]), float(base["total"]) + 0.5 * float(table.sum()), rel_tol=1e-6)
    for key in ("photo_sum", "smooth_sum", "distance"):
        assert torch.equal(out[key], base[key])
    module = DTDLoss(units="pixels", pyramid=(2, 4), beta_pyramid=0.5)(preds, left, right, fine)
    assert torch.equal(module["total"], out["total"])
    for bad, match in (((1,), "integers >= 2"), ((2, 2), "differ"), ((2.0,), "integers >= 2")):
        with pytest.raises(UsageError, match=match):
            compute_losses(preds, left, right, fine, units="pixels", pyramid=bad)
    with pytest.raises(UsageError, match="beta_pyramid"):
        DTDLoss(units="pixels", pyramid=(2,), beta_pyramid=float("nan"))
    with pytest.raises(UsageError, match="units='pixels'"):
        DTDLoss(units="reference", pyramid=(2,))
    with pytest.raises(InputError, match="multiple of the pyramid factor 3"):
        compute_losses(preds, left, right, fine, units="pixels", pyramid=(3,))


@pytest.mark.parametrize("factor", [4, 8])
def test_block_match_cost_is_the_mean_abs_difference_of_blocks(factor):
    g = torch.Generator().manual_seed(factor)
    left, right = torch.rand(2, 3, 2 * factor, 3 * factor, generator=g), torch.rand(2, 3, 2 * factor, 3 * factor, generator=g)
    cost = block_match_cost(left, right, factor)
    assert cost.shape == (2, 2, 3, 3)
    a, b = left.numpy(), right.numpy()
    for n in range(2):
        for y in range(2):
            for i in range(3):
                for j in range(3):
                    lb = a[n, :, y * factor:(y + 1) * factor, i * factor:(i + 1) * factor]
                    rb = b[n, :, y * factor:(y + 1) * factor, j * factor:(j + 1) * factor]
                    assert math.isclose(float(cost[n, y, i, j]), float(np.abs(lb - rb).mean()), rel_tol=1e-5)


def _block_shifted_pair(shift_blocks: int, factor: int = 8, h: int = 16, w: int = 96):
    """A right image of random blocks and the left view of a fronto-parallel scene at
    ``shift_blocks`` cells of disparity: left[x] = right[x - f * shift]."""
    g = torch.Generator().manual_seed(11)
    right = torch.rand(1, 3, h, w + factor * shift_blocks, generator=g)
    left = right[..., : w].clone()
    right = right[..., factor * shift_blocks:].contiguous()  # left x matches right x - f * shift
    return left, right


def test_match_term_is_zero_at_the_true_candidate_and_pulls_towards_it_from_afar():
    """Disparity 4 cells (32 px): a matching sure of the true candidate costs 0 at every cell that
    has it; one sure of zero disparity costs more; and the gradient on the logits of a matching
    centred on zero disparity raises the true candidate's logit most, four cells away, where the
    photometric loss of the expected disparity sees only its neighbourhood."""
    f, shift = 8, 4
    left, right = _block_shifted_pair(shift)
    hb, wb = 2, 12
    i = torch.arange(wb)
    true_j = (i - shift).clamp(min=0)
    onehot = torch.zeros(1, hb, wb, wb)
    onehot[..., i, true_j] = 1.0
    zero = torch.zeros(1, hb, wb, wb)
    zero[..., i, i] = 1.0
    has = i >= shift  # cells whose true candidate is in the image
    cost = block_match_cost(left, right, f)
    at_true = cost[0][:, i, true_j]  # [hb, wb]: each cell against its true candidate
    assert torch.all(at_true[:, has] < 1e-7) and torch.all(cost[0][:, i, i][:, has] > 0.1)
    assert float(match_photometric_loss(onehot, left, right, f)) < 0.5 * float(match_photometric_loss(zero, left, right, f))
    logits = torch.zeros(1, hb, wb, wb)
    logits[..., i, i] = 3.0  # peaked at zero disparity, the position lock
    logits = logits.masked_fill(torch.ones(wb, wb, dtype=torch.bool).triu(1), -1e9).requires_grad_(True)
    match_photometric_loss(logits.softmax(-1), left, right, f).backward()
    step = -logits.grad[0][:, has]  # [hb, cells, wb]: the descent direction
    assert torch.all(step.argmax(-1) == true_j[has].view(1, -1))


def test_match_term_adds_to_the_total_and_is_checked():
    left, right = _block_shifted_pair(2, h=16, w=32)
    preds = [torch.full((1, 1, 16, 32), v) for v in (1.0, 2.0, 3.0, 4.0)]
    fine = torch.rand(1, 32, generator=torch.Generator().manual_seed(1))
    prob = torch.rand(1, 2, 4, 4, generator=torch.Generator().manual_seed(2)).softmax(-1)
    base = compute_losses(preds, left, right, fine, units="pixels", match_prob=prob)
    assert "match_photo" not in base  # the authors' loss by default, even with the probabilities given
    out = compute_losses(preds, left, right, fine, units="pixels", match_prob=prob, beta_match=2.0)
    want = float((prob * block_match_cost(left, right, 8)).sum(-1).mean())
    assert math.isclose(float(out["match_photo"]), want, rel_tol=1e-6)
    assert math.isclose(float(out["total"]), float(base["total"]) + 2.0 * want, rel_tol=1e-6)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(UsageError, match="beta_match"):
            compute_losses(preds, left, right, fine, units="pixels", match_prob=prob, beta_match=bad)
    with pytest.raises(UsageError, match="needs match_prob"):
        compute_losses(preds, left, right, fine, units="pixels", beta_match=1.0)
    with pytest.raises(InputError, match="do not fit"):
        match_photometric_loss(prob[:, :, :3, :3], left, right)
    with pytest.raises(InputError, match="multiple of the block size 8"):
        block_match_cost(left[..., :30], right[..., :30])


def test_match_teacher_is_the_cross_entropy_to_the_block_costs_softmin():
    """By hand: target = softmax(-cost / T) over the candidates j <= i; the loss is the mean over
    cells of -sum target * log prob, so its gradient on the logits is (prob - target) / cells."""
    left, right = _block_shifted_pair(3, h=16, w=64)
    hb, wb, t = 2, 8, 0.02
    cost = block_match_cost(left, right, 8)[0].numpy()  # [hb, wb, wb]
    g = torch.Generator().manual_seed(5)
    logits = torch.randn(1, hb, wb, wb, generator=g).masked_fill(torch.ones(wb, wb, dtype=torch.bool).triu(1), -1e9)
    logits.requires_grad_(True)
    prob = logits.softmax(-1)
    loss = match_teacher_loss(prob, left, right, 8, t)
    want, target = 0.0, np.zeros((hb, wb, wb))
    for y in range(hb):
        for i in range(wb):
            z = -cost[y, i, : i + 1] / t
            q = np.exp(z - z.max())
            q /= q.sum()
            target[y, i, : i + 1] = q
            want -= float((q * np.log(prob[0, y, i, : i + 1].detach().numpy())).sum())
    assert math.isclose(float(loss.detach()), want / (hb * wb), rel_tol=1e-5)
    loss.backward()
    grad = (prob.detach()[0].numpy() - target) / (hb * wb)
    assert np.allclose(logits.grad[0].numpy(), grad, atol=1e-6)
    # the lock: a matching peaked at zero disparity is pulled to the true candidate, 3 cells away
    i = torch.arange(wb)
    assert float(match_teacher_loss(torch.eye(wb).expand(1, hb, wb, wb).clamp_min(1e-9), left, right, 8, t)) > 5.0
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(UsageError, match="temperature"):
            match_teacher_loss(prob, left, right, 8, bad)
    out = compute_losses([torch.zeros(1, 1, 16, 64)] * 4, left, right, None, units="pixels", match_prob=prob,
                         beta_match=1.0, match_temperature=t)
    assert math.isclose(float(out["match_photo"].detach()), float(loss.detach()), rel_tol=1e-6)
    assert torch.all(torch.as_tensor(target).argmax(-1)[:, 3:] == (i[3:] - 3))  # the teacher knows the truth here
