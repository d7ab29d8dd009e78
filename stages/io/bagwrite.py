"""Bag writers (rosbags) for ROS1 .bag and rosbag2 sqlite3 / mcap, one small API."""

from __future__ import annotations

from collections.abc import Iterable
from enum import StrEnum
from pathlib import Path

from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from pipeline.rosmsg import typestore


class BagFormat(StrEnum):
    ros1 = "ros1"
    rosbag2_mcap = "rosbag2-mcap"
    rosbag2_sqlite3 = "rosbag2-sqlite3"


class Compression(StrEnum):
    bz2 = "bz2"
    lz4 = "lz4"
    none = "none"


def bag_path(directory: Path, stem: str, fmt: BagFormat) -> Path:
    """ROS1 bags are files `<stem>.bag`; rosbag2 bags are directories `<stem>/`."""
    return directory / (f"{stem}.bag" if fmt == BagFormat.ros1 else stem)


def write_bag(path: Path, fmt: BagFormat, compression: Compression,
              topics: dict[str, str], messages: Iterable[tuple[str, int, bytes]]) -> int:
    """Write `(topic, bag_time_ns, raw_bytes)` records; `topics` maps topic -> msgtype.

    Raw bytes must be ROS1-serialized for `ros1` and CDR for rosbag2. Returns the count.
    """
    if fmt == BagFormat.ros1:
        store = typestore("ros1")
        writer: Ros1Writer | Ros2Writer = Ros1Writer(path)
        if compression != Compression.none:
            writer.set_compression(Ros1Writer.CompressionFormat[compression.name.upper()])
    else:
        if compression != Compression.none:
            raise ValueError("rosbag2 output is written uncompressed (mcap chunks are zstd/lz4 in the "
                             "ROS 2 tool chain); use --compression none")
        store = typestore("cdr")
        plugin = StoragePlugin.MCAP if fmt == BagFormat.rosbag2_mcap else StoragePlugin.SQLITE3
        writer = Ros2Writer(path, version=9, storage_plugin=plugin)
    count = 0
    with writer:
        conns = {t: writer.add_connection(t, mt, typestore=store) for t, mt in topics.items()}
        for topic, time_ns, raw in messages:
            writer.write(conns[topic], time_ns, raw)
            count += 1
    return count
