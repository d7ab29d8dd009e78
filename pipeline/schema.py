"""Every on-disk column, dtype, version and path template, declared once (docs/FORMAT.md)."""

from __future__ import annotations

import math
from typing import NamedTuple

import pyarrow as pa

from pipeline.errors import FormatError

MODALITIES = ("mid360", "avia", "radar", "gt")  # column families of the extracted format
CLOUD_MODALITIES = ("mid360", "avia", "radar")


# --- column names shared by several files: every reader and writer takes them from here ------
def position_columns(prefix: str) -> tuple[str, str, str]:
    """`<prefix>x_m`, `<prefix>y_m`, `<prefix>z_m`: a position in metres, one column per axis."""
    return (f"{prefix}x_m", f"{prefix}y_m", f"{prefix}z_m")


def velocity_columns(prefix: str) -> tuple[str, str, str]:
    """`<prefix>vx_mps`, `<prefix>vy_mps`, `<prefix>vz_mps`: a velocity in m/s, one column per axis."""
    return (f"{prefix}vx_mps", f"{prefix}vy_mps", f"{prefix}vz_mps")


class ModalityColumns(NamedTuple):
    """The extracted columns of one modality, `<modality>_<field>`. Not every modality has every
    field (EXTRACT_SCHEMA says which): the truth has no points, only radar has Doppler and ages."""

    stamp_ns: str
    offset_ns: str
    valid: str
    num_points: str
    xyz: str
    intensity: str
    time_offset_ns: str
    doppler: str
    age_ns: str


def modality_columns(modality: str) -> ModalityColumns:
    return ModalityColumns(*(f"{modality}_{field}" for field in ModalityColumns._fields))


MID360_COLUMNS = modality_columns("mid360")
AVIA_COLUMNS = modality_columns("avia")
RADAR_COLUMNS = modality_columns("radar")
GT_COLUMNS = modality_columns("gt")
GT_POSITION_COLUMNS = position_columns("gt_")  # the truth at the frame stamp
GT_VELOCITY_COLUMNS = velocity_columns("gt_")
# A frame's identity and label: the first columns of an extracted row, copied into its shard row.
FRAME_COLUMNS = ("sequence", "frame_index", "stamp_ns", "drone", "class_id")
# The truth at a frame as the shards and cluster's spill carry it (from the extracted row).
FRAME_TRUTH_COLUMNS = (GT_COLUMNS.valid, GT_COLUMNS.stamp_ns, *GT_POSITION_COLUMNS, *GT_VELOCITY_COLUMNS)

# --- synth: the recordings it writes ------------------------------------------------------
SYNTH_MANIFEST = "manifest.json"
GT_BAG_SUFFIX = "_gt"  # each flight's ground truth is a separate bag, as in MMAUD
# The world's exact truth beside the recordings, for scoring only (no estimator or training reads it):
# the Leica prism's position and velocity at every Mid-360 frame stamp, as extract will see the stamp.
WORLD_TRUTH_FORMAT = "mmaud-pipe/world-truth"
WORLD_TRUTH_VERSION = 1
WORLD_TRUTH_FILE = "{sequence}.parquet"
WORLD_TRUTH_SCHEMA = pa.schema([
    pa.field("stamp_ns", pa.int64()),
    *(pa.field(name, pa.float64()) for name in position_columns("")),
    *(pa.field(name, pa.float64()) for name in velocity_columns("")),
])

# --- extracted: one Parquet file per sequence, one row per reference (Mid-360) frame --------
EXTRACT_FORMAT = "mmaud-pipe/extracted"
EXTRACT_VERSION = 3  # 3: per-point LiDAR times; a field the source lacks is null; 2: interpolated truth, ages
EXTRACT_FILE = "{sequence}.parquet"
EXTRACT_SUMMARY_FILE = "{sequence}.summary.json"
EXTRACT_RUN_SUMMARY = "extract_summary.json"
EXTRACT_ROW_GROUP_ROWS = 64

_POINTS = pa.list_(pa.float32())  # flat x0 y0 z0 x1 ... metres; variable length
_TIMES = pa.list_(pa.int32())  # per point, ns after the frame's stamp (a 100 ms scan)


