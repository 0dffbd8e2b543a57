"""Layer 4 — file and record formats, one owner each: COLMAP models (``colmap``), rosbag2 files (``bags``), TUM
trajectories (``tum``), ROS image encodings (``image_codec``).

Imports ``geometry``, ``map`` and ``localize.result``; no rclpy (bags are read and written without ROS).
"""
