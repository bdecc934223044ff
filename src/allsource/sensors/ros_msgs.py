"""ROS message names and readers shared by the sensor types' bag mappings
(`SensorPlugin.ros`): the pose and twist messages several types can take."""

from __future__ import annotations

import math

import numpy as np

IMU = "sensor_msgs/msg/Imu"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
MAGNETIC_FIELD = "sensor_msgs/msg/MagneticField"
FLUID_PRESSURE = "sensor_msgs/msg/FluidPressure"
RANGE = "sensor_msgs/msg/Range"
ODOMETRY = "nav_msgs/msg/Odometry"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSES = (ODOMETRY, POSE_STAMPED, POSE_WITH_COVARIANCE)
TWISTS = (ODOMETRY, TWIST_STAMPED)


def yaw_of(q) -> float:
    """Yaw (rad, ENU) of a quaternion message."""
    x, y, z, w = q.x, q.y, q.z, q.w
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def pose_of(msg, msgtype: str):
    """(position, orientation quaternion msg, 6x6 covariance or None) of a pose message."""
    if msgtype == POSE_STAMPED:
        return msg.pose.position, msg.pose.orientation, None
    if msgtype in (POSE_WITH_COVARIANCE, ODOMETRY):
        return msg.pose.pose.position, msg.pose.pose.orientation, np.asarray(msg.pose.covariance, float).reshape(6, 6)
    raise ValueError(f"{msgtype} has no pose")


def twist_of(msg, msgtype: str):
    """(twist msg, 6x6 covariance or None) of an Odometry or TwistStamped."""
    if msgtype == ODOMETRY:
        return msg.twist.twist, np.asarray(msg.twist.covariance, float).reshape(6, 6)
    return msg.twist, None


def position_cov(cov6):
    """The position block of a pose covariance, or None when it is not one.
    A 2D localizer (amcl, slam_toolbox) fills x-y and leaves z at zero: its z
    is the map's plane, an assumption rather than an exact figure, so z gets
    the larger x-y variance instead of the whole message falling back to the
    rig's default noise."""
    if cov6 is None:
        return None
    c = np.array(cov6[:3, :3], float)
    if not np.all(np.isfinite(c)):
        return None
    if c[2, 2] <= 0 and not c[2, :2].any() and np.all(np.linalg.eigvalsh(c[:2, :2]) > 0):
        c[2, 2] = max(c[0, 0], c[1, 1])
    return c if np.all(np.linalg.eigvalsh(c) > 0) else None
