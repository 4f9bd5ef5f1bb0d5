"""dtd_runtime/errors.py: an optional dependency's absence is a UsageError naming the extra that installs it."""

from __future__ import annotations

import sys

import pytest

from dtd_runtime.errors import UsageError, require_extra


def test_require_extra_returns_the_module():
    import json

    assert require_extra("json", "reading", "none") is json


@pytest.mark.parametrize("module, purpose, extra, given, package", [
    ("openvino", "backend 'openvino'", "openvino", None, "openvino"),
    ("rosbags.highlevel", "reading ROS bags", "ros", None, "rosbags"),
    ("skimage.data", "--demo", "demo", "scikit-image", "scikit-image"),
])
def test_a_missing_module_names_the_purpose_and_the_extra(monkeypatch, module, purpose, extra, given, package):
    monkeypatch.setitem(sys.modules, module, None)  # as if not installed
    with pytest.raises(UsageError) as exc:
        require_extra(module, purpose, extra, given)
    message = str(exc.value)
    assert message.startswith(f"{purpose} needs the {package} package, which is not installed (")
    assert message.endswith(f'install it with: pip install "dtd-runtime[{extra}]"')
    assert exc.value.exit_code == 2
