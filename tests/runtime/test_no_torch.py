"""dtd_runtime imports and runs the SGM path, the ONNX path and dtd-infer with torch blocked."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from dtd_testing.onnx_models import write_model

SCRIPT = textwrap.dedent("""
    import sys
    sys.modules["torch"] = None  # any "import torch" now raises ImportError
    import numpy as np
    import dtd_runtime, dtd_runtime.calibration, dtd_runtime.geometry, dtd_runtime.io.image, dtd_runtime.io
    import dtd_runtime.backends.onnxruntime, dtd_runtime.io.progress, dtd_runtime.sgm, dtd_runtime.stereo, dtd_runtime.cli.infer
    import dtd_runtime.evaluation.datasets, dtd_runtime.evaluation, dtd_runtime.io.outputs, dtd_runtime.evaluation.reporting, dtd_runtime.cli.eval
    from dtd_runtime.stereo import StereoDepth
    from dtd_runtime.calibration import StereoCalibration
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (96, 256), dtype=np.uint8)
    right = np.roll(left, -5, axis=1)
    calib = StereoCalibration.from_focal_baseline(500, 0.1)
    res = StereoDepth(backend="sgm", calibration=calib, sgm_params=None).predict(left, right)
    assert res.mask.any()
    res = StereoDepth(model=sys.argv[1], calibration=calib).predict(left, right)
    assert res.mask.all()
    assert "torch" not in [m for m in sys.modules if sys.modules[m] is not None]
    print("ok")
""")


def test_runtime_without_torch(tmp_path):
    model = write_model(tmp_path / "m.onnx")
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(model)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"


def test_demo_without_torch(tmp_path):
    pytest.importorskip("skimage")
    code = "import sys; sys.modules['torch'] = None; from dtd_runtime.cli.infer import main; sys.exit(main())"
    proc = subprocess.run([sys.executable, "-c", code, "--demo", "--out-dir", str(tmp_path / "demo"), "--backend", "sgm"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "EPE" in proc.stdout


def test_top_level_exports_are_lazy():
    import dtd_runtime

    assert dtd_runtime.StereoDepth.__name__ == "StereoDepth"
    assert dtd_runtime.StereoCalibration.__module__ == "dtd_runtime.calibration.core"
    import pytest

    with pytest.raises(AttributeError):
        dtd_runtime.NoSuchThing  # noqa: B018