def _cloud_fields(modality: str, doppler: bool, timed: bool) -> list[pa.Field]:
    """A cloud's columns. Lists of a field the source does not carry (intensity, Doppler, point
    times) are null, not empty and never zeros."""
    columns = modality_columns(modality)
    fields = [
        pa.field(columns.stamp_ns, pa.int64(), nullable=True),
        pa.field(columns.offset_ns, pa.int64()),
        pa.field(columns.valid, pa.bool_()),
        pa.field(columns.num_points, pa.int32()),
        pa.field(columns.xyz, _POINTS),
        pa.field(columns.intensity, pa.list_(pa.float32()), nullable=True),
    ]
    if timed:
        fields.append(pa.field(columns.time_offset_ns, _TIMES, nullable=True))
    if doppler:
        fields.append(pa.field(columns.doppler, pa.list_(pa.float32()), nullable=True))
        fields.append(pa.field(columns.age_ns, pa.list_(pa.int64())))  # time since the point first appeared
    return fields


EXTRACT_SCHEMA = pa.schema(
    [
        pa.field("sequence", pa.string()),
        pa.field("frame_index", pa.int32()),
        pa.field("stamp_ns", pa.int64()),
        pa.field("drone", pa.string()),
        pa.field("class_id", pa.int16()),
        *_cloud_fields("mid360", doppler=False, timed=True),
        *_cloud_fields("avia", doppler=False, timed=True),
        *_cloud_fields("radar", doppler=True, timed=False),
        pa.field(GT_COLUMNS.stamp_ns, pa.int64(), nullable=True),
        pa.field(GT_COLUMNS.offset_ns, pa.int64()),
        pa.field(GT_COLUMNS.valid, pa.bool_()),
        *(pa.field(name, pa.float64(), nullable=True) for name in (*GT_POSITION_COLUMNS, *GT_VELOCITY_COLUMNS)),
    ]
)

# Spill files: decoded streams before alignment (Arrow IPC, memory-mapped when read back).
SPILL_DIR_PREFIX = ".spill-"
SPILL_FILE = "{part}.{modality}.arrow"
SPILL_CLOUD_SCHEMA = pa.schema(
    [
        pa.field("stamp_ns", pa.int64()),
        pa.field("bag_ns", pa.int64()),
        pa.field("xyz", _POINTS),
        pa.field("intensity", pa.list_(pa.float32()), nullable=True),
        pa.field("doppler", pa.list_(pa.float32()), nullable=True),
        pa.field("time_offset_ns", _TIMES, nullable=True),
    ]
)
SPILL_GT_SCHEMA = pa.schema(
    [pa.field("stamp_ns", pa.int64()), pa.field("bag_ns", pa.int64()),
     *(pa.field(name, pa.float64()) for name in position_columns(""))]
)


def with_format_metadata(schema: pa.Schema, fmt: str, version: int, extra: dict[str, str]) -> pa.Schema:
    meta = {"format": fmt, "format_version": str(version), **extra}
    return schema.with_metadata({k.encode(): v.encode() for k, v in sorted(meta.items())})


def check_format(metadata: dict[bytes, bytes] | None, fmt: str, version: int, where: str, fix: str) -> None:
    """FormatError naming the fix when a file is not `fmt` at `version`."""
    meta = metadata or {}
    found_fmt = meta.get(b"format", b"").decode()
    found_version = meta.get(b"format_version", b"").decode()
    if found_fmt != fmt:
        raise FormatError(f"{where}: not a {fmt} file (format {found_fmt or 'missing'}); {fix}")
    if found_version != str(version):
        raise FormatError(f"{where}: {fmt} version {found_version}, this mmaud-pipe reads version {version}; {fix}")


# --- shards: zero-padded training samples ------------------------------------------------
SHARD_FORMAT = "mmaud-pipe/shards"
SHARD_VERSION = 3  # 3: radar_doppler_known (a source without Doppler); 2: interpolated truth
SHARD_FILE = "{split}/{sequence}-{index:05d}.parquet"
SHARD_MANIFEST = "manifest.json"
SHARD_MAX_ROWS = 4096
SHARD_ROW_GROUP_ROWS = 64
MAX_CLUSTERS = 8  # kept Mid-360 clusters stored per frame (x, y, z, drone probability)
FILTER_DIR = "filter"
FILTER_WEIGHTS = "lstm_filter.safetensors"
FILTER_CONFIG = "lstm_filter.json"
CLUSTER_SPILL_FILE = "{sequence}.arrow"  # phase 1 -> phase 2 of cluster, inside a temporary directory

