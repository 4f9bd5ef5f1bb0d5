"""examples/: embed.py and batch.py run as users run them; ros_node.py (rclpy, not installed here) compiles."""

from __future__ import annotations

import py_compile
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"


def _run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True,
                          timeout=300, cwd=REPO)


def _pairs(tmp_path: Path, shift: int = 6, names=("a", "b")) -> tuple[Path, Path]:
    """Folders of textured pairs whose right image is the left shifted by ``shift`` px."""
    rng = np.random.default_rng(1)
    left_dir, right_dir = tmp_path / "L", tmp_path / "R"
    left_dir.mkdir(), right_dir.mkdir()
    for name in names:
        texture = cv2.GaussianBlur(rng.integers(0, 255, (120, 420), dtype=np.uint8), (3, 3), 0)
        cv2.imwrite(str(left_dir / f"{name}.png"), texture[:, :400])  # right[x - shift] == left[x]
        cv2.imwrite(str(right_dir / f"{name}.png"), texture[:, shift:shift + 400])
    return left_dir, right_dir


def test_embed_runs_a_loop_of_pairs(tmp_path):
    left_dir, right_dir = _pairs(tmp_path)
    (left_dir / "c.png").write_bytes(b"not an image")  # a bad pair: logged, the loop goes on
    (right_dir / "c.png").write_bytes(b"not an image")
    done = _run("embed.py", "--left-dir", str(left_dir), "--right-dir", str(right_dir), "--focal", "600",
                "--baseline", "0.3")
    assert done.returncode == 0, done.stderr
    assert "2 pairs" in done.stderr and "c: skipped" in done.stderr
    # disparity 6 px -> depth = 600 * 0.3 / 6 = 30 m
    assert "median depth 30.00 m" in done.stderr


def test_embed_synthetic(tmp_path):
    done = _run("embed.py", "--synthetic", "2")
    assert done.returncode == 0, done.stderr
    assert "2 pairs" in done.stderr


def test_batch_writes_depth_and_kitti_disparity(tmp_path):
    left_dir, right_dir = _pairs(tmp_path)
    out = tmp_path / "out"
    done = _run("batch.py", str(left_dir), str(right_dir), str(out), "--focal", "600", "--baseline", "0.3")
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["a_depth.npy", "a_disparity.png", "b_depth.npy",
                                                     "b_disparity.png"]
    depth = np.load(out / "a_depth.npy")
    disp = cv2.imread(str(out / "a_disparity.png"), cv2.IMREAD_UNCHANGED)
    assert disp.dtype == np.uint16 and depth.shape == disp.shape
    valid = disp > 0
    assert valid.mean() > 0.5  # SGM leaves its search range (128 px) at the left edge invalid
    assert np.median(disp[valid] / 256.0) == 6.0
    assert np.allclose(depth[valid], 600 * 0.3 / (disp[valid] / 256.0), rtol=1e-2)


def test_batch_needs_a_calibration(tmp_path):
    left_dir, right_dir = _pairs(tmp_path)
    done = _run("batch.py", str(left_dir), str(right_dir), str(tmp_path / "out"))
    assert done.returncode == 2 and "--calib FILE or --focal and --baseline" in done.stderr


def test_ros_node_compiles():
    py_compile.compile(str(EXAMPLES / "ros_node.py"), doraise=True)
