"""Stage-by-stage comparison of the torch network with the tensors recorded from the authors' code.

The recording is ``dtd_reference.npz`` of the reference fixtures (../shared/reference, described in
its README): two pairs, the test.py variant (no input normalisation, plain names) and the train.py
variant (ImageNet normalisation, names with ``_imnet``). Large feature maps are recorded for a
channel subset (``<name>_chsub`` with the indices in ``<name>_chsub_idx``). Used by
tests/export/test_model_parity.py and ``python -m benchmarks.parity_table``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np
import torch

PAIRS = (0, 1)
VARIANTS = ("", "_imnet")  # test.py (no normalisation) and train.py (ImageNet)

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
TRANSFORMER_INPUTS = [  # recorded for pair 0 only: (name, stage key, view, tolerance)
    ("tr_in_coarse_left_0", "tr_in_coarse", 0, 1e-5),
    ("tr_in_fine_left_0", "tr_in_fine", 0, 1e-5),
    ("warped_right_proj_fine_0", "warped_right_proj_fine", None, 1e-5),
]
DISPARITIES = ["disp_coarse_matched", "disp_coarse_propagated", "disp_fine_refined", "disp_fine_propagated",
               "disp_final"]
RAW_ONLY = ["global_match_disp", "disp_coarse_up2", "local_match_disp"]  # recorded for test.py only
MATCH_PROBABILITIES = ["global_match_prob", "local_match_prob"]  # test.py only
DISTANCE_TOL, PROBABILITY_TOL, DISPARITY_TOL = 2e-5, 1e-4, 5e-4  # disparities in reference units


def recorded(reference: Mapping[str, np.ndarray], name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Recorded array and, for channel-subset arrays, the channel indices."""
    if name in reference:
        return reference[name], None
    return reference[name + "_chsub"], reference[name + "_chsub_idx"]


def view(value, index: int | None):
    """View ``index`` (0 left, 1 right) of a (left, right) tuple or a 2B batch; None: the value itself."""
    if index is None:
        return value
    if isinstance(value, tuple):
        return value[index]
    b = value.shape[0] // 2
    return value[:b] if index == 0 else value[b:]


def max_abs_diff(reference: Mapping[str, np.ndarray], name: str, tensor: torch.Tensor) -> float:
    """Max abs difference of ``tensor`` from the recorded ``name`` (on the recorded channels)."""
    ref, idx = recorded(reference, name)
    got = tensor.detach().numpy()
    if idx is not None:
        got = got[:, idx] if got.ndim == 4 else got[..., idx]
    return float(np.abs(got.reshape(ref.shape) - ref).max())


def reference_stages(model_for_variant, reference: Mapping[str, np.ndarray]) -> dict:
    """{(variant, pair): stage tensors} for every recorded pair and variant, one forward each.

    ``model_for_variant(variant)``: the DTD network (eval mode) for "" or "_imnet".
    """
    out = {}
    for variant in VARIANTS:
        model = model_for_variant(variant)
        for i in PAIRS:
            left = torch.from_numpy(reference[f"input_left_{i}"])  # [1, 3, 192, 320]
            right = torch.from_numpy(reference[f"input_right_{i}"])
            with torch.no_grad():
                out[variant, i] = model.stages(left, right)
    return out


def stage_deviations(reference: Mapping[str, np.ndarray], stages: dict) -> Iterator[dict]:
    """One row per recorded stage tensor: group, name, tolerance (None: exact) and max abs deviation."""
    for (variant, i), s in stages.items():
        if not variant:
            for name, key, v, tol in FEATURES:
                group = "transformer outputs" if key.startswith("tr_out") else (
                    "projected features" if key.startswith("proj") else "encoder features")
                yield _row(group, name.format(i=i), tol, max_abs_diff(reference, name.format(i=i), view(s[key], v)))
            if i == 0:
                for name, key, v, tol in TRANSFORMER_INPUTS:
                    yield _row("transformer inputs", name, tol, max_abs_diff(reference, name, view(s[key], v)))
            for name in MATCH_PROBABILITIES:
                yield _row("match probabilities", f"{name}_{i}", PROBABILITY_TOL,
                           max_abs_diff(reference, f"{name}_{i}", s[name]))
        else:
            name = f"dino_coarse_left_imnet_{i}"
            yield _row("encoder features", name, 1e-5, max_abs_diff(reference, name, s["dino_coarse"][:1]))
        for scale in ("coarse", "fine"):
            name = f"nn_distance_{scale}{variant}_{i}"
            yield _row("nearest-neighbour distances", name, DISTANCE_TOL,
                       max_abs_diff(reference, name, s[f"nn_distance_{scale}"]))
            name = f"mask_{scale}{variant}_{i}"
            yield _row("masks", name, None, max_abs_diff(reference, name, s[f"mask_{scale}"]))
        for name in DISPARITIES + (RAW_ONLY if not variant else []):
            yield _row("disparity stages (reference units)", f"{name}{variant}_{i}", DISPARITY_TOL,
                       max_abs_diff(reference, f"{name}{variant}_{i}", s[name]))


def _row(group: str, name: str, tolerance: float | None, deviation: float) -> dict:
    return {"group": group, "name": name, "tolerance": tolerance, "max_abs": deviation}
