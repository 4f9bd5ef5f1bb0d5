"""``dtd-ros-node`` on ROS 2: the rclpy front end of :class:`~dtd_runtime.ros.node.DepthNodeCore` (our addition).

Untested here: rclpy cannot be installed on the machines this package is built on. Its message
handling is the shared core (:mod:`dtd_runtime.ros.node`), which is tested against a real ROS 1
master. Same topics and parameters as the ROS 1 front end (:mod:`dtd_runtime.ros.rospy_node`).
"""

from __future__ import annotations

import array
from typing import Sequence

from dtd_runtime.ros import messages as ros
from dtd_runtime.ros.node import OUTPUTS, DepthNodeCore, NodeParams


def run(argv: Sequence[str] | None = None) -> int:
    import message_filters
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.node import Node
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField, RegionOfInterest
    from stereo_msgs.msg import DisparityImage

    rclpy.init(args=list(argv) if argv is not None else None)
    node = Node("dtd_depth")
    defaults = NodeParams()
    params = NodeParams.from_getter(
        lambda name, default: node.declare_parameter(name, getattr(defaults, name)).value)
    types = ros.MessageTypes(Image=Image, DisparityImage=DisparityImage, PointCloud2=PointCloud2, PointField=PointField,
                             RegionOfInterest=RegionOfInterest, data=lambda a: array.array("B", a.tobytes()))
    pubs = {name: node.create_publisher(t, name, 2) for name, t in
            zip(OUTPUTS, (Image, DisparityImage, PointCloud2, Image))}
    diag = node.create_publisher(DiagnosticArray, "/diagnostics", 2)
    core = DepthNodeCore(params, types, lambda name, msg: pubs[name].publish(msg),
                         now_ns=lambda: node.get_clock().now().nanoseconds)
    for side in ("left", "right"):
        node.create_subscription(CameraInfo, f"{side}/camera_info",
                                 lambda msg, side=side: core.on_camera_info(side, msg), 2)
    compressed = params.image_transport == "compressed"
    subs = [message_filters.Subscriber(node, CompressedImage if compressed else Image,
                                       f"{side}/image_raw" + ("/compressed" if compressed else ""))
            for side in ("left", "right")]
    sync = message_filters.ApproximateTimeSynchronizer(subs, 10, params.sync_tolerance_ms / 1000.0)
    sync.registerCallback(core.on_images)

    def publish_diagnostics():
        level, message, values = core.diagnostics()
        status = DiagnosticStatus(level=bytes([level]), name=f"{node.get_name()}: depth", message=message,
                                  hardware_id="dtd-runtime", values=[KeyValue(key=k, value=v) for k, v in values])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = node.get_clock().now().to_msg()
        diag.publish(msg)

    node.create_timer(1.0, publish_diagnostics)
    try:
        rclpy.spin(node)
    finally:
        core.close()
        node.destroy_node()
        rclpy.shutdown()
    return 0
