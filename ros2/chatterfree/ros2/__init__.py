"""The ROS 2 bridge role: a read-only mirror of a run on a ROS 2 graph (``chatterfree ros2``)."""
