"""Conversions between ROS 2 messages and numpy / threedoi_ros results, in one place.

They work on any object with the standard message field names (rclpy messages, or messages
read from a bag with rosbags), so they are tested without a ROS graph.
"""
