"""ROS message types the pipeline reads and writes, and the typestores that know them.

Livox's `CustomMsg` is not in any stock typestore; both driver generations are registered
from their `.msg` text. Type names follow rosbags' `pkg/msg/Type` form for ROS1 too.
"""

from __future__ import annotations

from functools import cache
from typing import Literal

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

Serialization = Literal["ros1", "cdr"]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POINTCLOUD = "sensor_msgs/msg/PointCloud"
POINT_STAMPED = "geometry_msgs/msg/PointStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
LIVOX_CUSTOM = "livox_ros_driver/msg/CustomMsg"
LIVOX2_CUSTOM = "livox_ros_driver2/msg/CustomMsg"
LIVOX_CUSTOM_TYPES = (LIVOX_CUSTOM, LIVOX2_CUSTOM)
GROUND_TRUTH_TYPES = (POINT_STAMPED, POSE_STAMPED, ODOMETRY)
POINT_CLOUD_TYPES = (POINTCLOUD2, POINTCLOUD, *LIVOX_CUSTOM_TYPES)

_CUSTOM_POINT_MSG = """\
uint32 offset_time
float32 x
float32 y
float32 z
uint8 reflectivity
uint8 tag
uint8 line
"""

_CUSTOM_MSG = """\
std_msgs/Header header
uint64 timebase
uint32 point_num
uint8 lidar_id
uint8[3] rsvd
{pkg}/CustomPoint[] points
"""


def normalize_msgtype(name: str) -> str:
    """`sensor_msgs/PointCloud2` (ROS1 spelling) -> `sensor_msgs/msg/PointCloud2`."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


@cache
def typestore(serialization: Serialization) -> Typestore:
    """A typestore with the stock ROS types plus both Livox `CustomMsg` generations."""
    store = get_typestore(Stores.ROS1_NOETIC if serialization == "ros1" else Stores.ROS2_HUMBLE)
    for pkg in ("livox_ros_driver", "livox_ros_driver2"):
        types = {}
        types.update(get_types_from_msg(_CUSTOM_POINT_MSG, f"{pkg}/msg/CustomPoint"))
        types.update(get_types_from_msg(_CUSTOM_MSG.format(pkg=pkg), f"{pkg}/msg/CustomMsg"))
        store.register(types)
    return store
