"""dtd-ros-node against a real ROS 1 master on loopback (rosmaster, rospy): known depth, the newest frame, no
backlog, a bad image, a publisher restart.

ROS 1's Python packages are Debian's, for /usr/bin/python3: the tests run the node and the camera in
the venv .ci/run makes (``dtd_testing.ros1.ROS_VENV``, or ``DTD_ROS_PYTHON``). Without it the tests skip here and fail
under CI (``CI`` / ``DTD_REQUIRE_FIXTURES``), as missing fixtures do.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from dtd_testing.ros1 import ROS_PYTHON
from tests.fixtures import fixtures_required

REPO = Path(__file__).resolve().parents[2]
RATE = 10.0  # Hz, the camera


def ros_python() -> str:
    probe = "import rospy, message_filters, rosgraph, dtd_runtime, diagnostic_msgs.msg, stereo_msgs.msg"
    ok = ROS_PYTHON.is_file() and subprocess.run([str(ROS_PYTHON), "-c", probe], capture_output=True,
                                                 timeout=120).returncode == 0
    if not ok:
        why = (f"no ROS 1 Python at {ROS_PYTHON} (apt-get install ros-core python3-rospy ...; "
               f"/usr/bin/python3 -m venv --system-site-packages {ROS_PYTHON.parents[1]}; pip install -e . into it: see .ci/run)")
        if fixtures_required():
            pytest.fail(why, pytrace=False)
        pytest.skip(why)
    return str(ROS_PYTHON)


def age_bound(diag: dict) -> float:
    """The longest inference plus two frame periods (one in the time synchroniser, one waiting for the
    worker), plus 0.4 s for the node's decoding and publishing and the ROS transport of 600 KB a frame on
    two cores; a backlog at 10 Hz and ~1 s a pair grows by ~0.9 s per second."""
    return float(diag["latency max (s)"]) + 2 / RATE + 0.4


def run_rig(*args: str, timeout: float = 240) -> dict:
    done = subprocess.run([ros_python(), "-m", "dtd_testing.ros1", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def slow_run():
    """SGM over 640x480 with 256 disparities (about 1 s a pair on two cores) and a 10 Hz camera for 10 s;
    frame 40 is a bad image, the camera's publishers restart before frame 70."""
    return run_rig("--rate", str(RATE), "--seconds", "10", "--bad-at", "40", "--restart-at", "70",
                   "--node", "_backend:=sgm", "_num_disparities:=256", "_threads:=2")


def test_depth_of_the_rig_comes_back_within_its_tolerance(slow_run):
    assert slow_run["node_alive"], slow_run["node_log"]
    assert slow_run["planes"], "no depth message came back: " + slow_run["node_log"]
    for plane in slow_run["planes"]:  # the tolerance of the synthetic rig's calibration test
        assert plane["pixels"] > 1000 and plane["median_rel"] < 0.03 and plane["share_within_3pct"] > 0.9, plane


def test_the_node_keeps_up_with_the_newest_frame(slow_run):
    depth, diag = slow_run["depth"], slow_run["diagnostics"]
    latency_p90 = float(diag["latency p90 (s)"])
    assert 0.2 < latency_p90 < 5, diag  # a slow engine, as on a vehicle
    assert len(depth) >= 5 and int(diag["dropped"]) > len(depth)  # most frames are dropped, not queued
    ages = [d["age"] for d in depth]
    # for the whole run (age_bound)
    assert max(ages) < age_bound(diag), (ages, diag)
    third = max(1, len(ages) // 3)
    assert sum(ages[-third:]) / third < sum(ages[:third]) / third + 0.5, ages
    # every received pair is published, dropped, failed, or waited for camera_info
    counts = {k: int(diag[k]) for k in ("received", "published", "dropped", "failed", "waiting for camera_info")}
    assert counts["received"] - counts["published"] - counts["dropped"] - counts["failed"] - \
        counts["waiting for camera_info"] in (0, 1), counts  # one may still be running


def test_a_queue_of_frames_breaks_the_age_bound():
    """The bound's margin: the same camera and engine with a FIFO of pairs instead of the newest pair
    falls seconds behind, far past the bound the default policy keeps."""
    r = run_rig("--rate", str(RATE), "--seconds", "8", "--settle", "1", "--node", "_backend:=sgm",
                "_num_disparities:=256", "_policy:=queue", "_max_pending:=1000")
    ages = [d["age"] for d in r["depth"]]
    assert max(ages) > 3 * age_bound(r["diagnostics"]), ages


def test_a_bad_image_is_counted_and_the_node_answers_after_it(slow_run):
    diag = slow_run["diagnostics"]
    assert int(diag["failed"]) == 1, diag
    assert slow_run["answered_after_bad"] >= 1
    assert "ImageDecodeError" in slow_run["node_log"] or "skipped" in slow_run["node_log"], slow_run["node_log"]


def test_the_node_resumes_when_the_publisher_restarts(slow_run):
    assert slow_run["answered_after_restart"] >= 1, slow_run["node_log"]


def test_without_camera_info_the_node_waits_and_says_so_once():
    r = run_rig("--rate", str(RATE), "--seconds", "2", "--settle", "1", "--no-info",
                "--node", "_backend:=sgm", "_num_disparities:=64")
    assert r["node_alive"] and not r["depth"]
    assert r["node_log"].count("waiting for camera_info") == 1, r["node_log"]
    assert int(r["diagnostics"]["waiting for camera_info"]) > 0 and r["diagnostics"]["level"] == 1


def test_a_calibration_file_overrides_camera_info(tmp_path):
    """~calib: the rig's OpenCV YAML instead of its camera_info (which is not published)."""
    yaml_path = tmp_path / "rig.yml"
    done = subprocess.run([ros_python(), "-c", "import sys; from dtd_testing import synthetic; "
                           "synthetic.write_opencv_yaml(sys.argv[1], synthetic.default_rig())", str(yaml_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr
    r = run_rig("--rate", "5", "--seconds", "3", "--no-info", "--node", "_backend:=sgm", "_num_disparities:=128",
                f"_calib:={yaml_path}")
    assert r["planes"], r["node_log"]
    for plane in r["planes"]:
        assert plane["median_rel"] < 0.03, plane
