"""Point-cloud and ground-truth messages <-> numpy, from and to raw serialized bytes.

Clouds are decoded with one `np.frombuffer` per message and never as per-point Python
objects (rosbags' object path is ~100x slower on Livox `CustomMsg`). PointCloud2 layouts
are read from `fields`, `point_step`, `row_step` and `is_bigendian`, never assumed.
"""

from __future__ import annotations

import struct
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np

from pipeline.errors import DecodeError
from pipeline.recording.rosmsg import (
    LIVOX_CUSTOM_TYPES,
    ODOMETRY,
    POINT_STAMPED,
    POINTCLOUD,
    POINTCLOUD2,
    POSE_STAMPED,
    Serialization,
    typestore,
)

# sensor_msgs/PointField datatype codes.
POINTFIELD_DTYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
POINTFIELD_CODES: dict[str, int] = {v: k for k, v in POINTFIELD_DTYPES.items()}

INTENSITY_FIELDS = ("intensity", "reflectivity", "i")
DOPPLER_CHANNELS = ("doppler", "velocity", "radial_velocity")
# per-point time fields: relative integer nanoseconds, or (by magnitude) absolute ns / s or relative s
POINT_TIME_FIELDS = ("offset_time", "t", "timestamp", "time")

# Livox CustomPoint: offset_time u32, x y z f32, reflectivity u8, tag u8, line u8.
_LIVOX_NAMES = ["offset_time", "x", "y", "z", "reflectivity", "tag", "line"]
_LIVOX_FORMATS = ["<u4", "<f4", "<f4", "<f4", "u1", "u1", "u1"]
_LIVOX_OFFSETS = [0, 4, 8, 12, 16, 17, 18]
LIVOX_POINT_ROS1 = np.dtype({"names": _LIVOX_NAMES, "formats": _LIVOX_FORMATS, "offsets": _LIVOX_OFFSETS,
                             "itemsize": 19})
# CDR aligns each element's leading u32 to 4 bytes: a 20-byte stride.
LIVOX_POINT_CDR = np.dtype({"names": _LIVOX_NAMES, "formats": _LIVOX_FORMATS, "offsets": _LIVOX_OFFSETS,
                            "itemsize": 20})

# livox_ros_driver2's PointCloud2 layout (point_step 26, unaligned).
LIVOX2_POINTCLOUD2_FIELDS: tuple[tuple[str, int, str], ...] = (
    ("x", 0, "f4"), ("y", 4, "f4"), ("z", 8, "f4"), ("intensity", 12, "f4"),
    ("tag", 16, "u1"), ("line", 17, "u1"), ("timestamp", 18, "f8"),
)
LIVOX2_POINT_STEP = 26


class Cloud(NamedTuple):
    """One decoded point-cloud message. Invalid rows are already removed (and counted). A field
    the message does not carry is None, never zeros a reader would take for a measurement."""

    stamp_ns: int
    xyz: np.ndarray  # (N, 3) float32, metres, sensor frame
    intensity: np.ndarray | None  # (N,) float32 intensity / reflectivity / power
    doppler: np.ndarray | None  # (N,) float32 m/s
    time_offset_ns: np.ndarray | None  # (N,) int64: each point's time after `stamp_ns`
    rows_total: int
    rows_zero: int  # (0,0,0) rows: Livox's "no return"
    rows_nonfinite: int


class GroundTruthPoint(NamedTuple):
    stamp_ns: int
    xyz_m: tuple[float, float, float]


def stamp_to_ns(sec: int, nanosec: int) -> int:
    return int(sec) * 1_000_000_000 + int(nanosec)


def clean_cloud(stamp_ns: int, xyz: np.ndarray, intensity: np.ndarray | None, doppler: np.ndarray | None,
                time_offset_ns: np.ndarray | None = None) -> Cloud:
    """Drop non-finite and all-zero rows, count both, return writable arrays (None stays None).

    sum |xyz| over a row is 0 exactly for (0, 0, 0) rows and non-finite exactly when an axis is.
    """
    xyz = np.asarray(xyz)
    with np.errstate(invalid="ignore", over="ignore"):
        magnitude = np.abs(xyz[:, 0]) + np.abs(xyz[:, 1]) + np.abs(xyz[:, 2])
    finite = np.isfinite(magnitude)
    zero = magnitude == 0
    keep = np.flatnonzero(finite & ~zero)  # take() on indices: ~10x faster than boolean row masks
    kept_xyz = xyz.take(keep, axis=0).astype(np.float32, copy=False)
    return Cloud(
        stamp_ns, kept_xyz,
        None if intensity is None else np.asarray(intensity, dtype=np.float32).take(keep),
        None if doppler is None else np.asarray(doppler, dtype=np.float32).take(keep),
        None if time_offset_ns is None else np.asarray(time_offset_ns, dtype=np.int64).take(keep),
        rows_total=len(magnitude),
        rows_zero=int(zero.sum()),
        rows_nonfinite=int(len(magnitude) - finite.sum()),
    )


