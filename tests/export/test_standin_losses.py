"""Our additions to the training loss (export.standin_losses, not the authors'): the default
weights are the authors' loss bit for bit, one validated LossWeights with one name per knob (old
names read back), and analytic checks of each term."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from dtd_runtime.errors import InputError, UsageError
from export.losses import UNITS, compute_losses, photometric_loss, reference_intrinsics, warp_pixels
from export.standin_losses import (
    OLD_NAMES,
    LossWeights,
    block_match_cost,
    match_photometric_loss,
    match_teacher_loss,
    pyramid_photometric_loss,
    supervised_disparity_loss,
    training_losses,
)


def _image(seed, b=1, c=3, h=24, w=32):
    return torch.from_numpy(np.random.default_rng(seed).random((b, c, h, w), dtype=np.float32))


# ------------------------------------------------------------------------------------------
# the default is the authors' loss; LossWeights and its names


@pytest.fixture(scope="module")
def ref(reference_dir):
    with np.load(reference_dir / "dtd_reference.npz") as z:
        return {k: z[k] for k in z.files if k.startswith(("train_", "input_"))}


@pytest.mark.parametrize("units", UNITS)
def test_default_weights_are_the_authors_loss_bit_for_bit(ref, units):
    """The recorded pair: every key and value of compute_losses, and no other key."""
    preds = [torch.from_numpy(ref[f"train_pred_disp_{i}"]).unsqueeze(1) for i in range(4)]  # [1, 1, H, W]
    left, right = torch.from_numpy(ref["input_left_0"]), torch.from_numpy(ref["input_right_0"])
    fine = torch.from_numpy(ref["train_nn_distance_fine"])
    authors = compute_losses(preds, left, right, fine, units=units)
    ours = training_losses(preds, left, right, fine, units=units, nn_distance_coarse=fine[:, :8],
                           match_prob=torch.full((1, 24, 40, 40), 1 / 40))
    assert set(ours) == set(authors)
    for key in authors:
        assert torch.equal(ours[key], authors[key]), key
    k = reference_intrinsics(192, 320) * 1.5 if units == "reference" else None  # K is passed through
    if k is not None:
        assert torch.equal(training_losses(preds, left, right, fine, units=units, K=k)["total"],
                           compute_losses(preds, left, right, fine, units=units, K=k)["total"])


#: every float field of LossWeights
FLOAT_FIELDS = [f.name for f in dataclasses.fields(LossWeights) if f.type == "float"]


@pytest.mark.parametrize("name", FLOAT_FIELDS)
@pytest.mark.parametrize("bad", [-0.5, float("nan"), float("inf"), True, "1.0", None])
def test_loss_weights_refuse_a_bad_number_naming_it(name, bad):
    with pytest.raises(UsageError) as err:
        LossWeights(**{name: bad})
    assert name in str(err.value) and repr(bad) in str(err.value) and "finite number >= 0" in str(err.value)


@pytest.mark.parametrize("bad", [(1.0, 1.0, 1.0), (1.0, 1.0, 1.0, -1.0), (0.1, 0.1, 0.1, float("nan")), 0.5, "abcd"])
def test_loss_weights_refuse_bad_smooth_weights(bad):
    with pytest.raises(UsageError, match=r"smooth_weights must be (4 finite numbers >= 0|a sequence of numbers)"):
        LossWeights(smooth_weights=bad)


def test_loss_weights_are_frozen_and_normalised():
    w = LossWeights(beta1=1, smooth_weights=[1, 2, 3, 4], photo_pyramid=[4, 2], match_photo_weight=2)
    assert w.beta1 == 1.0 and type(w.beta1) is float and type(w.match_photo_weight) is float
    assert w.smooth_weights == (1.0, 2.0, 3.0, 4.0) and w.photo_pyramid == (4, 2)
    assert LossWeights.from_dict(w.to_dict()) == w and hash(w) == hash(LossWeights.from_dict(w.to_dict()))
    with pytest.raises(dataclasses.FrozenInstanceError):
        w.beta1 = 2.0  # type: ignore[misc]


#: each weight of our terms, the key it weighs in the loss dict, and the LossWeights that switch the term on
WEIGHED = [("distance_coarse_weight", "distance_coarse", {}),
           ("photo_pyramid_weight", "photo_pyramid_sum", {"photo_pyramid": (2,)}),
           ("match_photo_weight", "match_photo", {}),
           ("supervised_weight", "supervised", {})]


def test_every_weight_of_ours_is_in_the_table():
    ours = {f.name for f in dataclasses.fields(LossWeights) if f.name.endswith("_weight")}
    assert ours == {name for name, _, _ in WEIGHED}


@pytest.mark.parametrize("name, key, switch", WEIGHED)
def test_a_weight_named_term_weight_weighs_the_key_term(name, key, switch):
    """The naming rule: ``<term>_weight`` multiplies the key ``<term>`` (``<term>_sum`` for a
    per-prediction table), and the total moves by exactly weight x that key."""
    assert key in (name.removesuffix("_weight"), name.removesuffix("_weight") + "_sum")
    left, right = _block_shifted_pair(2, h=16, w=32)
    preds = [torch.full((1, 1, 16, 32), v) for v in (1.0, 2.0, 3.0, 4.0)]
    fine = torch.rand(1, 32, generator=torch.Generator().manual_seed(1))
    extra = dict(nn_distance_coarse=torch.tensor([[0.1, 0.3, 0.6, 0.9]]),
                 match_prob=torch.rand(1, 2, 4, 4, generator=torch.Generator().manual_seed(2)).softmax(-1),
                 gt_disp=torch.full((1, 1, 16, 32), 2.5), gt_valid=torch.ones(1, 1, 16, 32, dtype=torch.bool))
    one = training_losses(preds, left, right, fine, units="pixels", weights=LossWeights(**switch, **{name: 1.0}),
                          **extra)
    three = training_losses(preds, left, right, fine, units="pixels", weights=LossWeights(**switch, **{name: 3.0}),
                            **extra)
    assert float(one[key]) > 0 and torch.equal(one[key], three[key])
    assert math.isclose(float(three["total"] - one["total"]), 2.0 * float(one[key]), rel_tol=1e-5)


@pytest.mark.parametrize("old, new", sorted(OLD_NAMES.items()))
def test_old_names_read_back_as_their_field(old, new):
    assert LossWeights.from_dict({old: 0.25}) == LossWeights(**{new: 0.25})
    with pytest.raises(UsageError, match="given twice"):
        LossWeights.from_dict({old: 0.25, new: 0.25})


def test_from_dict_and_split_record_refuse_what_they_do_not_know():
    with pytest.raises(UsageError, match="unknown loss weight 'beta3'"):
        LossWeights.from_dict({"beta3": 1.0})
    record = {"lr": 1e-3, "beta_coarse": 1.0, "photo_pyramid": [2, 4], "beta_pyramid": 0.5, "size": [96, 160]}
    weights, rest = LossWeights.split_record(record)  # a flat record written before LossWeights
    assert weights == LossWeights(distance_coarse_weight=1.0, photo_pyramid=(2, 4), photo_pyramid_weight=0.5)
    assert rest == {"lr": 1e-3, "size": [96, 160]}
    assert LossWeights.split_record({"lr": 1e-3, "loss": weights.to_dict()}) == (weights, {"lr": 1e-3})
    assert LossWeights.split_record({"lr": 1e-3}) == (LossWeights(), {"lr": 1e-3})
    with pytest.raises(UsageError, match="both"):
        LossWeights.split_record({"loss": weights.to_dict(), "beta1": 1.0})


# ------------------------------------------------------------------------------------------
# the terms


@pytest.mark.parametrize("weight", [0.5, 2.0])
def test_coarse_distance_term_adds_the_regulariser_of_the_coarse_distances(weight):
    right = _image(5, h=16, w=40)
    left = warp_pixels(right, torch.full((1, 16, 40), 3.0))
    preds = [torch.full((1, 1, 16, 40), 2.0)] * 4
    fine = torch.rand(1, 40, generator=torch.Generator().manual_seed(0))
    coarse = torch.tensor([[0.0, 0.1, 0.5, 1.0]])
    base = compute_losses(preds, left, right, fine, units="pixels")
    out = training_losses(preds, left, right, fine, units="pixels", nn_distance_coarse=coarse,
                          weights=LossWeights(distance_coarse_weight=weight))
    # hand-computed: -mean((1 - p)^2 * log(p + 1e-6)) over the four coarse distances
    expected = -sum((1 - p) ** 2 * math.log(p + 1e-6) for p in (0.0, 0.1, 0.5, 1.0)) / 4
    assert math.isclose(float(out["distance_coarse"]), expected, rel_tol=1e-6)
    assert math.isclose(float(out["total"]), float(base["total"]) + weight * expected, rel_tol=1e-6)
    for key in ("photo_sum", "smooth_sum", "distance"):
        assert torch.equal(out[key], base[key])


def test_coarse_distance_term_is_off_by_default_and_checked():
    img = _image(6, h=8, w=8)
    preds = [torch.ones(1, 8, 8)] * 4
    coarse = torch.full((1, 4), 0.05)
    default = training_losses(preds, img, img, None, units="pixels", nn_distance_coarse=coarse)
    assert "distance_coarse" not in default  # the authors' loss: the coarse distances are not regularised
    assert torch.equal(default["total"], compute_losses(preds, img, img, None, units="pixels")["total"])
    with pytest.raises(UsageError, match="nn_distance_coarse"):
        training_losses(preds, img, img, None, units="pixels", weights=LossWeights(distance_coarse_weight=1.0))
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(UsageError, match="distance_coarse_weight"):
            LossWeights(distance_coarse_weight=bad)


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
    base = training_losses(preds, left, right, fine, units="pixels")
    assert "photo_pyramid" not in base  # the authors' loss by default
    out = training_losses(preds, left, right, fine, units="pixels",
                          weights=LossWeights(photo_pyramid=(2, 4), photo_pyramid_weight=0.5))
    table = torch.tensor([[float(pyramid_photometric_loss(left, right, p, s)) for s in (2, 4)] for p in preds])
    assert out["photo_pyramid"].shape == (4, 2)
    assert torch.allclose(out["photo_pyramid"], table, rtol=1e-6)
    assert math.isclose(float(out["total"]), float(base["total"]) + 0.5 * float(table.sum()), rel_tol=1e-6)
    for key in ("photo_sum", "smooth_sum", "distance"):
        assert torch.equal(out[key], base[key])
    for bad, match in (((1,), "integers >= 2"), ((2, 2), "differ"), ((2.0,), "integers >= 2"), ("24", "sequence")):
        with pytest.raises(UsageError, match=match):
            LossWeights(photo_pyramid=bad)
    with pytest.raises(UsageError, match="photo_pyramid_weight"):
        LossWeights(photo_pyramid=(2,), photo_pyramid_weight=float("nan"))
    with pytest.raises(UsageError, match="units='pixels'"):
        training_losses(preds, left, right, fine, units="reference", weights=LossWeights(photo_pyramid=(2,)))
    with pytest.raises(InputError, match="multiple of the pyramid factor 3"):
        training_losses(preds, left, right, fine, units="pixels", weights=LossWeights(photo_pyramid=(3,)))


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
    base = training_losses(preds, left, right, fine, units="pixels", match_prob=prob)
    assert "match_photo" not in base  # the authors' loss by default, even with the probabilities given
    out = training_losses(preds, left, right, fine, units="pixels", match_prob=prob,
                          weights=LossWeights(match_photo_weight=2.0))
    want = float((prob * block_match_cost(left, right, 8)).sum(-1).mean())
    assert math.isclose(float(out["match_photo"]), want, rel_tol=1e-6)
    assert math.isclose(float(out["total"]), float(base["total"]) + 2.0 * want, rel_tol=1e-6)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(UsageError, match="match_photo_weight"):
            LossWeights(match_photo_weight=bad)
    with pytest.raises(UsageError, match="needs match_prob"):
        training_losses(preds, left, right, fine, units="pixels", weights=LossWeights(match_photo_weight=1.0))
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
    out = training_losses([torch.zeros(1, 1, 16, 64)] * 4, left, right, None, units="pixels", match_prob=prob,
                          weights=LossWeights(match_photo_weight=1.0, match_temperature=t))
    assert math.isclose(float(out["match_photo"].detach()), float(loss.detach()), rel_tol=1e-6)
    assert torch.all(torch.as_tensor(target).argmax(-1)[:, 3:] == (i[3:] - 3))  # the teacher knows the truth here


# ------------------------------------------------------------------------------------------
# supervised: L1 to the ground truth (the 192x320 stand-in)


def test_supervised_term_is_the_mean_l1_over_valid_pixels_and_predictions():
    gt = torch.tensor([[[[1.0, 2.0], [3.0, 40.0]]]])  # [1, 1, 2, 2] px
    valid = torch.tensor([[[[True, True], [True, False]]]])  # the 40 px pixel is not valid
    preds = [gt + 1.0, gt - 3.0, torch.zeros_like(gt)]  # errors 1, 3 and (1 + 2 + 3) / 3 = 2 on the valid pixels
    assert math.isclose(float(supervised_disparity_loss(preds, gt, valid)), (1.0 + 3.0 + 2.0) / 3, rel_tol=1e-6)
    assert float(supervised_disparity_loss([gt], gt, valid)) == 0.0
    # its gradient on a prediction is sign(error) / (valid pixels x predictions), 0 where not valid
    p = (gt + torch.tensor([[[[0.5, -0.5], [2.0, 9.0]]]])).requires_grad_(True)
    supervised_disparity_loss([p, gt], gt, valid).backward()
    assert torch.allclose(p.grad, torch.tensor([[[[1.0, -1.0], [1.0, 0.0]]]]) / (3 * 2))


def test_supervised_term_adds_to_the_total_is_zero_without_ground_truth_and_is_checked():
    left, right = _block_shifted_pair(2, h=16, w=32)
    preds = [torch.full((1, 1, 16, 32), v) for v in (1.0, 2.0, 3.0, 4.0)]
    fine = torch.rand(1, 32, generator=torch.Generator().manual_seed(1))
    gt, valid = torch.full((1, 1, 16, 32), 2.0), torch.ones(1, 1, 16, 32, dtype=torch.bool)
    base = training_losses(preds, left, right, fine, units="pixels", gt_disp=gt, gt_valid=valid)
    assert "supervised" not in base  # the authors' loss by default, even with ground truth given
    w = LossWeights(supervised_weight=0.5)
    out = training_losses(preds, left, right, fine, units="pixels", weights=w, gt_disp=gt, gt_valid=valid)
    assert math.isclose(float(out["supervised"]), (1 + 0 + 1 + 2) / 4, rel_tol=1e-6)
    assert math.isclose(float(out["total"]), float(base["total"]) + 0.5 * 1.0, rel_tol=1e-6)
    unlabelled = training_losses(preds, left, right, fine, units="pixels", weights=w)  # an unlabelled batch
    assert float(unlabelled["supervised"]) == 0.0 and torch.equal(unlabelled["total"], base["total"])
    with pytest.raises(UsageError, match="supervised_weight 0.5 needs units='pixels'"):
        training_losses(preds, left, right, fine, units="reference", weights=w)
    with pytest.raises(InputError, match="no valid ground-truth pixel"):
        supervised_disparity_loss(preds, gt, torch.zeros_like(valid))
    with pytest.raises(InputError, match="does not match ground truth"):
        supervised_disparity_loss([preds[0][..., :8]], gt, valid)
    for bad in (-1.0, float("nan")):
        with pytest.raises(UsageError, match="supervised_weight"):
            LossWeights(supervised_weight=bad)
