<!-- dtd-ros-node under your camera's namespace: ROS_PACKAGE_PATH=$PWD/examples/ros1:$ROS_PACKAGE_PATH roslaunch dtd_ros dtd_depth.launch ns:=/stereo model:=/path/dtd.onnx
     It subscribes <ns>/left/image_raw, <ns>/right/image_raw, <ns>/left/camera_info, <ns>/right/camera_info and
     publishes <ns>/depth, <ns>/disparity, <ns>/points, <ns>/mask and /diagnostics (docs/ros.md). -->
<launch>
  <arg name="ns" default="/stereo"/>
  <arg name="model" default=""/>                  <!-- "" runs OpenCV SGM -->
  <arg name="backend" default=""/>
  <arg name="precision" default="fp32"/>
  <arg name="threads" default="2"/>
  <arg name="calib" default=""/>                  <!-- a calibration file instead of camera_info -->
  <arg name="image_transport" default="raw"/>     <!-- or compressed -->
  <group ns="$(arg ns)">
    <node name="dtd_depth" pkg="dtd_ros" type="dtd_ros_node" output="screen"
          launch-prefix="" required="false" respawn="true">
      <param name="model" value="$(arg model)"/>
      <param name="backend" value="$(arg backend)"/>
      <param name="precision" value="$(arg precision)"/>
      <param name="threads" value="$(arg threads)"/>
      <param name="num_disparities" value="128"/>
      <param name="sync_tolerance_ms" value="5.0"/>
      <param name="calib" value="$(arg calib)"/>
      <param name="image_transport" value="$(arg image_transport)"/>
    </node>
  </group>
</launch>
