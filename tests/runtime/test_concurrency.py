"""8 threads sharing one StereoDepth, 50 calls each: every result identical to the serial call."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from dtd_testing.onnx_models import write_model
from dtd_runtime.calibration import StereoCalibration
from dtd_runtime.sgm import SGMParams
from dtd_runtime.stereo import StereoDepth

THREADS, CALLS, PAIRS = 8, 50, 12
CALIB = StereoCalibration.from_focal_baseline(500.0, 0.1)


def _pairs(height: int, width: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(7)
    out = []
    for i in range(PAIRS):
        base = rng.integers(0, 256, (height, width + 8, 3), dtype=np.uint8)
        out.append((base[:, 8:].copy(), base[:, 8 - 1 - i % 6:width + 8 - 1 - i % 6].copy()))
    return out


def _hammer(engine: StereoDepth, pairs) -> None:
    """Serial results first, then THREADS threads x CALLS calls started together; compare every one."""
    serial = [engine.predict(left, right) for left, right in pairs]
    assert all(r.mask.mean() > 0.1 for r in serial)  # the comparisons below are about real disparities
    barrier = threading.Barrier(THREADS)
    mismatches: list[tuple[int, int]] = []
    errors: list[BaseException] = []
    done = [0] * THREADS

    def work(worker: int) -> None:
        try:
            barrier.wait()
            for call in range(CALLS):
                i = (worker * 5 + call * 7) % len(pairs)
                res = engine.predict(*pairs[i])
                ref = serial[i]
                if not (np.array_equal(res.disparity, ref.disparity) and np.array_equal(res.mask, ref.mask)
                        and np.array_equal(res.depth, ref.depth)):
                    mismatches.append((worker, call))
                done[worker] += 1
        except BaseException as exc:  # collected for the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(w,)) for w in range(THREADS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not errors, errors[:3]
    assert done == [CALLS] * THREADS
    assert not mismatches, f"{len(mismatches)} of {THREADS * CALLS} calls differ from serial, e.g. {mismatches[:3]}"


def test_sgm_shared_by_8_threads():
    engine = StereoDepth(backend="sgm", calibration=CALIB, sgm_params=SGMParams(num_disparities=16))
    _hammer(engine, _pairs(48, 160))


@pytest.mark.parametrize("backend", ["onnx", "openvino"])
def test_onnx_shared_by_8_threads(tmp_path, backend):
    if backend == "openvino":
        pytest.importorskip("openvino")
    model = write_model(tmp_path / "absdiff.onnx", 48, 96, kind="absdiff", scale=30.0)
    engine = StereoDepth(model=model, backend=backend, calibration=CALIB, threads=2)
    _hammer(engine, _pairs(60, 120))


@pytest.mark.slow
def test_real_tiny_dtd_export_shared_by_8_threads(tmp_path):
    """The same with a real (random-weight) DTD export from dtd_testing/onnx_tiny.py."""
    from dtd_testing.onnx_tiny import export_tiny_model  # needs torch: imported only here

    model = export_tiny_model(tmp_path)
    engine = StereoDepth(model=model, calibration=CALIB, threads=2)
    _hammer(engine, _pairs(64, 96))