def _xyz_block(rows: np.ndarray, offset: int) -> np.ndarray:
    """(N, 3) float32 from consecutive little-endian x, y, z at `offset` of each (N, step) byte row:
    one aligned block copy instead of three unaligned strided reads."""
    return np.ascontiguousarray(rows[:, offset : offset + 12]).view("<f4")


# --- PointCloud2 -----------------------------------------------------------------------------


def pointcloud2_dtype(fields: list[Any], point_step: int, is_bigendian: bool) -> np.dtype:
    """A structured dtype from PointField records (name, offset, datatype, count)."""
    key = tuple((str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in fields)
    return _pointcloud2_dtype(key, point_step, is_bigendian)


@lru_cache(maxsize=64)
def _pointcloud2_dtype(fields: tuple[tuple[str, int, int, int], ...], point_step: int, is_bigendian: bool
                       ) -> np.dtype:
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for name, offset, datatype, count in fields:
        code = POINTFIELD_DTYPES.get(datatype)
        if code is None:
            raise DecodeError(f"PointField {name!r} has unknown datatype {datatype}")
        if name in names:
            continue  # some drivers repeat a field; the first one wins, as in ROS tools
        base = np.dtype(order + code)
        names.append(name)
        formats.append(base if count <= 1 else (base, (count,)))
        offsets.append(offset)
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    except ValueError as err:
        raise DecodeError(f"PointField layout does not fit point_step {point_step}: {err}") from err


def decode_pointcloud2(msg: Any) -> Cloud:
    """sensor_msgs/PointCloud2 (any field layout, padding, endianness, height > 1)."""
    stamp_ns = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
    height, width, point_step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if point_step <= 0 or row_step < width * point_step:
        raise DecodeError(f"PointCloud2 point_step {point_step} x width {width} exceeds row_step {row_step}")
    if data.size != height * row_step:
        raise DecodeError(
            f"PointCloud2 data holds {data.size} bytes but height {height} x row_step {row_step} "
            f"= {height * row_step}"
        )
    names = {f.name for f in msg.fields}
    if not {"x", "y", "z"} <= names:
        raise DecodeError(f"PointCloud2 has no x/y/z fields (fields: {sorted(names)})")
    dtype = pointcloud2_dtype(list(msg.fields), point_step, bool(msg.is_bigendian))
    rows = data.reshape(height, row_step)[:, : width * point_step]
    packed = rows if row_step == width * point_step else np.ascontiguousarray(rows)
    points = np.frombuffer(packed.reshape(-1).data, dtype=dtype, count=height * width)
    intensity_name = next((n for n in INTENSITY_FIELDS if n in names), None)
    intensity = points[intensity_name] if intensity_name else None
    doppler_name = next((n for n in DOPPLER_CHANNELS if n in names), None)
    doppler = points[doppler_name] if doppler_name else None
    time_name = next((n for n in POINT_TIME_FIELDS if n in names), None)
    times = _point_time_offsets_ns(points[time_name], time_name, stamp_ns) if time_name else None
    layout = dtype.fields
    assert layout is not None  # a structured dtype from `fields`
    x_off = layout["x"][1]
    if all(layout[a][0] == np.dtype("<f4") and layout[a][1] == x_off + 4 * i
           for i, a in enumerate("xyz")):
        xyz = _xyz_block(packed.reshape(height * width, point_step), x_off)  # the common layout
    else:
        xyz = np.stack([points["x"], points["y"], points["z"]], axis=1)
    return clean_cloud(stamp_ns, xyz, intensity, doppler, times)


def _point_time_offsets_ns(values: np.ndarray, name: str, stamp_ns: int) -> np.ndarray:
    """A PointCloud2 time field as nanoseconds after the header stamp. Integer fields are
    relative nanoseconds (Livox `offset_time`, Ouster `t`); float ones are told apart by their
    size: absolute nanoseconds (livox_ros_driver2 `timestamp`), absolute seconds, or seconds
    after the stamp (Velodyne `time`)."""
    if np.issubdtype(values.dtype, np.integer):
        return values.astype(np.int64)
    v = values.astype(np.float64)
    if name == "timestamp" and len(v) and np.nanmedian(v) > 1e15:  # absolute ns (float64: 256 ns steps)
        return np.round(v - float(stamp_ns)).astype(np.int64)
    if len(v) and np.nanmedian(v) > 1e8:  # absolute seconds
        return np.round((v - stamp_ns / 1e9) * 1e9).astype(np.int64)
    return np.round(v * 1e9).astype(np.int64)


def livox2_pointcloud2_data(xyz: np.ndarray, intensity: np.ndarray, tag: np.ndarray,
                            line: np.ndarray, timestamp_s: np.ndarray) -> np.ndarray:
    """Pack points into livox_ros_driver2's 26-byte PointCloud2 rows (little endian)."""
    dtype = np.dtype({"names": [f[0] for f in LIVOX2_POINTCLOUD2_FIELDS],
                      "formats": ["<" + f[2] for f in LIVOX2_POINTCLOUD2_FIELDS],
                      "offsets": [f[1] for f in LIVOX2_POINTCLOUD2_FIELDS], "itemsize": LIVOX2_POINT_STEP})
    rows = np.zeros(len(xyz), dtype=dtype)
    rows["x"], rows["y"], rows["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rows["intensity"], rows["tag"], rows["line"], rows["timestamp"] = intensity, tag, line, timestamp_s
    return rows.view(np.uint8).reshape(-1)


# --- Livox CustomMsg (raw bytes) --------------------------------------------------------------

_U32 = struct.Struct("<I")


def _align(offset: int, size: int) -> int:
    return (offset + size - 1) // size * size


def decode_livox_custom(raw: bytes | memoryview, serialization: Serialization) -> Cloud:
    """livox_ros_driver(2)/CustomMsg straight from its bytes: 19-byte ROS1, 20-byte CDR points."""
    buf = memoryview(raw)
    try:
        if serialization == "ros1":
            _seq, sec, nsec, frame_len = struct.unpack_from("<IIII", buf, 0)
            pos = 16 + frame_len
            timebase, _point_num = struct.unpack_from("<QI", buf, pos)  # the array length is truth
            pos += 8 + 4 + 1 + 3
            (count,) = _U32.unpack_from(buf, pos)
            pos += 4
            dtype = LIVOX_POINT_ROS1
            nbytes = count * 19
        else:
            sec, nsec, frame_len = struct.unpack_from("<iII", buf, 4)
            pos = 4 + 12 + frame_len  # frame_id includes its NUL
            pos = 4 + _align(pos - 4, 8)
            timebase, _point_num = struct.unpack_from("<QI", buf, pos)  # the array length is truth
            pos += 8 + 4 + 1 + 3
            pos = 4 + _align(pos - 4, 4)
            (count,) = _U32.unpack_from(buf, pos)
            pos += 4
            dtype = LIVOX_POINT_CDR
            nbytes = count * 20 - 1 if count else 0
    except struct.error as err:
        raise DecodeError(f"CustomMsg truncated in its header ({len(buf)} bytes)") from err
    if pos + nbytes > len(buf):
        raise DecodeError(
            f"CustomMsg declares {count} points ({nbytes} bytes) but only {len(buf) - pos} bytes follow"
        )
    if count and dtype.itemsize == 20:
        # The last CDR element has no trailing pad: copy into a padded buffer.
        raw_rows = np.zeros(count * 20, np.uint8)
        raw_rows[:nbytes] = np.frombuffer(buf, np.uint8, nbytes, pos)
    else:
        raw_rows = np.frombuffer(buf, np.uint8, count * dtype.itemsize, pos)
    points = raw_rows.view(dtype)
    xyz = _xyz_block(raw_rows.reshape(count, dtype.itemsize), 4)
    stamp_ns = stamp_to_ns(sec, nsec)
    # offset_time counts from the timebase (the first point's time; drivers stamp the header with it too)
    times = points["offset_time"].astype(np.int64) + (int(timebase) - stamp_ns)
    return clean_cloud(stamp_ns, xyz, points["reflectivity"], None, times)


def encode_livox_custom(stamp_ns: int, frame_id: str, xyz: np.ndarray, reflectivity: np.ndarray,
                        serialization: Serialization, *, seq: int = 0, lidar_id: int = 0,
                        offset_time_ns: np.ndarray | None = None) -> bytes:
    """Serialize a CustomMsg without per-point objects (line = 0, tag = 0; offset_time: each
    point's time after the timebase, the frame's stamp, 0 when not given)."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    count = len(xyz)
    frame = frame_id.encode()
    if serialization == "ros1":
        points = np.zeros(count, LIVOX_POINT_ROS1)
        head = struct.pack("<IIII", seq, sec, nsec, len(frame)) + frame
        head += struct.pack("<QIB3x", stamp_ns, count, lidar_id) + _U32.pack(count)
        tail_trim = 0
    else:
        points = np.zeros(count, LIVOX_POINT_CDR)
        head = b"\x00\x01\x00\x00" + struct.pack("<iII", sec, nsec, len(frame) + 1) + frame + b"\x00"
        head += b"\x00" * (_align(len(head) - 4, 8) - (len(head) - 4))
        head += struct.pack("<QIB3x", stamp_ns, count, lidar_id)
        head += b"\x00" * (_align(len(head) - 4, 4) - (len(head) - 4)) + _U32.pack(count)
        tail_trim = 1 if count else 0
    points["x"], points["y"], points["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    points["reflectivity"] = reflectivity
    if offset_time_ns is not None:
        points["offset_time"] = offset_time_ns
    body = points.tobytes()
    return head + (body[:-tail_trim] if tail_trim else body)


# --- sensor_msgs/PointCloud (radar) -----------------------------------------------------------


def decode_pointcloud(msg: Any) -> Cloud:
    """sensor_msgs/PointCloud with channels; Doppler from a channel named like one."""
    stamp_ns = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
    count = len(msg.points)
    xyz = np.array([(p.x, p.y, p.z) for p in msg.points], dtype=np.float32).reshape(count, 3)
    channels = {c.name.lower(): np.asarray(c.values, dtype=np.float32) for c in msg.channels}
    for name, values in channels.items():
        if len(values) != count:
            raise DecodeError(f"PointCloud channel {name!r} has {len(values)} values for {count} points")
    doppler = next((channels[n] for n in DOPPLER_CHANNELS if n in channels), None)
    intensity = next((channels[n] for n in ("power", "intensity", "snr") if n in channels), None)
    return clean_cloud(stamp_ns, xyz, intensity, doppler)


# --- ground truth -----------------------------------------------------------------------------


def decode_ground_truth(msg: Any, msgtype: str) -> GroundTruthPoint:
    stamp_ns = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
    if msgtype == POINT_STAMPED:
        p = msg.point
    elif msgtype == POSE_STAMPED:
        p = msg.pose.position
    elif msgtype == ODOMETRY:
        p = msg.pose.pose.position
    else:
        raise DecodeError(f"{msgtype} is not a ground-truth type")
    return GroundTruthPoint(stamp_ns, (float(p.x), float(p.y), float(p.z)))


# --- dispatch ---------------------------------------------------------------------------------


def decode_message(raw: bytes | memoryview, msgtype: str, serialization: Serialization
                   ) -> Cloud | GroundTruthPoint:
    """Decode one serialized message of a supported type; DecodeError on anything else."""
    if msgtype in LIVOX_CUSTOM_TYPES:
        return decode_livox_custom(raw, serialization)
    store = typestore(serialization)
    if msgtype not in (POINTCLOUD2, POINTCLOUD, POINT_STAMPED, POSE_STAMPED, ODOMETRY):
        raise DecodeError(f"message type {msgtype} is not a point cloud or ground truth")
    try:
        msg = store.deserialize_ros1(raw, msgtype) if serialization == "ros1" else store.deserialize_cdr(raw, msgtype)
    except Exception as err:  # rosbags raises bare struct/index/value errors on bad bytes
        raise DecodeError(f"{msgtype} bytes do not deserialize: {type(err).__name__}: {err}") from err
    if msgtype == POINTCLOUD2:
        return decode_pointcloud2(msg)
    if msgtype == POINTCLOUD:
        return decode_pointcloud(msg)
    return decode_ground_truth(msg, msgtype)
