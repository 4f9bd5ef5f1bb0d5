"""A minimal rclpy node (ROS 2 Humble or later): depth from a synchronised stereo pair and its camera_info.

    python examples/ros_node.py     # needs rclpy, message_filters, sensor_msgs, stereo_msgs (not installed here)

Not run by the test suite (no ROS 2 here). It predicts inside the subscriber callback, so a slow
network blocks the node's other callbacks while a pair runs; frames queue behind it.
"""

import array

import message_filters
import rclpy
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField, RegionOfInterest
from stereo_msgs.msg import DisparityImage

from dtd_runtime import StereoCalibration, StereoDepth, ros

TYPES = ros.MessageTypes(Image=Image, DisparityImage=DisparityImage, PointCloud2=PointCloud2, PointField=PointField,
                         RegionOfInterest=RegionOfInterest, data=lambda a: array.array("B", a.tobytes()))


class DepthNode(Node):
    def __init__(self):
        super().__init__("dtd_depth")
        self.engine, self.pubs = None, {k: self.create_publisher(t, f"/dtd/{k}", 2) for k, t in
                                        (("depth", Image), ("disparity", DisparityImage), ("points", PointCloud2), ("mask", Image))}
        subs = [message_filters.Subscriber(self, t, n) for t, n in ((Image, "left/image_raw"), (Image, "right/image_raw"),
                (CameraInfo, "left/camera_info"), (CameraInfo, "right/camera_info"))]
        message_filters.ApproximateTimeSynchronizer(subs, 5, 0.005).registerCallback(self.on_pair)

    def on_pair(self, left, right, left_info, right_info):
        if self.engine is None:   # calibration from the first CameraInfo pair
            calib = StereoCalibration.from_camera_info(left_info, right_info)
            self.engine = StereoDepth(model="dtd.onnx", calibration=calib)
        r = self.engine.predict(ros.image_to_numpy(left, "left"), ros.image_to_numpy(right, "right"))
        msgs = ros.result_messages(r.disparity, r.mask, r.depth, left.header, self.engine.calibration, TYPES,
                                   colors=r.left_rgb)
        for name, msg in msgs.items():
            self.pubs[name].publish(msg)


if __name__ == "__main__":
    rclpy.init()
    rclpy.spin(DepthNode())
