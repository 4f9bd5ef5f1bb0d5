"""A real ROS 1 master, dtd-ros-node and a synthetic stereo camera on loopback; run with a Python that has rospy.

    ~/.cache/dtd-runtime/ros-venv/bin/python -m dtd_testing.ros1 --rate 10 --seconds 8 --node _backend:=sgm _num_disparities:=64

Starts ``rosmaster`` on a free loopback port, ``dtd-ros-node`` under ``/stereo`` with the given
private parameters, then publishes the synthetic rig's raw pair and its camera_info pair at
``--rate`` Hz (header stamps = ROS time at publishing) for ``--seconds``, and records every
``/stereo/depth`` message (its age at receipt: ROS time minus its header stamp) and the last
``/diagnostics`` status. ``--bad-at K``: frame K's left image has data shorter than step x height (then a pause, so that
the node runs that pair instead of dropping it for a newer one).
``--restart-at K``: the camera publisher is torn down and made anew before frame K. Prints one
JSON object (tests/ros/test_ros1_node.py and benchmarks/ros_node.py read it); both processes are
stopped at the end, whatever happened.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from dtd_testing import synthetic

#: the venv .ci/run makes with Debian's python3, which sees ROS 1's packages (outside the repository,
#: so that no third-party code lies in the tree); DTD_ROS_PYTHON names another Python
ROS_VENV = Path(os.environ.get("DTD_ROS_VENV", Path.home() / ".cache" / "dtd-runtime" / "ros-venv"))
ROS_PYTHON = Path(os.environ.get("DTD_ROS_PYTHON", ROS_VENV / "bin" / "python"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_master(uri: str, timeout: float) -> None:
    import rosgraph

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            rosgraph.Master("/dtd_rig", master_uri=uri).getPid()
            return
        except Exception:  # noqa: BLE001 - not up yet
            time.sleep(0.1)
    raise RuntimeError(f"rosmaster at {uri} did not come up in {timeout} s")


def _messages(rig, left, right):
    """(left Image, right Image, left CameraInfo, right CameraInfo) of the rig, stamps filled in later."""
    from sensor_msgs.msg import CameraInfo, Image

    images = [Image(height=img.shape[0], width=img.shape[1], encoding="mono8", is_bigendian=0, step=img.shape[1],
                    data=img.tobytes()) for img in (left, right)]
    infos = [CameraInfo(height=rig.size[1], width=rig.size[0], distortion_model=i["distortion_model"], D=i["d"],
                        K=i["k"], R=i["r"], P=i["p"]) for i in synthetic.camera_infos(rig)]
    for msg, frame in zip((*images, *infos), ("left_optical", "right_optical") * 2):
        msg.header.frame_id = frame
    return (*images, *infos)


def plane_errors(depth: np.ndarray, rig) -> list[dict]:
    """Per plane of the scene: valid pixels and the median relative depth error against the truth."""
    import cv2

    z_true, plane = synthetic.true_rectified_depth(rig)
    valid = np.isfinite(depth) & (depth > 0)
    out = []
    for i, pl in enumerate(synthetic.PLANES):
        region = cv2.erode(((plane == i) & valid).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        rel = np.abs(depth[region] - z_true[region]) / z_true[region]
        out.append({"z": pl.z, "pixels": int(region.sum()),
                    "median_rel": float(np.median(rel)) if region.any() else None,
                    "share_within_3pct": float(np.mean(rel < 0.03)) if region.any() else None})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--settle", type=float, default=3.0, help="s to wait for the node's last result")
    p.add_argument("--bad-at", type=int, default=-1)
    p.add_argument("--pause-after-bad", type=float, default=2.5,
                   help="s without frames after the bad one, so that the node runs it rather than drops it")
    p.add_argument("--restart-at", type=int, default=-1)
    p.add_argument("--no-info", action="store_true", help="publish no camera_info")
    p.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    p.add_argument("--node", nargs="*", default=[], help="the node's arguments (_param:=value, remappings)")
    p.add_argument("--node-command", default=f"{sys.executable} -m dtd_runtime.cli.ros_node")
    args = p.parse_args(argv)

    port = free_port()
    uri = f"http://127.0.0.1:{port}"
    env = {**os.environ, "ROS_MASTER_URI": uri, "ROS_IP": "127.0.0.1", "ROS_HOME": os.environ.get(
        "ROS_HOME", str(Path(os.environ.get("TMPDIR", "/tmp")) / f"dtd-ros-{port}"))}
    os.environ.update(env)
    procs = []
    record: dict = {"master": uri, "rate": args.rate, "size": list(args.size)}
    try:
        procs.append(subprocess.Popen(["rosmaster", "--core", "-p", str(port)], env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        _wait_for_master(uri, 30)
        node_log = open(Path(env["ROS_HOME"]).with_suffix(".node.log"), "w+")
        procs.append(subprocess.Popen([*args.node_command.split(), "__ns:=/stereo", "__name:=dtd_depth", *args.node],
                                      env=env, stdout=node_log, stderr=subprocess.STDOUT))
        record.update(run_camera(args))
        time.sleep(0.2)
        record["node_alive"] = procs[-1].poll() is None
        node_log.flush()
        node_log.seek(0)
        record["node_log"] = node_log.read()[-4000:]
    finally:
        for proc in reversed(procs):
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
    print(json.dumps(record))
    return 0


def run_camera(args) -> dict:
    import rospy
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import CameraInfo, Image

    rospy.init_node("dtd_rig", disable_signals=True)
    rig = synthetic.default_rig() if tuple(args.size) == (640, 480) else _scaled(args.size)
    left, right = synthetic.render_pair(rig)
    lmsg, rmsg, linfo, rinfo = _messages(rig, left, right)
    got: list[dict] = []
    first_depth: list[np.ndarray] = []
    diag: dict = {}

    def on_depth(msg):
        age = (rospy.Time.now() - msg.header.stamp).to_sec()
        got.append({"stamp": msg.header.stamp.to_sec(), "age": age, "received": time.monotonic()})
        if not first_depth:
            first_depth.append(np.frombuffer(msg.data, np.float32).reshape(msg.height, msg.width).copy())

    def on_diag(msg):
        for status in msg.status:
            if status.name.endswith(": depth"):
                diag.clear()
                diag.update({"level": int(status.level), "message": status.message,
                             **{kv.key: kv.value for kv in status.values}})

    rospy.Subscriber("/stereo/depth", Image, on_depth, queue_size=50)
    rospy.Subscriber("/diagnostics", DiagnosticArray, on_diag, queue_size=10)

    def publishers():
        return [rospy.Publisher(f"/stereo/{name}", t, queue_size=2) for name, t in
                (("left/image_raw", Image), ("right/image_raw", Image), ("left/camera_info", CameraInfo),
                 ("right/camera_info", CameraInfo))]

    pubs = publishers()
    deadline = time.monotonic() + 20
    while any(p.get_num_connections() == 0 for p in pubs) and time.monotonic() < deadline:
        time.sleep(0.05)  # the node has subscribed to all four
    if args.no_info:
        for pub in pubs[2:]:
            pub.unregister()
    period = 1.0 / args.rate
    frames = int(round(args.seconds * args.rate))
    sent, bad_stamp, t_start = [], None, time.monotonic()
    for k in range(frames):
        if k == args.restart_at:
            for pub in pubs if not args.no_info else pubs[:2]:
                pub.unregister()
            pubs = publishers()
            while any(p.get_num_connections() == 0 for p in pubs) and time.monotonic() < deadline + 40:
                time.sleep(0.05)
        stamp = rospy.Time.now()
        for msg in (lmsg, rmsg, linfo, rinfo):
            msg.header.stamp = stamp
        left_out = lmsg
        if k == args.bad_at:  # data shorter than step x height
            left_out = Image(header=lmsg.header, height=lmsg.height, width=lmsg.width, encoding="mono8",
                             is_bigendian=0, step=lmsg.step, data=lmsg.data[: len(lmsg.data) // 2])
            bad_stamp = stamp.to_sec()
        if not args.no_info:
            pubs[2].publish(linfo)
            pubs[3].publish(rinfo)
        pubs[0].publish(left_out)
        pubs[1].publish(rmsg)
        sent.append(stamp.to_sec())
        if k == args.bad_at:
            time.sleep(args.pause_after_bad)
            t_start += args.pause_after_bad
        next_t = t_start + (k + 1) * period
        time.sleep(max(0.0, next_t - time.monotonic()))
    published_for = time.monotonic() - t_start
    time.sleep(args.settle)
    stamps = [g["stamp"] for g in got]
    out = {"frames": frames, "publish_seconds": published_for, "sent_first": sent[0], "sent_last": sent[-1],
           "depth": got, "diagnostics": dict(diag), "bad_stamp": bad_stamp,
           "answered_after_bad": sum(s > bad_stamp for s in stamps) if bad_stamp is not None else None,
           "answered_after_restart": (sum(s > sent[args.restart_at] for s in stamps)
                                      if 0 <= args.restart_at < frames else None),
           "planes": plane_errors(first_depth[0], rig) if first_depth else []}
    rospy.signal_shutdown("done")
    return out


def _scaled(size):
    base = synthetic.default_rig()
    K1, K2 = base.K1.copy(), base.K2.copy()
    for K in (K1, K2):
        K[0] *= size[0] / base.size[0]
        K[1] *= size[1] / base.size[1]
    return synthetic.Rig(K1, base.D1, K2, base.D2, base.R, base.T, size=tuple(size))


if __name__ == "__main__":
    raise SystemExit(main())
