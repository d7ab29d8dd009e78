"""`predict`'s per-flight trajectories: `trajectories/<sequence>.parquet` (writer and reader)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import FormatError
from pipeline.schema import (
    TRAJECTORY_FILE,
    TRAJECTORY_FORMAT,
    TRAJECTORY_SCHEMA,
    TRAJECTORY_VERSION,
    check_format,
    position_columns,
    velocity_columns,
    with_format_metadata,
)
from stages.formats.atomic import atomic_path


def trajectory_file(out_dir: Path, sequence: str) -> Path:
    return out_dir / TRAJECTORY_FILE.format(sequence=sequence)


def write_trajectory(path: Path, sequence: str, method: str, stamps_ns: np.ndarray, position_m: np.ndarray,
                     velocity_mps: np.ndarray, has_lidar: np.ndarray, has_radar: np.ndarray, drone_type: str | None,
                     frame_type: list[str] | None, frame_type_probability: np.ndarray | None) -> None:
    """One flight's trajectory; the method's name rides in the schema metadata."""
    n = len(stamps_ns)
    schema = with_format_metadata(TRAJECTORY_SCHEMA, TRAJECTORY_FORMAT, TRAJECTORY_VERSION,
                                  {"sequence": sequence, "method": method})
    cols = {"sequence": pa.array([sequence] * n, pa.string()), "stamp_ns": pa.array(stamps_ns, pa.int64()),
            **{name: pa.array(position_m[:, k]) for k, name in enumerate(position_columns(""))},
            **{name: pa.array(velocity_mps[:, k]) for k, name in enumerate(velocity_columns(""))},
            "has_lidar": pa.array(has_lidar), "has_radar": pa.array(has_radar),
            "drone_type": pa.array([drone_type] * n, pa.string()),
            "frame_type": pa.array(frame_type, pa.string()) if frame_type is not None else pa.nulls(n, pa.string()),
            "frame_type_probability": (pa.array(frame_type_probability, pa.float64()) if frame_type_probability
                                       is not None else pa.nulls(n, pa.float64()))}
    with atomic_path(path) as tmp:
        pq.write_table(pa.table([cols[f.name] for f in schema], schema=schema), tmp, compression="zstd")


def read_trajectory(path: Path) -> pa.Table:
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as err:
        raise FormatError(f"{path}: not a readable trajectory ({err}); rerun `mmaud-pipe predict`") from err
    check_format(table.schema.metadata, TRAJECTORY_FORMAT, TRAJECTORY_VERSION, str(path),
                 "rerun `mmaud-pipe predict`")
    return table
