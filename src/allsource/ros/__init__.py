"""ROS bag sources (ROS 1 and ROS 2, through `rosbags`)."""
