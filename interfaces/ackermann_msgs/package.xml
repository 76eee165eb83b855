<?xml version="1.0"?>
<package format="3">
  <name>ackermann_msgs</name>
  <version>2.0.2</version>
  <description>ROS messages for Ackermann steering robots (definitions for machines without the apt package).</description>
  <maintainer email="maintainers@semsafe-ros.org">semsafe_ros maintainers</maintainer>
  <license>BSD</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>std_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
