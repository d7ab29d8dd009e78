"""extract's spill: decoded streams before alignment, as Arrow IPC files.

One file per modality and decode job (`SPILL_FILE`), written a batch of frames at a time by
`DecodedWriter`; `DecodedStream` reads one modality's files back with the stamps up front
and the point lists a record batch at a time on demand, so memory stays at a few batches
however long the recording is. The files live in a temporary directory of one sequence.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.recording.codec import Cloud, GroundTruthPoint
from pipeline.schema import MODALITIES, SPILL_CLOUD_SCHEMA, SPILL_FILE, SPILL_GT_SCHEMA, position_columns

SPILL_BATCH_FRAMES = 32


def spill_file(directory: Path, part: str, modality: str) -> Path:
    return directory / SPILL_FILE.format(part=part, modality=modality)


def spill_schema(modality: str) -> pa.Schema:
    return SPILL_GT_SCHEMA if modality == "gt" else SPILL_CLOUD_SCHEMA


def list_array(chunks: list[np.ndarray | None], value_type: pa.DataType | None = None) -> pa.ListArray:
    """A list column (of float32 unless `value_type` says) of flat per-frame arrays; None is a
    null list (the frame lacks the field)."""
    value_type = value_type or pa.float32()
    lengths = np.array([0 if c is None else len(c) for c in chunks], np.int32)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    dtype = value_type.to_pandas_dtype()
    present = [np.asarray(c).reshape(-1) for c in chunks if c is not None]
    values = np.concatenate(present).astype(dtype) if present else np.empty(0, dtype)
    missing = np.array([c is None for c in chunks], bool)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values, value_type),
                                    mask=pa.array(missing) if missing.any() else None)


class DecodedWriter:
    """Buffered Arrow IPC writers, one per modality, for one decode job (`part`)."""

    def __init__(self, directory: Path, part: str) -> None:
        self.directory, self.part = directory, part
        self.rows: dict[str, list[dict[str, Any]]] = {m: [] for m in MODALITIES}
        self.writers: dict[str, pa.ipc.RecordBatchFileWriter] = {}

    def add(self, modality: str, bag_ns: int, frame: Cloud | GroundTruthPoint) -> None:
        if isinstance(frame, GroundTruthPoint):
            row: dict[str, Any] = {"stamp_ns": frame.stamp_ns, "bag_ns": bag_ns,
                                   **dict(zip(position_columns(""), frame.xyz_m, strict=True))}
        else:
            row = {"stamp_ns": frame.stamp_ns, "bag_ns": bag_ns, "xyz": frame.xyz.reshape(-1),
                   "intensity": frame.intensity, "doppler": frame.doppler, "time_offset_ns": frame.time_offset_ns}
        self.rows[modality].append(row)
        if len(self.rows[modality]) >= SPILL_BATCH_FRAMES:
            self._flush(modality)

    def _flush(self, modality: str) -> None:
        rows = self.rows[modality]
        if not rows:
            return
        schema = spill_schema(modality)
        if modality == "gt":
            arrays = [pa.array([r[n] for r in rows], schema.field(n).type) for n in schema.names]
        else:
            arrays = [pa.array([r[n] for r in rows], pa.int64()) for n in ("stamp_ns", "bag_ns")]
            arrays += [list_array([r[n] for r in rows], schema.field(n).type.value_type)
                       for n in ("xyz", "intensity", "doppler", "time_offset_ns")]
        if modality not in self.writers:
            self.writers[modality] = pa.ipc.new_file(str(spill_file(self.directory, self.part, modality)), schema)
        self.writers[modality].write_batch(pa.record_batch(arrays, schema=schema))
        rows.clear()

    def close(self) -> None:
        for modality in MODALITIES:
            self._flush(modality)
        for writer in self.writers.values():
            writer.close()


class DecodedStream:
    """One modality's spill files (the parts in time order), read a record batch at a time.

    Stamps (and the small ground-truth columns) are read up front; point lists are fetched
    per output row group from the few batches it needs.
    """

    CACHED_BATCHES = 4

    def __init__(self, directory: Path, parts: list[str], modality: str) -> None:
        self.schema = schema = spill_schema(modality)
        paths = [p for p in (spill_file(directory, part, modality) for part in parts) if p.exists()]
        self._files = [pa.OSFile(str(p)) for p in paths]
        self._readers = [pa.ipc.open_file(f) for f in self._files]
        self._batches = [(r, b) for r, reader in enumerate(self._readers) for b in range(reader.num_record_batches)]
        scalar_names = [n for n in schema.names if not pa.types.is_list(schema.field(n).type)]
        scalars: dict[str, list[np.ndarray]] = {n: [] for n in scalar_names}
        sizes = []
        for r, b in self._batches:
            batch = self._readers[r].get_batch(b)
            sizes.append(batch.num_rows)
            for name in scalars:
                scalars[name].append(batch.column(name).to_numpy())
        self.columns = {n: (np.concatenate(v) if v else np.zeros(0, schema.field(n).type.to_pandas_dtype()))
                        for n, v in scalars.items()}
        self.starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._cache: OrderedDict[int, pa.RecordBatch] = OrderedDict()

    def __len__(self) -> int:
        return int(self.starts[-1])

    def close(self) -> None:
        for f in self._files:
            f.close()

    def _batch(self, i: int) -> pa.RecordBatch:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        r, b = self._batches[i]
        batch = self._readers[r].get_batch(b)
        self._cache[i] = batch
        if len(self._cache) > self.CACHED_BATCHES:
            self._cache.popitem(last=False)
        return batch

    def scalar(self, name: str, rows: np.ndarray) -> np.ndarray:
        column = self.columns[name]
        return column[np.maximum(rows, 0)] if len(column) else np.zeros(len(rows), column.dtype)

    def lists(self, name: str, rows: np.ndarray) -> pa.ListArray:
        """Rows of a list column; -1 gives an empty list, a frame without the field a null one."""
        valid = rows >= 0
        lengths = np.zeros(len(rows), np.int32)
        missing = np.zeros(len(rows), bool)
        pieces = []
        if valid.any():
            wanted = rows[valid]
            batch_of = np.searchsorted(self.starts, wanted, side="right") - 1
            needed = np.unique(batch_of)
            arrays = [self._batch(int(i)).column(name) for i in needed]
            base = np.concatenate([[0], np.cumsum([len(a) for a in arrays])])
            local = base[np.searchsorted(needed, batch_of)] + (wanted - self.starts[batch_of])
            taken = pa.concat_arrays(arrays).take(pa.array(local))
            missing[valid] = taken.is_null().to_numpy(zero_copy_only=False)
            lengths[valid] = np.diff(np.asarray(taken.offsets))
            pieces.append(taken.flatten())
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
        values = pieces[0] if pieces else pa.array([], self.schema.field(name).type.value_type)
        return pa.ListArray.from_arrays(pa.array(offsets), values, mask=pa.array(missing) if missing.any() else None)
