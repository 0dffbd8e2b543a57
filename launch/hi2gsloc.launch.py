"""Launch the hi2gsloc node graph, one process per node (colcon installs):

    ros2 launch hi2gsloc_ros hi2gsloc.launch.py map_dir:=/path/to/map [params_file:=...] [use_bridge:=false]

It starts the default graph of config/hi2gsloc.yaml: map_server, tracker, mavlink_bridge (the cold-only nodes
sparse_localizer + dense_refiner are console scripts too, for graphs that relocalize every image).

Every node reads the same parameters file (config/hi2gsloc.yaml by default: its /** section and its own).
Each localizing node then opens the map itself (DDS cannot share a map between processes); for the onboard
default with one map in memory run ``hi2gsloc-stack --params config/hi2gsloc.yaml`` instead. The lifecycle
nodes configure and activate themselves (``autostart: true``).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "hi2gsloc_ros"


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory(PACKAGE), "config", "hi2gsloc.yaml")
    params_file = LaunchConfiguration("params_file")
    map_dir = LaunchConfiguration("map_dir")
    overrides = {"map_dir": map_dir}
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="parameters YAML for all nodes"),
        DeclareLaunchArgument("map_dir", description="map directory built by hi2gsloc-build-map"),
        DeclareLaunchArgument("use_bridge", default_value="true", description="start the MAVLink bridge"),
        Node(package=PACKAGE, executable="map_server", name="map_server", output="screen",
             parameters=[params_file, overrides]),
        Node(package=PACKAGE, executable="tracker", name="tracker", output="screen",
             parameters=[params_file, overrides]),
        Node(package=PACKAGE, executable="mavlink_bridge", name="mavlink_bridge", output="screen",
             parameters=[params_file, overrides], condition=IfCondition(LaunchConfiguration("use_bridge"))),
    ])
