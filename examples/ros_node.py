"""Your own minimal rclpy node (ROS 2) around StereoStream: the subscriber callback never runs the network.

    python examples/ros_node.py     # needs rclpy, message_filters, sensor_msgs, stereo_msgs (not installed here)

The packaged node, with diagnostics, parameters and ROS 1 support, is ``dtd-ros-node`` (docs/ros.md);
this is the same idea in 50 lines to adapt. The callback hands the pair to the stream and returns;
the stream's worker runs the newest pair and publishes it. Not run by the test suite (no ROS 2 here).
"""

import array

import message_filters
import rclpy
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField, RegionOfInterest
from stereo_msgs.msg import DisparityImage

from dtd_runtime import StereoCalibration, StereoDepth, StereoStream, ros

TYPES = ros.MessageTypes(Image=Image, DisparityImage=DisparityImage, PointCloud2=PointCloud2, PointField=PointField,
                         RegionOfInterest=RegionOfInterest, data=lambda a: array.array("B", a.tobytes()))


class DepthNode(Node):
    def __init__(self):
        super().__init__("dtd_depth")
        self.engine = self.stream = None
        self.pubs = {k: self.create_publisher(t, f"dtd/{k}", 2) for k, t in
                     (("depth", Image), ("disparity", DisparityImage), ("points", PointCloud2), ("mask", Image))}
        subs = [message_filters.Subscriber(self, t, n) for t, n in ((Image, "left/image_raw"), (Image, "right/image_raw"),
                (CameraInfo, "left/camera_info"), (CameraInfo, "right/camera_info"))]
        message_filters.ApproximateTimeSynchronizer(subs, 5, 0.005).registerCallback(self.on_pair)

    def on_pair(self, left, right, left_info, right_info):
        if self.stream is None:  # calibration from the first CameraInfo pair
            calibration = StereoCalibration.from_camera_info(left_info, right_info)
            self.engine = StereoDepth(model="dtd.onnx", calibration=calibration)
            self.stream = StereoStream(self.engine, on_result=self.publish)  # the newest pair wins
        self.stream.submit(ros.image_to_numpy(left, "left"), ros.image_to_numpy(right, "right"), payload=left.header)

    def publish(self, r):  # on the stream's worker thread
        if not r.ok:
            self.get_logger().warning(f"pair skipped: {r.error}")
            return
        depth = r.result
        msgs = ros.result_messages(depth.disparity, depth.mask, depth.depth, r.payload, self.engine.calibration, TYPES,
                                   colors=depth.left_rgb)
        for name, msg in msgs.items():
            self.pubs[name].publish(msg)


if __name__ == "__main__":
    rclpy.init()
    rclpy.spin(DepthNode())
