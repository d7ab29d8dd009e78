"""Helpers that write tiny hand-made bags with known contents (rosbags writers)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

from pipeline.config import BagFormat, Compression
from pipeline.recording.rosmsg import typestore
from stages.formats.bags import write_bag

ROS1 = typestore("ros1")


def header(stamp_ns: int, frame_id: str = "rig", seq: int = 0):
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return ROS1.types["std_msgs/msg/Header"](seq=seq, stamp=ROS1.types["builtin_interfaces/msg/Time"](
        sec=sec, nanosec=nsec), frame_id=frame_id)


def pointcloud2(stamp_ns: int, points: np.ndarray, *, fields: list[tuple[str, int, int]], point_step: int,
                height: int = 1, bigendian: bool = False, row_pad: int = 0):
    """PointCloud2 from a structured array `points` whose dtype matches `fields`."""
    T = ROS1.types
    width = len(points) // height
    row_step = width * point_step + row_pad
    raw = np.frombuffer(points.tobytes(), np.uint8).reshape(height, width * point_step)
    data = np.concatenate([raw, np.zeros((height, row_pad), np.uint8)], axis=1).reshape(-1)
    return T["sensor_msgs/msg/PointCloud2"](
        header=header(stamp_ns), height=height, width=width,
        fields=[T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
        is_bigendian=bigendian, point_step=point_step, row_step=row_step, data=data, is_dense=False)


def point_stamped(stamp_ns: int, xyz: tuple[float, float, float]):
    T = ROS1.types
    return T["geometry_msgs/msg/PointStamped"](header=header(stamp_ns, "world"),
                                               point=T["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]))


def write_ros1(path: Path, records: list[tuple[str, str, int, object]], compression: str = "none") -> Path:
    """records: (topic, msgtype, bag_time_ns, message object), written in the given order."""
    topics = {}
    for topic, msgtype, _, _ in records:
        topics.setdefault(topic, msgtype)
    raw = [(t, ns, bytes(ROS1.serialize_ros1(m, mt))) for t, mt, ns, m in records]
    write_bag(path, BagFormat.ros1, Compression(compression), topics, raw)
    return path


def xyz_cloud(stamp_ns: int, xyz: np.ndarray):
    """A plain little-endian float32 x,y,z PointCloud2."""
    pts = np.zeros(len(xyz), np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")]))
    pts["x"], pts["y"], pts["z"] = xyz.T
    return pointcloud2(stamp_ns, pts, fields=[("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], point_step=12)


def ros1_to_mcap(bag: Path, out: Path) -> Path:
    """What `mcap convert x.bag` writes: a ROS1-profile MCAP with ros1msg schemas."""
    from mcap.writer import Writer
    from rosbags.rosbag1 import Reader

    with Reader(bag) as reader, out.open("wb") as fh:
        writer = Writer(fh)
        writer.start(profile="ros1", library="mmaud-pipe tests")
        channels = {}
        for conn in reader.connections:
            schema = writer.register_schema(conn.msgtype.replace("/msg/", "/"), "ros1msg", conn.msgdef.data.encode())
            channels[conn.id] = writer.register_channel(conn.topic, "ros1", schema)
        for conn, t_ns, raw in reader.messages():
            writer.add_message(channels[conn.id], log_time=t_ns, data=raw, publish_time=t_ns)
        writer.finish()
    return out


# One frame of a small known flight, as the genuine ROS1 writer (Debian's python3-rosbag, run by
# /usr/bin/python3) writes it: a script prefix defining `write_frame(bag, k)`. Frame k: a
# 5-row PointCloud2 (4 points + one zero row) at stamp 1.7e9 s + k * 100 ms + 1234 ns, a radar
# point with Doppler 0.5 k 20 ms later, ground truth (10 + k, 2, 3) 10 ms later.
GENUINE_FRAME_WRITER = textwrap.dedent("""
    import struct, rosbag, rospy
    from sensor_msgs.msg import PointCloud2, PointField, PointCloud, ChannelFloat32
    from geometry_msgs.msg import PointStamped, Point32
    from std_msgs.msg import Header

    def write_frame(bag, k):
        stamp = rospy.Time(1700000000, k * 100000000 + 1234)
        pts = [(k + 0.5, 1.25 * i, -1.5, float(i)) for i in range(4)] + [(0.0, 0.0, 0.0, 0.0)]
        msg = PointCloud2(header=Header(stamp=stamp, frame_id="livox"), height=1, width=len(pts),
                          fields=[PointField("x", 0, 7, 1), PointField("y", 4, 7, 1), PointField("z", 8, 7, 1),
                                  PointField("intensity", 12, 7, 1)],
                          is_bigendian=False, point_step=20, row_step=20 * len(pts), is_dense=True,
                          data=b"".join(struct.pack("<ffff4x", *p) for p in pts))
        bag.write("/livox/lidar", msg, stamp + rospy.Duration(0, 30000000))
        radar = PointCloud(header=Header(stamp=stamp + rospy.Duration(0, 20000000)),
                           points=[Point32(1.0, 2.0, k)], channels=[ChannelFloat32("Doppler", [0.5 * k])])
        bag.write("/radar_enhanced_pcl", radar, stamp + rospy.Duration(0, 40000000))
        gt = PointStamped(header=Header(stamp=stamp + rospy.Duration(0, 10000000), frame_id="world"))
        gt.point.x, gt.point.y, gt.point.z = 10.0 + k, 2.0, 3.0
        bag.write("/leica/point/relative", gt, stamp + rospy.Duration(0, 50000000))
""")
