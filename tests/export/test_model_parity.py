"""Parity of the torch DTD network with tensors recorded from the authors' code.

Fixtures: ../shared/reference (random DINO and DTD weights in the official key
layouts; dtd_reference.npz, recorded with the released code). Tolerances are the
issue's: encoder/projected features 1e-5, transformer outputs 1e-4, NN distances
2e-5, masks exact, disparities 5e-4 (reference units).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import export
from export.config import DTDConfig
from export.parity import DISPARITIES, FEATURES, PAIRS, RAW_ONLY, VARIANTS, max_abs_diff
from export.parity import recorded as _ref
from export.parity import view as _view
from tests.fixtures import on_recorded_cpu


@pytest.fixture(scope="module")
def reference(reference_dir):
    return np.load(reference_dir / "dtd_reference.npz")


@pytest.fixture(scope="module")
def stages(reference_dir, reference):
    """All stage tensors for every (pair, variant), one forward each."""
    out = {}
    for variant in VARIANTS:
        cfg = DTDConfig(normalization="imagenet" if variant else "none")
        model = export.load_model(reference_dir / "dino_vits8_random_fp16.pth",
                                  reference_dir / "dtd_head_random.pth", config=cfg).model
        for i in PAIRS:
            left = torch.from_numpy(reference[f"input_left_{i}"])
            right = torch.from_numpy(reference[f"input_right_{i}"])
            with torch.no_grad():
                out[variant, i] = model.stages(left, right)
    return out


def _check(reference, name, tensor, tol):
    err = max_abs_diff(reference, name, tensor)
    assert err <= tol, f"{name}: max abs diff {err:.3g} > {tol}"


@pytest.mark.parametrize("i", PAIRS)
@pytest.mark.parametrize("name,key,view,tol", FEATURES)
def test_features(reference, stages, i, name, key, view, tol):
    _check(reference, name.format(i=i), _view(stages["", i][key], view), tol)


def test_pos_embedding(reference, reference_dir):
    """The position embedding actually added: one recording, the same for both pairs."""
    model = export.load_model(reference_dir / "dino_vits8_random_fp16.pth", random_encoder=False).model
    from export.encoder import interpolate_pos_embed

    pos = interpolate_pos_embed(model.encoder.pos_embed, 47, 79)
    _check(reference, "dino_pos_embed_interp", pos, 1e-5)


def _channels(reference, name, channels):
    """Recorded array `name` at the given channel indices (axis 1), full or channel-subset."""
    ref, idx = _ref(reference, name)
    if idx is None:
        return ref[:, channels]
    return ref[:, [int(np.flatnonzero(idx == c)[0]) for c in channels]]


def _warp_x(feature, disparity):
    """Features (C, H, W) sampled at (x - d, y), linear in x, zero outside: UniMatch's flow_warp
    with a horizontal flow (reproduces the recorded warped_right_proj_fine_0 to ~1e-6)."""
    w = feature.shape[2]
    x_src = np.arange(w)[None, :] - disparity  # [H, W]
    x0 = np.floor(x_src).astype(int)
    frac = (x_src - x0).astype(np.float32)
    rows = np.arange(feature.shape[1])[:, None]
    out = np.zeros_like(feature)
    for xi, weight in ((x0, 1 - frac), (x0 + 1, frac)):
        inside = (xi >= 0) & (xi <= w - 1)
        out += np.where(inside, feature[:, rows, np.clip(xi, 0, w - 1)] * weight, 0)  # [C, H, W]
    return out


@pytest.mark.parametrize("i", PAIRS)
def test_transformer_inputs(reference, stages, i):
    """Transformer inputs of both views at both scales: projection (+ warp) + position encoding.

    The reference records them for pair 0 (left view) only. The position encoding does not depend
    on the image, so it is read off pair 0 (recorded input minus recorded projection); each pair's
    expected input is then built from its own recorded projections and, for the right fine view,
    its recorded x2 coarse disparity.
    """
    s = stages["", i]
    for scale in ("coarse", "fine"):
        ch = reference[f"tr_in_{scale}_left_0_chsub_idx"]
        pos = reference[f"tr_in_{scale}_left_0_chsub"] - _channels(reference, f"proj_{scale}_left_0", ch)
        right = _channels(reference, f"proj_{scale}_right_{i}", ch)  # [1, 8, h, w]
        if scale == "fine":
            right = _warp_x(right[0], reference[f"disp_coarse_up2_{i}"][0, 0])[None]
            got = s["warped_right_proj_fine"].numpy()[:, ch]
            assert np.abs(got - right).max() <= 1e-5, f"warped right fine features, pair {i}"
        for view, expected in enumerate((_channels(reference, f"proj_{scale}_left_{i}", ch) + pos, right + pos)):
            err = float(np.abs(s[f"tr_in_{scale}"][view].numpy()[:, ch] - expected).max())
            assert err <= 1e-5, f"tr_in_{scale} view {view} pair {i}: max abs diff {err:.3g}"
    if i == 0:  # and directly against the recordings
        _check(reference, "tr_in_coarse_left_0", s["tr_in_coarse"][0], 1e-5)
        _check(reference, "tr_in_fine_left_0", s["tr_in_fine"][0], 1e-5)
        _check(reference, "warped_right_proj_fine_0", s["warped_right_proj_fine"], 1e-5)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("i", PAIRS)
def test_masks_and_distances(reference, stages, variant, i):
    s = stages[variant, i]
    for scale in ("coarse", "fine"):
        _check(reference, f"nn_distance_{scale}{variant}_{i}", s[f"nn_distance_{scale}"], 2e-5)
        ref = reference[f"mask_{scale}{variant}_{i}"]
        np.testing.assert_array_equal(s[f"mask_{scale}"].numpy(), ref, err_msg=f"mask_{scale}{variant}_{i}")


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("i", PAIRS)
def test_disparity_stages(reference, stages, variant, i):
    s = stages[variant, i]
    names = DISPARITIES + (RAW_ONLY if not variant else [])
    for name in names:
        _check(reference, f"{name}{variant}_{i}", s[name], 5e-4)


BIT_EXACT = [("proj_coarse_left_0", "proj_coarse", 0), ("proj_fine_right_0", "proj_fine", 1),
             ("nn_distance_coarse_0", "nn_distance_coarse", None), ("nn_distance_fine_0", "nn_distance_fine", None),
             ("tr_out_coarse_right_0", "tr_out_coarse", 1), ("tr_out_fine_left_0", "tr_out_fine", 0),
             ("local_match_prob_0", "local_match_prob", None), ("disp_final_0", "disp_final", None)]


def _other_isa_tolerance(name: str) -> float:
    """The shared reference README's fp32 noise floor for another operation order (its 1-thread run)."""
    if "disp" in name:
        return 5e-4
    if name.startswith(("tr_out", "nn_distance", "local_match", "global_match")):
        return 1e-4
    return 1e-5


