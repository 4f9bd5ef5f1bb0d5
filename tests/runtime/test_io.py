"""PFM round trips and atomic writes."""

from __future__ import annotations

import numpy as np
import pytest

from dtd_runtime.errors import InputError, OutputError
from dtd_runtime.io.files import atomic_output, decode_pfm, read_pfm, write_bytes_atomic
from dtd_runtime.io.outputs import encode_pfm


@pytest.mark.parametrize("shape", [(4, 5), (3, 7, 3), (1, 1)])
def test_pfm_round_trip(tmp_path, shape):
    arr = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    arr.flat[0] = np.inf
    write_bytes_atomic(tmp_path / "x.pfm", encode_pfm(arr))
    back = read_pfm(tmp_path / "x.pfm")
    np.testing.assert_array_equal(back, arr)


def test_pfm_big_endian_and_scale_sign_only():
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    data = b"Pf\n3 2\n0.00392\n" + np.flipud(arr).astype(">f4").tobytes()
    np.testing.assert_array_equal(decode_pfm(data), arr)
    # Middlebury writes -1/255: the magnitude must not rescale the values
    data = b"Pf\n3 2\n-0.003921569\n" + np.flipud(arr).astype("<f4").tobytes()
    np.testing.assert_array_equal(decode_pfm(data), arr)


@pytest.mark.parametrize("data", [b"", b"P6\n3 2\n255\n", b"Pf\n3 2\n-1.0\n" + b"\0" * 8,
                                  b"Pf\n0 2\n-1.0\n", b"Pf\n100000 100000\n-1.0\n", b"Pf\n3 2\n0\n" + b"\0" * 24])
def test_pfm_bad_inputs(data):
    with pytest.raises(InputError):
        decode_pfm(data)


def test_atomic_output_leaves_nothing_on_failure(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_output(tmp_path / "a.bin") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_atomic_output_missing_folder(tmp_path):
    with pytest.raises(OutputError):
        encode = encode_pfm(np.zeros((2, 2), np.float32))
        with atomic_output(tmp_path / "nope" / "a.pfm") as tmp:
            tmp.write_bytes(encode)
