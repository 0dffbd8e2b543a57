"""hi2gsloc_ros: Hi2-GSLoc UAV relocalization against feature Gaussian Splatting maps.

Everything outside ``hi2gsloc_ros.nodes`` imports without rclpy.
"""

__version__ = "0.1.0"
