"""export.matching: the excluded-candidate mask and global matching on features of a known shift."""

from __future__ import annotations

import pytest
import torch

from export.matching import global_match, right_of_query


@pytest.mark.parametrize("w", [1, 4, 7])
def test_right_of_query_excludes_exactly_the_candidates_right_of_x(w):
    mask = right_of_query(w)
    assert mask.shape == (w, w) and mask.dtype == torch.bool
    for x in range(w):
        for xr in range(w):
            assert bool(mask[x, xr]) == (xr > x)


@pytest.mark.parametrize("shift", [0, 2, 3])
def test_global_match_finds_a_known_shift_and_never_looks_right(shift):
    """Left column x carries the one-hot code of x, right column x' that of x' + shift: the left
    position x matches x - shift, so the disparity is ``shift`` wherever x >= shift."""
    h, w, scale = 2, 8, 40.0
    codes = torch.eye(w + shift) * scale  # [W + s, W + s]: code k is the k-th row
    left = codes[:w, :w + shift].T.reshape(1, w + shift, 1, w).expand(1, w + shift, h, w)  # [1, C, H, W]
    right = codes[shift:w + shift, :].T.reshape(1, w + shift, 1, w).expand(1, w + shift, h, w)  # [1, C, H, W]
    disparity, prob = global_match(left.contiguous(), right.contiguous())
    assert disparity.shape == (1, 1, h, w) and prob.shape == (1, h, w, w)
    assert torch.all(prob.masked_select(right_of_query(w)) == 0)
    torch.testing.assert_close(prob.sum(-1), torch.ones(1, h, w))
    torch.testing.assert_close(disparity[..., shift:], torch.full((1, 1, h, w - shift), float(shift)), atol=1e-4, rtol=0)
