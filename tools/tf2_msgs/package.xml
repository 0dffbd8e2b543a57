<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.0</version>
  <description>
    The TFMessage message of ROS 2 Jazzy's tf2_msgs (geometry2 0.36), built by hi2gsloc_ros's
    tools/build_tf2_msgs.sh because PyPI has no tf2_msgs wheel for Jazzy. Same definition, so the same type
    name and type hash (RIHS01_e369d0f0...) as upstream: it interoperates with tf2 nodes. Only TFMessage:
    upstream's TF2Error message, FrameGraph service and LookupTransform action are not built.
  </description>
  <maintainer email="hi2gsloc@example.com">hi2gsloc_ros</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
