cmake_minimum_required(VERSION 3.16)
project(threedoi_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Classification.msg"
  "msg/Interaction.msg"
  "msg/InteractionArray.msg"
  "srv/QueryInteractions.srv"
  DEPENDENCIES std_msgs geometry_msgs sensor_msgs
)

# Only does something when built against the PyPI wheels (see the file).
include(cmake/wheel_include_dirs.cmake)
threedoi_msgs_fix_wheel_include_dirs()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
