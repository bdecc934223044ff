"""The ROS node: `logic` holds what any ROS version needs (no ROS import),
`ros1` the rospy layer over it."""
