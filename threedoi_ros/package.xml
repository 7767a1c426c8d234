<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>threedoi_ros</name>
  <version>0.1.0</version>
  <description>
    3D object interaction from a single image (3DOI, Qian and Fouhey, ICCV 2023) for ROS 2:
    for a query pixel, whether the object there is movable, its mask and box, rigidity,
    articulation and rotation axis, the action to take, an affordance heatmap and depth.
  </description>
  <maintainer email="threedoi-ros@example.com">threedoi_ros developers</maintainer>
  <license>MIT</license>

  <!-- setup.py builds the AMX attention kernel (threedoi_ros/network/attention/csrc) against torch's headers -->
  <build_depend>python3-torch</build_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>threedoi_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- launch/interaction.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- scoring (COCO polygons) and the bag harness' report plots -->
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-pycocotools</exec_depend>
  <!-- safetensors, rosbags and mcap (checkpoints, the bag harness) have no rosdep keys:
       `pip install -r requirements.txt` installs them (with the versions this package is tested
       with); pycocotools too where its key does not resolve. -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>rosgraph_msgs</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
