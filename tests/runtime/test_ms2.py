"""KAIST MS2: the calib.npy reader, safe against a pickle with code.

The fixture (:func:`dtd_testing.ms2.write_ms2`) is a ray-cast rectified pair: fx 600 px, baseline
0.3 m (stored as T_rgbR = -300 mm), planes at 3, 8 and 20 m, sparse GT (30 % of the pixels).
"""

from __future__ import annotations

import io
import pickle

import numpy as np
import pytest

from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.calibration.formats import load_calib_npy, read_ms2
from dtd_runtime.errors import CalibrationError
from dtd_testing import ms2 as fixture

FX = fixture.FX_PX


# --------------------------------------------------------------------------- the calib.npy reader


def test_a_calib_npy_round_trips_and_gives_metres(tmp_path):
    values = fixture.calib_dict()
    np.save(tmp_path / "calib.npy", values, allow_pickle=True)
    loaded = load_calib_npy(tmp_path / "calib.npy")
    assert sorted(loaded) == sorted(values)
    for key, arr in values.items():
        np.testing.assert_array_equal(loaded[key], arr)
    fields = read_ms2(tmp_path / "calib.npy")
    assert values["T_rgbR"][0] == -300.0  # millimetres in the file ...
    assert fields["baseline"] == pytest.approx(0.3, rel=1e-12)  # ... metres out: |T[0]| / 1000
    assert fields["fx"] == FX and fields["cx"] == values["K_rgbL"][0, 2] and fields["doffs"] == 0.0
    calib = StereoCalibration.from_file(tmp_path / "calib.npy")  # detected by content
    assert (calib.fx, calib.baseline) == (FX, pytest.approx(0.3, rel=1e-12))
    assert read_ms2(tmp_path / "calib.npy", "thr")["fx"] == pytest.approx(0.4 * FX)


def test_numpy_1_and_numpy_2_pickles_are_both_read(tmp_path):
    np.save(tmp_path / "native.npy", {"K_rgbL": np.eye(3)}, allow_pickle=True)
    native = (tmp_path / "native.npy").read_bytes()
    written = b"numpy._core.multiarray" if int(np.__version__.split(".")[0]) >= 2 else b"numpy.core.multiarray"
    assert written in native  # what this numpy writes
    arr = np.empty((), dtype=object)
    arr[()] = {"K_rgbL": np.arange(1.0, 10.0).reshape(3, 3), "T_rgbR": np.array([-250.0, 1.0, 0.5], np.float32),
               "scale": np.float64(2.5)}
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "|O", "fortran_order": False, "shape": ()})
    payload = pickle.dumps(arr, protocol=3)  # GLOBAL opcodes: the module is plain text
    for module in (b"numpy.core.multiarray", b"numpy._core.multiarray"):
        spelled = payload.replace(b"numpy._core.multiarray", module).replace(b"numpy.core.multiarray", module)
        assert spelled.count(module) >= 1
        (tmp_path / "c.npy").write_bytes(header.getvalue() + spelled)
        loaded = load_calib_npy(tmp_path / "c.npy")
        np.testing.assert_array_equal(loaded["K_rgbL"], np.arange(1.0, 10.0).reshape(3, 3))
        assert loaded["T_rgbR"].dtype == np.float32 and float(loaded["scale"]) == 2.5
        assert read_ms2(tmp_path / "c.npy")["baseline"] == pytest.approx(0.25)


class _Payload:
    """Unpickles to ``call(*args)``: what a crafted calib.npy would run."""

    def __init__(self, call, args):
        self.call, self.args = call, args

    def __reduce__(self):
        return self.call, self.args


@pytest.mark.parametrize("payload", ["open", "numpy.save", "nested"])
def test_a_calib_npy_with_code_is_refused_and_never_run(tmp_path, payload):
    marker = tmp_path / "marker.npy"
    evil = {"open": _Payload(open, (str(marker), "w")),
            "numpy.save": _Payload(np.save, (str(marker), np.zeros(1))),  # a numpy callable is no better
            "nested": np.array([_Payload(open, (str(marker), "w"))], dtype=object)}[payload]
    path = tmp_path / "calib.npy"
    np.save(path, {"K_rgbL": np.eye(3), "T_rgbR": evil}, allow_pickle=True)
    np.load(path, allow_pickle=True).item()  # what the official dataloader does: it runs the payload
    assert marker.exists()
    marker.unlink()
    with pytest.raises(CalibrationError) as err:
        load_calib_npy(path)
    message = str(err.value)
    assert str(path) in message and "is not allowed" in message and "\n" not in message
    with pytest.raises(CalibrationError):
        StereoCalibration.from_file(path)
    assert not marker.exists()


@pytest.mark.parametrize("content, message", [
    ({"K_rgbL": "not an array"}, "holds str, expected a numeric array"),
    ({"K_rgbL": np.array(["a", "b"], dtype=object)}, "array of object"),
    ({3: np.eye(3)}, "expected str keys"),
    ([np.eye(3)], "holds list, expected the dict"),
    ({"K_rgbL": np.zeros(5000)}, "more than any calibration matrix"),
])
def test_a_calib_npy_of_other_content_is_refused(tmp_path, content, message):
    wrapped = np.empty((), dtype=object)  # as np.save wraps a dict
    wrapped[()] = content
    np.save(tmp_path / "calib.npy", wrapped, allow_pickle=True)
    with pytest.raises(CalibrationError, match=message):
        load_calib_npy(tmp_path / "calib.npy")


def test_bad_calib_files_name_the_file(tmp_path):
    np.save(tmp_path / "plain.npy", np.eye(3))  # a numeric array, not the dict
    np.save(tmp_path / "calib.npy", fixture.calib_dict(), allow_pickle=True)
    full = (tmp_path / "calib.npy").read_bytes()
    (tmp_path / "trunc.npy").write_bytes(full[: len(full) // 2])
    np.save(tmp_path / "metres.npy", {**fixture.calib_dict(), "T_rgbR": np.array([-0.3, 0, 0])}, allow_pickle=True)
    np.save(tmp_path / "nokey.npy", {"K_nirL": np.eye(3)}, allow_pickle=True)
    for name, message in (("plain.npy", "expected the pickled dict"), ("trunc.npy", "truncated"),
                          ("metres.npy", "in millimetres"), ("nokey.npy", "no K_rgbL"),
                          ("missing.npy", "No such file")):
        with pytest.raises(CalibrationError, match=message) as err:
            read_ms2(tmp_path / name)
        assert name in str(err.value)
