"""What a recording holds: ROS message codecs, topic mapping, and the alignment of its streams."""
