"""The bag harness: datasets packed into rosbag2 MCAP files, replayed through the node, scored."""
