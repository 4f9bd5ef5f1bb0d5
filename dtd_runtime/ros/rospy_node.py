"""``dtd-ros-node`` on ROS 1: the rospy front end of :class:`~dtd_runtime.ros.node.DepthNodeCore` (our addition).

Names are relative, so ``__ns:=/stereo`` or remapping places them, as for stereo_image_proc:

* subscribes ``left/image_raw``, ``right/image_raw`` (``sensor_msgs/Image``; with
  ``~image_transport:=compressed`` ``left/image_raw/compressed``, ``right/image_raw/compressed`` as
  ``sensor_msgs/CompressedImage``), synchronised by approximate time within ``~sync_tolerance_ms``,
  and ``left/camera_info``, ``right/camera_info``;
* publishes ``depth``, ``disparity``, ``points``, ``mask`` and ``/diagnostics`` (once a second).

Needs ROS 1's Python packages (rospy, message_filters, sensor_msgs, stereo_msgs, diagnostic_msgs).
"""

from __future__ import annotations

import logging
from typing import Sequence

from dtd_runtime.ros import messages as ros
from dtd_runtime.ros.node import OUTPUTS, DepthNodeCore, NodeParams

log = logging.getLogger(__name__)


class _RosLogHandler(logging.Handler):
    """dtd_runtime's log records to rosout (rospy.loginfo / logwarn / logerr)."""

    def __init__(self, rospy) -> None:
        super().__init__()
        self.rospy = rospy

    def emit(self, record: logging.LogRecord) -> None:
        fn = (self.rospy.logerr if record.levelno >= logging.ERROR else
              self.rospy.logwarn if record.levelno >= logging.WARNING else self.rospy.loginfo)
        fn(self.format(record))


def message_types():
    """The output message classes of ROS 1 (rospy) as :class:`~dtd_runtime.ros.messages.MessageTypes`."""
    from sensor_msgs.msg import Image, PointCloud2, PointField, RegionOfInterest
    from stereo_msgs.msg import DisparityImage

    return ros.MessageTypes(Image=Image, DisparityImage=DisparityImage, PointCloud2=PointCloud2, PointField=PointField,
                            RegionOfInterest=RegionOfInterest, disparity_t_field="T", data=lambda a: a.tobytes())


def diagnostic_array(core: DepthNodeCore, name: str, stamp):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from std_msgs.msg import Header

    level, message, values = core.diagnostics()
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id="dtd-runtime",
                              values=[KeyValue(key=k, value=v) for k, v in values])
    return DiagnosticArray(header=Header(stamp=stamp), status=[status])


def run(argv: Sequence[str] | None = None) -> int:
    """Start the node (``argv``: ROS remapping arguments such as ``__ns:=/stereo``) and spin until shutdown."""
    import message_filters
    import rospy
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image

    rospy.init_node("dtd_depth", argv=list(argv) if argv is not None else None, disable_signals=False)
    handler = _RosLogHandler(rospy)
    handler.setFormatter(logging.Formatter("%(message)s"))
    logging.getLogger("dtd_runtime").addHandler(handler)
    logging.getLogger("dtd_runtime").setLevel(logging.INFO)
    params = NodeParams.from_getter(lambda name, default: rospy.get_param("~" + name, default))
    types = message_types()
    pubs = {name: rospy.Publisher(name, type_, queue_size=2) for name, type_ in
            zip(OUTPUTS, (types.Image, types.DisparityImage, types.PointCloud2, types.Image))}
    diag = rospy.Publisher("/diagnostics", DiagnosticArray, queue_size=2)
    core = DepthNodeCore(params, types, lambda name, msg: pubs[name].publish(msg),
                         now_ns=lambda: rospy.Time.now().to_nsec())
    rospy.on_shutdown(core.close)
    for side in ("left", "right"):
        rospy.Subscriber(f"{side}/camera_info", CameraInfo, lambda msg, side=side: core.on_camera_info(side, msg),
                         queue_size=2)
    compressed = params.image_transport == "compressed"
    subs = [message_filters.Subscriber(f"{side}/image_raw" + ("/compressed" if compressed else ""),
                                       CompressedImage if compressed else Image, queue_size=2)
            for side in ("left", "right")]
    sync = message_filters.ApproximateTimeSynchronizer(subs, queue_size=10, slop=params.sync_tolerance_ms / 1000.0)
    sync.registerCallback(core.on_images)
    name = f"{rospy.get_name()}: depth"
    rospy.Timer(rospy.Duration(1.0), lambda event: diag.publish(diagnostic_array(core, name, rospy.Time.now())))
    rospy.loginfo("dtd-ros-node: %s, %s; subscribing %s, %s", type(core.engine).__name__,
                  getattr(core.engine, "backend", "?"), subs[0].name, subs[1].name)
    rospy.spin()
    core.close()
    return 0
