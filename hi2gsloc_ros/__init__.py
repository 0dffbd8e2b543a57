"""hi2gsloc_ros: Hi2-GSLoc UAV relocalization against feature Gaussian Splatting maps.

Everything outside ``hi2gsloc_ros.nodes`` imports without rclpy.
"""

import os

# torch's OpenMP threads spin-wait by default; on a busy 2-core companion computer (camera driver, DDS, autopilot
# link all competing) that made renders several times slower. Passive waiting must be chosen before
# torch is first imported, so it is set here, unless the user has chosen otherwise.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