# --- models: data/models/<variant>/ -------------------------------------------------------
MODEL_WEIGHTS = "weights.safetensors"
MODEL_CONFIG = "config.json"
MODEL_CURVE = "curve.json"
MODEL_CURVE_PLOT = "curve.png"

# --- predict: trajectories of new recordings -------------------------------------------------
TRAJECTORY_FORMAT = "mmaud-pipe/trajectory"
TRAJECTORY_VERSION = 1
TRAJECTORY_FILE = "trajectories/{sequence}.parquet"
TRAJECTORY_SCHEMA = pa.schema([
    pa.field("sequence", pa.string()),
    pa.field("stamp_ns", pa.int64()),
    *(pa.field(name, pa.float64()) for name in position_columns("")),
    *(pa.field(name, pa.float64()) for name in velocity_columns("")),
    pa.field("has_lidar", pa.bool_()),  # the frame had LiDAR points (Avia or kept Mid-360 clusters)
    pa.field("has_radar", pa.bool_()),
    pa.field("drone_type", pa.string(), nullable=True),  # the flight's predicted type (null: no classifier)
    pa.field("frame_type", pa.string(), nullable=True),  # this frame's most likely type
    pa.field("frame_type_probability", pa.float64(), nullable=True),
])

# --- score ----------------------------------------------------------------------------------
# predictions.parquet, one row per sample: sequence, stamp_ns, the truth (gt_valid, then each axis's
# GT_POSITION_COLUMNS and GT_VELOCITY_COLUMNS), then each method's columns below.
PREDICTIONS_FILE = "predictions.parquet"


def method_position_columns(method: str) -> tuple[str, str, str]:
    return position_columns(f"{method}.")


def method_velocity_columns(method: str) -> tuple[str, str, str]:
    return velocity_columns(f"{method}.")


def method_sigma_columns(method: str) -> tuple[str, str, str]:
    """The method's own 1-sigma per axis, in metres (only a method that has one)."""
    return position_columns(f"{method}.std_")


SUBMISSION_FILE = "mmaud_results.csv"  # the UG2+ challenge's name
PLOTS_DIR = "plots"
TRAJECTORY_PLOT = "{sequence}-trajectory.png"
ERROR_PLOT = "{sequence}-error.png"


def shard_fixed_columns(lidar_pad: int, radar_pad: int) -> dict[str, tuple[int, ...]]:
    """The fixed_size_binary columns of a shard: little-endian float32 values of this shape per row."""
    return {"lidar_points": (lidar_pad, 3), "radar_points": (radar_pad, 3), "radar_doppler": (radar_pad,),
            "radar_age_s": (radar_pad,),  # seconds since the point first appeared
            "clusters": (MAX_CLUSTERS, 4)}  # kept centroid xyz + LSTM drone probability


def shard_schema(lidar_pad: int, radar_pad: int) -> pa.Schema:
    """Points as little-endian float32 in fixed_size_binary: the fastest Parquet read path."""
    fixed = shard_fixed_columns(lidar_pad, radar_pad)

    def points(name: str) -> pa.Field:
        return pa.field(name, pa.binary(4 * math.prod(fixed[name])))

    return pa.schema([
        pa.field("sequence", pa.string()),
        pa.field("frame_index", pa.int32()),
        pa.field("stamp_ns", pa.int64()),
        pa.field("split", pa.string()),
        pa.field("drone", pa.string()),
        pa.field("class_id", pa.int16()),
        pa.field(GT_COLUMNS.valid, pa.bool_()),
        pa.field(GT_COLUMNS.stamp_ns, pa.int64()),  # the ground truth's own stamp (0 when invalid)
        *(pa.field(name, pa.float64()) for name in GT_POSITION_COLUMNS),  # zeros when invalid
        *(pa.field(name, pa.float64()) for name in GT_VELOCITY_COLUMNS),  # NaN where unknown
        pa.field("lidar_count", pa.int16()),
        pa.field("lidar_avia_count", pa.int16()),
        points("lidar_points"),
        pa.field("radar_count", pa.int16()),
        points("radar_points"),
        points("radar_doppler"),  # zeros where radar_doppler_known is false
        pa.field("radar_doppler_known", pa.bool_()),
        points("radar_age_s"),
        pa.field("cluster_count", pa.int8()),
        points("clusters"),
    ])
