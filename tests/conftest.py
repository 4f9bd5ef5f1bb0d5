"""Shared fixtures: the ../shared folders (a missing one skips locally, fails under CI; see
tests/fixtures.py) and the recorded thread count."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fixtures import REFERENCE, STEREO, require_fixture


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    require_fixture(REFERENCE / "dtd_reference.npz", "reference fixtures")
    return REFERENCE


@pytest.fixture(scope="session")
def stereo_dir() -> Path:
    require_fixture(STEREO / "index.json", "real stereo pairs")
    return STEREO


@pytest.fixture
def recorded_threads():
    """The reference fixtures were recorded with 2 intra-op threads; float32 sums depend on the split."""
    import torch  # only the export tests use this; the runtime tests run without torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)
