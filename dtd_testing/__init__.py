"""Fixtures that both the tests and the benchmarks build on (not installed with the package).

* :mod:`.synthetic`: a raw stereo rig with known K, distortion, R, T, rendered by ray casting;
* :mod:`.onnx_models`: tiny ONNX graphs that keep the DTD model contract (inputs, outputs, metadata);
* :mod:`.bags`: ROS 1 / ROS 2 bags of that rig written with ``rosbags``;
* :mod:`.onnx_tiny`: a tiny random-weight DTD network exported to ONNX (torch).
"""
