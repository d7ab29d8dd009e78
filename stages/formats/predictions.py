"""score's outputs per sample: every method's track (Parquet) and the UG2+ submission CSV."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.dataset import SampleBatch
from pipeline.errors import FormatError, InputError
from pipeline.schema import (
    GT_COLUMNS,
    GT_POSITION_COLUMNS,
    GT_VELOCITY_COLUMNS,
    method_position_columns,
    method_sigma_columns,
    method_velocity_columns,
)
from stages.formats.atomic import atomic_path, write_bytes_atomic


def write_predictions(path: Path, batch: SampleBatch,
                      tracks: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]) -> None:
    """Columns `<method>.<axis>_m` and `<method>.v<axis>_mps` (and `<method>.std_<axis>_m`, the
    method's own 1-sigma, where it has one) beside the ground truth, one row per sample."""
    cols: dict[str, pa.Array] = {"sequence": pa.array(batch.sequence.tolist(), pa.string()),
                                 "stamp_ns": pa.array(batch.stamp_ns, pa.int64()),
                                 GT_COLUMNS.valid: pa.array(batch.gt_valid.numpy())}
    for a, (position, velocity) in enumerate(zip(GT_POSITION_COLUMNS, GT_VELOCITY_COLUMNS, strict=True)):
        cols[position] = pa.array(batch.gt_position_m[:, a].numpy().astype(np.float64))
        cols[velocity] = pa.array(batch.gt_velocity_mps[:, a].numpy().astype(np.float64))
    for method, (pos, vel, std) in tracks.items():
        for a, (position, velocity) in enumerate(zip(method_position_columns(method), method_velocity_columns(method),
                                                     strict=True)):
            cols[position] = pa.array(pos[:, a])
            cols[velocity] = pa.array(vel[:, a])
        if std is not None:
            for a, sigma in enumerate(method_sigma_columns(method)):
                cols[sigma] = pa.array(std[:, a])
    with atomic_path(path) as tmp:
        pq.write_table(pa.table(cols), tmp, compression="zstd")


def read_predictions(path: Path) -> pa.Table:
    """score's predictions.parquet (FormatError naming the file when it is not one)."""
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as err:
        raise FormatError(f"{path}: not a readable predictions file ({err}); rerun `mmaud-pipe score`") from err
    needed = ("sequence", "stamp_ns", GT_COLUMNS.valid, *GT_POSITION_COLUMNS)
    lacking = [c for c in needed if c not in table.column_names]
    if lacking:
        raise FormatError(f"{path}: no column {lacking[0]!r}: not score's predictions.parquet")
    return table


def write_submission(path: Path, batch: SampleBatch, positions: np.ndarray, sequences: dict[str, np.ndarray],
                     class_ids: dict[str, int]) -> None:
    """The UG2+ CSV at every frame stamp (see `write_submission_rows`)."""
    write_submission_rows(path, [(name, int(batch.stamp_ns[i]), positions[i], class_ids[name])
                                 for name, idx in sequences.items() for i in idx])


def write_submission_rows(path: Path, rows: list[tuple[str, int, np.ndarray, int]]) -> None:
    """UG2+ format `Sequence,Timestamp,Position,Classification`: ROS seconds with six decimals,
    `(x,y,z)`, and the flight's predicted class id (-1 without a classifier; never the label
    the recording carries)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["Sequence", "Timestamp", "Position", "Classification"])
    for name, stamp_ns, (x, y, z), class_id in rows:
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        writer.writerow([name, f"{sec}.{nsec // 1000:06d}", f"({x:.4f},{y:.4f},{z:.4f})", class_id])
    write_bytes_atomic(path, buf.getvalue().encode())


def read_query_stamps(path: Path) -> dict[str, np.ndarray]:
    """The stamps a challenge asks positions at: a CSV with `Sequence` and `Timestamp` (ROS
    seconds, e.g. `1706255621.600227`) columns -> sequence -> int64 ns, parsed exactly."""
    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as err:
        raise InputError(f"{path}: cannot read the query stamps ({err})") from err
    out: dict[str, list[int]] = {}
    for k, row in enumerate(rows):
        try:
            sec, _, frac = row["Timestamp"].strip().partition(".")
            stamp = int(sec) * 1_000_000_000 + int((frac + "000000000")[:9])
            out.setdefault(row["Sequence"].strip(), []).append(stamp)
        except (KeyError, ValueError) as err:
            raise InputError(f"{path}: row {k + 2} needs Sequence and Timestamp (seconds.fraction) columns") from err
    return {name: np.array(sorted(v), np.int64) for name, v in out.items()}
