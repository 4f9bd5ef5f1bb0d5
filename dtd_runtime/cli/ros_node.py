"""``dtd-ros-node``: live stereo depth on ROS (:mod:`dtd_runtime.ros.node`).

    dtd-ros-node __ns:=/stereo _model:=dtd.onnx _threads:=2         # ROS 1 (rosrun / roslaunch pass the same)
    ros2 run ... --ros-args -p model:=dtd.onnx                       # ROS 2 (rclpy front end, untested here)

Runs on ROS 1 through rospy when it can be imported, else on ROS 2 through rclpy. Parameters,
topics and diagnostics: docs/ros.md.
"""

from __future__ import annotations

import importlib.util
import sys
from typing import Sequence

from dtd_runtime.errors import UsageError


def front_end() -> str:
    """``"rospy"`` or ``"rclpy"``, whichever this Python can import (ROS 1 first); UsageError for neither."""
    for name in ("rospy", "rclpy"):
        if importlib.util.find_spec(name) is not None:
            return name
    raise UsageError("dtd-ros-node needs ROS: rospy (ROS 1, e.g. Debian's python3-rospy) or rclpy (ROS 2) "
                     "importable by this Python")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "-h" in argv or "--help" in argv:
        print(__doc__.strip())
        return 0
    try:
        name = front_end()
    except UsageError as exc:
        print(f"dtd-ros-node: error: {exc}", file=sys.stderr)
        return exc.exit_code
    if name == "rospy":
        from dtd_runtime.ros.rospy_node import run
    else:
        from dtd_runtime.ros.rclpy_node import run
    try:
        return run(argv)
    except UsageError as exc:
        print(f"dtd-ros-node: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
