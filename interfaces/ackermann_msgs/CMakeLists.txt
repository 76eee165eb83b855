# ackermann_msgs 2.0.2 message definitions, built only on machines where the
# real package (apt: ros-jazzy-ackermann-msgs) is not installed.
cmake_minimum_required(VERSION 3.8)
project(ackermann_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/AckermannDrive.msg"
  "msg/AckermannDriveStamped.msg"
  DEPENDENCIES std_msgs
)
ament_export_dependencies(rosidl_default_runtime)
ament_package()
