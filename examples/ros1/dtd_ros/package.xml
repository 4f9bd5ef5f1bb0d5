<?xml version="1.0"?>
<!-- A thin ROS 1 package so that roslaunch / rosrun find dtd-ros-node: put this folder on ROS_PACKAGE_PATH.
     The node itself is the pip-installed dtd-runtime (console script dtd-ros-node). -->
<package format="2">
  <name>dtd_ros</name>
  <version>0.1.0</version>
  <description>roslaunch and rosrun entry for dtd-runtime's dtd-ros-node (stereo depth)</description>
  <maintainer email="dtd-runtime@example.invalid">dtd-runtime</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>rospy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>stereo_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>message_filters</exec_depend>
</package>
