"""ROS: sensor_msgs conversions (:mod:`.messages`) and stereo depth over a bag (:func:`process_bag`).

Bags are read and written with the pure-Python ``rosbags`` package (extra ``[ros]``), imported
only when a bag is opened; :mod:`.messages` needs no ROS package at all.
"""

from dtd_runtime.ros.bag import BagKind, bag_kind, require_rosbags
from dtd_runtime.ros.messages import (MessageTypes, UnsupportedEncodingError, image_to_numpy, message_to_numpy,
                                      result_messages, stamp_ns)
from dtd_runtime.ros.process import BagSummary, process_bag
from dtd_runtime.ros.sync import SkippedPair, match_stamps

__all__ = ["BagKind", "BagSummary", "MessageTypes", "SkippedPair", "UnsupportedEncodingError", "bag_kind",
           "image_to_numpy", "match_stamps", "message_to_numpy", "process_bag", "require_rosbags", "result_messages",
           "stamp_ns"]
