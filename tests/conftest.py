"""Shared fixtures: where ../shared lives, and skips when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DTD_SHARED", REPO.parent / "shared"))
REFERENCE = SHARED / "reference"
STEREO = SHARED / "data" / "stereo"


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    if not (REFERENCE / "dtd_reference.npz").is_file():
        pytest.skip(f"reference fixtures not found under {REFERENCE} (set DTD_SHARED)")
    return REFERENCE


@pytest.fixture(scope="session")
def stereo_dir() -> Path:
    if not (STEREO / "index.json").is_file():
        pytest.skip(f"real stereo pairs not found under {STEREO} (set DTD_SHARED)")
    return STEREO


@pytest.fixture
def recorded_threads():
    """The reference fixtures were recorded with 2 intra-op threads; float32 sums depend on the split."""
    import torch  # only the export tests use this; the runtime tests run without torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)
