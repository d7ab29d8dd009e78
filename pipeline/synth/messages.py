"""Synthetic frames -> serialized ROS messages (ROS1 or CDR bytes), no file system."""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.errors import ConfigError
from pipeline.recording.codec import (
    LIVOX2_POINT_STEP,
    LIVOX2_POINTCLOUD2_FIELDS,
    POINTFIELD_CODES,
    encode_livox_custom,
    livox2_pointcloud2_data,
)
from pipeline.recording.rosmsg import (
    LIVOX_CUSTOM_TYPES,
    POINT_STAMPED,
    POINTCLOUD,
    POINTCLOUD2,
    Serialization,
    typestore,
)
from pipeline.synth import exactmath as xm
from pipeline.synth.world import Frame

FRAME_IDS = {"mid360": "livox_frame", "avia": "livox_avia", "radar": "radar", "gt": "world"}


def _header(serialization: Serialization, stamp_ns: int, frame_id: str, seq: int) -> Any:
    store = typestore(serialization)
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    stamp = store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    header_type = store.types["std_msgs/msg/Header"]
    if serialization == "ros1":
        return header_type(seq=seq, stamp=stamp, frame_id=frame_id)
    return header_type(stamp=stamp, frame_id=frame_id)


def serialize_frame(frame: Frame, msgtype: str, serialization: Serialization) -> bytes:
    """One frame as the bytes of `msgtype` (PointCloud2 / CustomMsg / PointCloud / PointStamped)."""
    store = typestore(serialization)
    frame_id = FRAME_IDS[frame.modality]
    header = _header(serialization, frame.stamp_ns, frame_id, frame.index)
    if msgtype in LIVOX_CUSTOM_TYPES:
        return encode_livox_custom(frame.stamp_ns, frame_id, frame.xyz,
                                   np.clip(frame.intensity, 0, 255).astype(np.uint8), serialization,
                                   seq=frame.index, offset_time_ns=frame.time_offset_ns)
    types = store.types
    if msgtype == POINTCLOUD2:
        rows = len(frame.xyz)
        line = (np.arange(rows) % 4).astype(np.uint8)
        tag = np.zeros(rows, np.uint8)
        offsets = frame.time_offset_ns if frame.time_offset_ns is not None else np.zeros(rows, np.int64)
        # livox_ros_driver2's per-point time: absolute nanoseconds as a float64
        data = livox2_pointcloud2_data(frame.xyz, frame.intensity, tag, line,
                                       (frame.stamp_ns + offsets).astype(np.float64))
        fields = [types["sensor_msgs/msg/PointField"](name=name, offset=offset,
                                                      datatype=POINTFIELD_CODES[code], count=1)
                  for name, offset, code in LIVOX2_POINTCLOUD2_FIELDS]
        msg = types[POINTCLOUD2](header=header, height=1, width=rows, fields=fields, is_bigendian=False,
                                 point_step=LIVOX2_POINT_STEP, row_step=LIVOX2_POINT_STEP * rows,
                                 data=data, is_dense=True)
    elif msgtype == POINTCLOUD:
        point = types["geometry_msgs/msg/Point32"]
        channel = types["sensor_msgs/msg/ChannelFloat32"]
        ranges = xm.norm3(frame.xyz.astype(np.float64)).astype(np.float32)
        msg = types[POINTCLOUD](
            header=header,
            points=[point(x=float(x), y=float(y), z=float(z)) for x, y, z in frame.xyz],
            channels=[channel(name="Doppler", values=frame.doppler.astype(np.float32)),
                      channel(name="Range", values=ranges),
                      channel(name="Power", values=frame.intensity.astype(np.float32))],
        )
    elif msgtype == POINT_STAMPED:
        x, y, z = (float(v) for v in frame.xyz[0])
        msg = types[POINT_STAMPED](header=header, point=types["geometry_msgs/msg/Point"](x=x, y=y, z=z))
    else:
        raise ConfigError(f"params synth.types.{frame.modality}: synth cannot write {msgtype}; use one of the "
                      "default types")
    if serialization == "ros1":
        return bytes(store.serialize_ros1(msg, msgtype))
    return bytes(store.serialize_cdr(msg, msgtype))
