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

PAIRS = (0, 1)
VARIANTS = ("", "_imnet")  # test.py (no normalisation) and train.py (ImageNet)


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
                                  reference_dir / "dtd_head_random.pth", config=cfg)
        for i in PAIRS:
            left = torch.from_numpy(reference[f"input_left_{i}"])
            right = torch.from_numpy(reference[f"input_right_{i}"])
            with torch.no_grad():
                out[variant, i] = model.stages(left, right)
    return out


def _ref(reference, name):
    """Recorded array and, for channel-subset arrays, the channel indices."""
    if name in reference.files:
        return reference[name], None
    return reference[name + "_chsub"], reference[name + "_chsub_idx"]


def _check(reference, name, tensor, tol):
    ref, idx = _ref(reference, name)
    got = tensor.detach().numpy()
    if idx is not None:
        got = got[:, idx] if got.ndim == 4 else got[..., idx]
    got = got.reshape(ref.shape)
    err = float(np.abs(got - ref).max())
    assert err <= tol, f"{name}: max abs diff {err:.3g} > {tol}"


FEATURES = [  # (recorded name, stage key, view index into the 2B batch or tuple, tolerance)
    ("dino_coarse_left_{i}", "dino_coarse", 0, 1e-5),
    ("dino_coarse_right_{i}", "dino_coarse", 1, 1e-5),
    ("dino_fine_left_{i}", "dino_fine", 0, 1e-5),
    ("dino_fine_right_{i}", "dino_fine", 1, 1e-5),
    ("proj_coarse_left_{i}", "proj_coarse", 0, 1e-5),
    ("proj_coarse_right_{i}", "proj_coarse", 1, 1e-5),
    ("proj_fine_left_{i}", "proj_fine", 0, 1e-5),
    ("proj_fine_right_{i}", "proj_fine", 1, 1e-5),
    ("tr_out_coarse_left_{i}", "tr_out_coarse", 0, 1e-4),
    ("tr_out_coarse_right_{i}", "tr_out_coarse", 1, 1e-4),
    ("tr_out_fine_left_{i}", "tr_out_fine", 0, 1e-4),
    ("tr_out_fine_right_{i}", "tr_out_fine", 1, 1e-4),
]

DISPARITIES = ["disp_coarse_matched", "disp_coarse_propagated", "disp_fine_refined", "disp_fine_propagated",
               "disp_final"]
RAW_ONLY = ["global_match_disp", "disp_coarse_up2", "local_match_disp"]


def _view(value, view):
    if isinstance(value, tuple):
        return value[view]
    b = value.shape[0] // 2
    return value[:b] if view == 0 else value[b:]


@pytest.mark.parametrize("i", PAIRS)
@pytest.mark.parametrize("name,key,view,tol", FEATURES)
def test_features(reference, stages, i, name, key, view, tol):
    _check(reference, name.format(i=i), _view(stages["", i][key], view), tol)


@pytest.mark.parametrize("i", PAIRS)
def test_pos_embedding_and_transformer_inputs(reference, stages, reference_dir, i):
    model = export.load_model(reference_dir / "dino_vits8_random_fp16.pth", random_encoder=False)
    from export.encoder import interpolate_pos_embed

    pos = interpolate_pos_embed(model.encoder.pos_embed, 47, 79)
    _check(reference, "dino_pos_embed_interp", pos, 1e-5)
    if i == 0:
        _check(reference, "tr_in_coarse_left_0", stages["", 0]["tr_in_coarse"][0], 1e-5)
        _check(reference, "tr_in_fine_left_0", stages["", 0]["tr_in_fine"][0], 1e-5)
        _check(reference, "warped_right_proj_fine_0", stages["", 0]["warped_right_proj_fine"], 1e-5)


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


def test_bit_identical_at_the_recorded_thread_count(reference, reference_dir, recorded_threads):
    """At 2 threads (as recorded) the forward is the authors' op for op: training-gradient parity
    depends on it (see tests/export/test_train.py), so any reordering of the maths fails here."""
    model = export.load_model(reference_dir / "dino_vits8_random_fp16.pth", reference_dir / "dtd_head_random.pth")
    with torch.no_grad():
        s = model.stages(torch.from_numpy(reference["input_left_0"]), torch.from_numpy(reference["input_right_0"]))
    for name, key, view in BIT_EXACT:
        ref, idx = _ref(reference, name)
        got = (s[key] if view is None else _view(s[key], view)).numpy()
        got = (got if idx is None else got[:, idx]).reshape(ref.shape)
        assert np.array_equal(got, ref), f"{name}: {np.mean(got != ref):.1%} differ, max {np.abs(got - ref).max():.3g}"


@pytest.mark.parametrize("i", PAIRS)
def test_match_probabilities(reference, stages, i):
    _check(reference, f"global_match_prob_{i}", stages["", i]["global_match_prob"], 1e-4)
    _check(reference, f"local_match_prob_{i}", stages["", i]["local_match_prob"], 1e-4)


def test_imnet_encoder_feature(reference, stages):
    for i in PAIRS:
        _check(reference, f"dino_coarse_left_imnet_{i}", stages["_imnet", i]["dino_coarse"][:1], 1e-5)


def test_forward_returns_pixels_and_mask(reference, reference_dir):
    """Eval forward: final disparity in reference units and in pixels (x 2.45761), mask at input size."""
    model = export.load_model(reference_dir / "dino_vits8_random_fp16.pth", reference_dir / "dtd_head_random.pth")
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
