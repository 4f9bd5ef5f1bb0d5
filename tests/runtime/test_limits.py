"""dtd_runtime.limits.check_pixels: one size check, and every reader of pixels goes through it."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dtd_runtime import StereoDepth
from dtd_runtime.errors import InputError
from dtd_runtime.io.files import decode_pfm
from dtd_runtime.io.gt import as_map
from dtd_runtime.limits import MAX_GT_PIXELS, MAX_PFM_PIXELS, check_pixels
from dtd_runtime.ros.messages import image_to_numpy


@pytest.mark.parametrize("w, h, limit", [(1, 1, 1), (3, 4, 12), (1000, 1, 1000)])
def test_sizes_within_the_limit_pass(w, h, limit):
    check_pixels(w, h, limit, "f")


@pytest.mark.parametrize("w, h, limit, message", [
    (4, 4, 15, "f.png: image of 4x4 pixels exceeds the limit of 15 pixels"),
    (0, 5, 100, "f.png: image size 0x5 must be positive"),
    (5, -1, 100, "f.png: image size 5x-1 must be positive"),
])
def test_the_message_names_the_source_the_size_and_the_limit(w, h, limit, message):
    with pytest.raises(InputError) as info:
        check_pixels(w, h, limit, "f.png")
    assert str(info.value) == message


def test_no_source_and_another_kind():
    with pytest.raises(InputError) as info:
        check_pixels(3, 3, 8)
    assert str(info.value) == "image of 3x3 pixels exceeds the limit of 8 pixels"
    with pytest.raises(InputError) as info:
        check_pixels(3, 3, 8, "x.pfm", kind="PFM")
    assert str(info.value) == "x.pfm: PFM of 3x3 pixels exceeds the limit of 8 pixels"


def test_every_reader_refuses_with_the_same_form():
    """GT maps, PFM headers, ROS image messages and StereoDepth's pair all use check_pixels."""
    with pytest.raises(InputError, match=rf"^gt\.npy: image of {MAX_GT_PIXELS + 1}x1 pixels exceeds the limit of {MAX_GT_PIXELS} pixels$"):
        as_map(np.broadcast_to(np.float32(0), (1, MAX_GT_PIXELS + 1)), "gt.npy")  # a view: no memory
    pfm = f"Pf\n{MAX_PFM_PIXELS + 1} 1\n-1.0\n".encode()
    with pytest.raises(InputError, match=rf"^d\.pfm: PFM of {MAX_PFM_PIXELS + 1}x1 pixels exceeds the limit of {MAX_PFM_PIXELS} pixels$"):
        decode_pfm(pfm, source="d.pfm")
    msg = SimpleNamespace(height=10, width=10, step=10, encoding="mono8", is_bigendian=0, data=bytes(100))
    with pytest.raises(InputError, match=r"^/left: image of 10x10 pixels exceeds the limit of 99 pixels$"):
        image_to_numpy(msg, "/left", max_pixels=99)
    assert image_to_numpy(msg, "/left", max_pixels=100).shape[:2] == (10, 10)
    img = np.zeros((40, 40), np.uint8)
    with pytest.raises(InputError, match=r"^image of 40x40 pixels exceeds the limit of 1599 pixels$"):
        StereoDepth(backend="sgm", max_pixels=1599).predict(img, img)
