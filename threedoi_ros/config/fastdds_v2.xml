<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS 2.x (ROS 2 Jazzy, Humble): reliable writers announce their history every 100 ms
  instead of every 3 s, so a lost fragment of a large image is resent within 0.1 s rather than
  up to 3 s later. Use with: export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>
  Fast DDS 3.x (Kilted and later) spells the tag heartbeat_period: see fastdds_v3.xml.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="threedoi_large_images" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
