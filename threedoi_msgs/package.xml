<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>threedoi_msgs</name>
  <version>0.1.0</version>
  <description>
    Messages and the query service of threedoi_ros: what 3DOI (Qian and Fouhey, ICCV 2023) says
    about query pixels of an image, typed (classes with probabilities, box, mask area, 2D axis,
    affordance peak) and lifted into the image's optical frame (grasp point, surface normal,
    rotation axis, sliding direction, grasp path).
  </description>
  <maintainer email="threedoi-ros@example.com">threedoi_ros developers</maintainer>
  <license>MIT</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>sensor_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
