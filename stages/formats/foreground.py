"""cluster's spill between its phases: per frame, what the shard row will be built from.

Phase 1 writes one Arrow IPC file per sequence (`CLUSTER_SPILL_FILE`, in a temporary
directory): the extracted file's scalar columns, the Avia and radar clouds, and the
Mid-360 foreground points with their HDBSCAN labels. Phase 2 reads it back once the filter
is trained. The main process never holds more than one sequence's points.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.schema import (
    AVIA_COLUMNS,
    CLUSTER_SPILL_FILE,
    FRAME_COLUMNS,
    FRAME_TRUTH_COLUMNS,
    RADAR_COLUMNS,
)
from stages.formats.decoded import list_array
from stages.formats.extracted import list_column_frames

# Columns copied from the extracted file as they are (their Arrow types are kept): what phase 2
# builds a shard row from besides the foreground.
CARRIED = [*FRAME_COLUMNS, *FRAME_TRUTH_COLUMNS, AVIA_COLUMNS.xyz, RADAR_COLUMNS.xyz, RADAR_COLUMNS.doppler,
           RADAR_COLUMNS.age_ns]
# The spill's own columns: each frame's Mid-360 foreground points (flat xyz) and their HDBSCAN labels.
_FOREGROUND_XYZ = "foreground_xyz"
_FOREGROUND_LABEL = "foreground_label"


def foreground_file(directory: Path, sequence: str) -> Path:
    return directory / CLUSTER_SPILL_FILE.format(sequence=sequence)


def write_foreground(path: Path, extracted: pa.Table, foreground: list[np.ndarray], labels: list[np.ndarray]) -> None:
    """The carried columns of `extracted` plus each frame's foreground points and labels."""
    table = extracted.select(CARRIED).append_column(_FOREGROUND_XYZ, list_array([f.reshape(-1) for f in foreground]))
    offsets = np.concatenate([[0], np.cumsum([len(x) for x in labels])]).astype(np.int32)
    values = np.concatenate(labels).astype(np.int32) if labels else np.empty(0, np.int32)
    table = table.append_column(_FOREGROUND_LABEL, pa.ListArray.from_arrays(pa.array(offsets), pa.array(values)))
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, table.schema) as writer:
        writer.write_table(table)


class Foreground:
    """One sequence's spill, memory-mapped."""

    def __init__(self, path: Path) -> None:
        self._source = pa.memory_map(str(path), "r")
        self.table = pa.ipc.open_file(self._source).read_all()

    def frames(self, column: str, width: int) -> list[np.ndarray]:
        return list_column_frames(self.table.column(column), width)

    def optional_frames(self, column: str, width: int) -> list[np.ndarray | None]:
        """As `frames`, None for a frame whose list is null (its source lacks the field)."""
        missing = self.table.column(column).is_null().to_numpy(zero_copy_only=False)
        return [None if gone else f for f, gone in zip(self.frames(column, width), missing, strict=True)]

    def foreground(self) -> list[np.ndarray]:
        """Each frame's Mid-360 foreground points, (n, 3)."""
        return self.frames(_FOREGROUND_XYZ, 3)

    def labels(self) -> list[np.ndarray]:
        return self.integers(_FOREGROUND_LABEL)

    def integers(self, column: str) -> list[np.ndarray]:
        """An integer list column, one int64 array per frame."""
        array = self.table.column(column).combine_chunks()
        offsets = np.asarray(array.offsets)
        values = array.values.to_numpy().astype(np.int64)
        return [values[offsets[i] : offsets[i + 1]] for i in range(len(array))]

    def close(self) -> None:
        self._source.close()
