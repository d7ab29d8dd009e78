"""score's outputs per sample: every method's track (Parquet) and the UG2+ submission CSV."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.dataset import SampleBatch
from stages.formats.atomic import atomic_path, write_bytes_atomic


def write_predictions(path: Path, batch: SampleBatch, tracks: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Columns `<method>.<axis>_m` and `<method>.v<axis>_mps` beside the ground truth, one row per sample."""
    cols: dict[str, pa.Array] = {"sequence": pa.array(batch.sequence.tolist(), pa.string()),
                                 "stamp_ns": pa.array(batch.stamp_ns, pa.int64()),
                                 "gt_valid": pa.array(batch.gt_valid.numpy())}
    for a, axis in enumerate("xyz"):
        cols[f"gt_{axis}_m"] = pa.array(batch.target[:, a].numpy().astype(np.float64))
        cols[f"gt_v{axis}_mps"] = pa.array(batch.target_velocity[:, a].numpy().astype(np.float64))
    for method, (pos, vel) in tracks.items():
        for a, axis in enumerate("xyz"):
            cols[f"{method}.{axis}_m"] = pa.array(pos[:, a])
            cols[f"{method}.v{axis}_mps"] = pa.array(vel[:, a])
    with atomic_path(path) as tmp:
        pq.write_table(pa.table(cols), tmp, compression="zstd")


def write_submission(path: Path, batch: SampleBatch, positions: np.ndarray, sequences: dict[str, np.ndarray]) -> None:
    """UG2+ format `Sequence,Timestamp,Position,Classification`: ROS seconds with six decimals,
    `(x,y,z)`. Classification is the class id the recording carries; mmaud-pipe does not classify."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["Sequence", "Timestamp", "Position", "Classification"])
    for name, idx in sequences.items():
        for i in idx:
            sec, nsec = divmod(int(batch.stamp_ns[i]), 1_000_000_000)
            x, y, z = positions[i]
            writer.writerow([name, f"{sec}.{nsec // 1000:06d}", f"({x:.4f},{y:.4f},{z:.4f})", int(batch.class_id[i])])
    write_bytes_atomic(path, buf.getvalue().encode())