def test_bit_identical_at_the_recorded_thread_count(reference, reference_dir, recorded_threads):
    """At 2 threads (as recorded) the forward is the authors' op for op: training-gradient parity
    depends on it (see tests/export/test_train.py), so any reordering of the maths fails here.

    Bit-identity holds on the recording's kernel ISA and CPU vendor (:func:`tests.fixtures.on_recorded_cpu`:
    AVX512, Intel). Elsewhere (AMD EPYCs, AVX2-only or AVX-512: projector outputs 7e-7 apart) the
    same tensors are held to the reference README's noise floor for a different operation order."""
    exact = on_recorded_cpu()
    model = export.load_model(reference_dir / "dino_vits8_random_fp16.pth",
                              reference_dir / "dtd_head_random.pth").model
    with torch.no_grad():
        s = model.stages(torch.from_numpy(reference["input_left_0"]), torch.from_numpy(reference["input_right_0"]))
    for name, key, view in BIT_EXACT:
        ref, idx = _ref(reference, name)
        got = (s[key] if view is None else _view(s[key], view)).numpy()
        got = (got if idx is None else got[:, idx]).reshape(ref.shape)
        msg = f"{name}: {np.mean(got != ref):.1%} differ, max {np.abs(got - ref).max():.3g}"
        if exact:
            assert np.array_equal(got, ref), msg
        else:
            assert np.abs(got - ref).max() <= _other_isa_tolerance(name), msg


@pytest.mark.parametrize("i", PAIRS)
def test_match_probabilities(reference, stages, i):
    _check(reference, f"global_match_prob_{i}", stages["", i]["global_match_prob"], 1e-4)
    _check(reference, f"local_match_prob_{i}", stages["", i]["local_match_prob"], 1e-4)


def test_imnet_encoder_feature(reference, stages):
    for i in PAIRS:
        _check(reference, f"dino_coarse_left_imnet_{i}", stages["_imnet", i]["dino_coarse"][:1], 1e-5)


def test_forward_returns_pixels_and_mask(reference, reference_dir):
    """Eval forward: final disparity in reference units and in pixels (x 2.45761), mask at input size."""
    model = export.load_model(reference_dir / "dino_vits8_random_fp16.pth",
                              reference_dir / "dtd_head_random.pth").model
    left = torch.from_numpy(reference["input_left_1"])
    right = torch.from_numpy(reference["input_right_1"])
    with torch.no_grad():
        out = model(left, right)
    assert set(out) == {"disparity", "disparity_raw", "mask"}
    raw = out["disparity_raw"].numpy()[:, 0]
    assert np.abs(raw - reference["disp_final_1"]).max() <= 5e-4
    np.testing.assert_allclose(out["disparity"].numpy(), out["disparity_raw"].numpy() * 2.45761, rtol=1e-6)
    mask = out["mask"].numpy()
    assert mask.shape == (1, 1, 192, 320)
    np.testing.assert_array_equal(mask[0, 0, ::4, ::4], reference["mask_fine_1"][0, 0])
