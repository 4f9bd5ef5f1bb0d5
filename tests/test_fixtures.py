"""A missing shared fixture skips locally and fails under CI (tests/fixtures.py)."""

from __future__ import annotations

import pytest

from tests.fixtures import REQUIRE_VARS, require_fixture


@pytest.fixture()
def clean_env(monkeypatch):
    for name in REQUIRE_VARS:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


@pytest.mark.parametrize("env", [{}, {"CI": "false"}, {"CI": ""}, {"DTD_REQUIRE_FIXTURES": "0"}])
def test_missing_fixture_skips_locally_with_the_path(clean_env, tmp_path, env):
    for name, value in env.items():
        clean_env.setenv(name, value)
    missing = tmp_path / "reference" / "dtd_reference.npz"
    with pytest.raises(pytest.skip.Exception, match="reference fixtures not found") as info:
        require_fixture(missing, "reference fixtures")
    assert str(missing) in str(info.value) and "DTD_SHARED" in str(info.value)


@pytest.mark.parametrize("name, value", [("CI", "true"), ("CI", "1"), ("DTD_REQUIRE_FIXTURES", "1")])
def test_missing_fixture_fails_when_required(clean_env, tmp_path, name, value):
    clean_env.setenv(name, value)
    missing = tmp_path / "data" / "stereo" / "index.json"
    with pytest.raises(pytest.fail.Exception, match="real stereo pairs missing") as info:
        require_fixture(missing, "real stereo pairs")
    assert str(missing) in str(info.value) and f"{name}={value}" in str(info.value)


@pytest.mark.parametrize("name", REQUIRE_VARS)
def test_present_fixture_is_returned_either_way(clean_env, tmp_path, name):
    (tmp_path / "index.json").write_text("{}")
    assert require_fixture(tmp_path / "index.json") == tmp_path / "index.json"
    clean_env.setenv(name, "1")
    assert require_fixture(tmp_path / "index.json") == tmp_path / "index.json"
