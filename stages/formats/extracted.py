"""The extracted format: one aligned Parquet file per sequence, its summary, the run summary.

Writer (`write_extracted`) and readers (`read_extracted`, `list_column_frames`) side by
side; columns are declared in `pipeline.schema.EXTRACT_SCHEMA` and documented in
docs/FORMAT.md. The run summary is written last and lists the sequences of the last
finished run, so `finished_extraction` never hands a killed run to `cluster`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import FormatError, InputError
from pipeline.recording.align import SequenceAlignment, TruthAtStamps
from pipeline.records import ExtractRunSummary, SequenceSummary
from pipeline.schema import (
    EXTRACT_FILE,
    EXTRACT_FORMAT,
    EXTRACT_ROW_GROUP_ROWS,
    EXTRACT_RUN_SUMMARY,
    EXTRACT_SCHEMA,
    EXTRACT_SUMMARY_FILE,
    EXTRACT_VERSION,
    GT_COLUMNS,
    GT_POSITION_COLUMNS,
    GT_VELOCITY_COLUMNS,
    MODALITIES,
    check_format,
    modality_columns,
    with_format_metadata,
)
from stages.formats.atomic import atomic_path, write_json
from stages.formats.decoded import DecodedStream

REBUILD = "rerun `mmaud-pipe extract` to rebuild it"


def extracted_file(out_dir: Path, sequence: str) -> Path:
    return out_dir / EXTRACT_FILE.format(sequence=sequence)


def summary_file(out_dir: Path, sequence: str) -> Path:
    return out_dir / EXTRACT_SUMMARY_FILE.format(sequence=sequence)


# --- writing ----------------------------------------------------------------------------------


def write_extracted(path: Path, sequence: str, drone: str | None, class_id: int, alignment: SequenceAlignment,
                    truth: TruthAtStamps, radar_age_ns: list[np.ndarray], streams: dict[str, DecodedStream],
                    params_fingerprint: str, sources: list[str],
                    before_replace: Callable[[], None] | None = None) -> None:
    """`radar_age_ns[r]`: the ages of the points of radar stream row r."""
    """The aligned rows of one sequence, a row group at a time from the decoded streams."""
    schema = with_format_metadata(EXTRACT_SCHEMA, EXTRACT_FORMAT, EXTRACT_VERSION, {
        "sequence": sequence, "params": params_fingerprint, "sources": json.dumps(sources)})
    ref_ns = alignment.reference_ns
    with atomic_path(path, before_replace) as tmp, pq.ParquetWriter(
            str(tmp), schema, compression="zstd", compression_level=1, use_dictionary=["sequence", "drone"],
            write_statistics=["stamp_ns", "frame_index"]) as writer:
        for start in range(0, len(ref_ns), EXTRACT_ROW_GROUP_ROWS):
            rows = slice(start, start + EXTRACT_ROW_GROUP_ROWS)
            writer.write_table(_row_group(sequence, drone, class_id, start, ref_ns[rows], alignment, truth,
                                          radar_age_ns, rows, streams, schema))


def _row_group(sequence: str, drone: str | None, class_id: int, first_index: int, ref_ns: np.ndarray,
               alignment: SequenceAlignment, truth: TruthAtStamps, radar_age_ns: list[np.ndarray], rows: slice,
               streams: dict[str, DecodedStream], schema: pa.Schema) -> pa.Table:
    n = len(ref_ns)
    cols: dict[str, pa.Array] = {
        "sequence": pa.array([sequence] * n, pa.string()),
        "frame_index": pa.array(np.arange(first_index, first_index + n, dtype=np.int32)),
        "stamp_ns": pa.array(ref_ns, pa.int64()),
        "drone": pa.array([drone] * n, pa.string()),
        "class_id": pa.array(np.full(n, class_id, np.int16)),
    }
    for modality in MODALITIES:
        match = alignment.matches[modality]
        picked, offset = match.rows[rows], match.offset_ns[rows]
        valid = picked >= 0
        stream = streams[modality]
        columns = modality_columns(modality)
        cols[columns.stamp_ns] = pa.array(stream.scalar("stamp_ns", picked), pa.int64(), mask=~valid)
        cols[columns.offset_ns] = pa.array(offset, pa.int64())
        if columns == GT_COLUMNS:  # the truth at the row stamp; gt_stamp_ns is the nearest sample's
            known = truth.valid[rows]
            cols[GT_COLUMNS.valid] = pa.array(known)
            for a, (position, velocity_column) in enumerate(zip(GT_POSITION_COLUMNS, GT_VELOCITY_COLUMNS,
                                                                 strict=True)):
                cols[position] = pa.array(truth.xyz_m[rows, a], pa.float64(), mask=~known)
                velocity = truth.velocity_mps[rows, a]
                cols[velocity_column] = pa.array(velocity, pa.float64(), mask=~np.isfinite(velocity))
            continue
        cols[columns.valid] = pa.array(valid)
        xyz = stream.lists("xyz", picked)
        cols[columns.num_points] = pa.array((np.diff(np.asarray(xyz.offsets)) // 3).astype(np.int32))
        cols[columns.xyz] = xyz
        cols[columns.intensity] = stream.lists("intensity", picked)
        if columns.time_offset_ns in schema.names:
            cols[columns.time_offset_ns] = stream.lists("time_offset_ns", picked)
        if columns.doppler in schema.names:
            cols[columns.doppler] = stream.lists("doppler", picked)
            ages = [radar_age_ns[r] if r >= 0 else np.zeros(0, np.int64) for r in picked]
            offsets = np.concatenate([[0], np.cumsum([len(a) for a in ages])]).astype(np.int32)
            values = np.concatenate(ages) if ages else np.zeros(0, np.int64)
            cols[columns.age_ns] = pa.ListArray.from_arrays(pa.array(offsets), pa.array(values, pa.int64()))
    return pa.table([cols[name] for name in schema.names], schema=schema)


def write_sequence_summary(out_dir: Path, summary: SequenceSummary) -> None:
    write_json(summary_file(out_dir, summary.sequence), summary)


def write_run_summary(out_dir: Path, summary: ExtractRunSummary) -> None:
    write_json(out_dir / EXTRACT_RUN_SUMMARY, summary)


def drop_run_summary(out_dir: Path) -> None:
    """Before a run replaces its first sequence file: until it finishes, `cluster` refuses the
    directory instead of reading old and new sequences side by side."""
    (out_dir / EXTRACT_RUN_SUMMARY).unlink(missing_ok=True)


# --- reading ----------------------------------------------------------------------------------


def read_sequence_summary(out_dir: Path, sequence: str) -> SequenceSummary | None:
    """The summary of an earlier run, or None when there is none or it cannot be read."""
    path = summary_file(out_dir, sequence)
    try:
        return SequenceSummary.from_json(path.read_text(), str(path))
    except (OSError, FormatError):
        return None


def finished_extraction(extracted_dir: Path) -> list[Path]:
    """The sequence files a finished `extract` run lists; an error if it did not finish."""
    summary_path = extracted_dir / EXTRACT_RUN_SUMMARY
    try:
        sequences = ExtractRunSummary.from_json(summary_path.read_text(), str(summary_path)).sequences
    except FileNotFoundError as err:
        raise InputError(f"{summary_path}: missing, so extract did not finish; rerun `mmaud-pipe extract`") from err
    except (OSError, FormatError) as err:
        raise InputError(f"{summary_path}: unreadable ({err}); rerun `mmaud-pipe extract --force`") from err
    files = [extracted_file(extracted_dir, name) for name in sequences]
    missing = [f.name for f in files if not f.exists()]
    if missing or not files:
        raise InputError(f"{extracted_dir}: extract's summary lists {missing or 'no sequences'} that are not "
                         "there; rerun `mmaud-pipe extract`")
    return files


def read_extracted(path: Path, columns: list[str]) -> pa.Table:
    """Columns of an extracted file, after checking its format and version."""
    try:
        meta = pq.read_schema(path).metadata
    except (OSError, pa.ArrowInvalid) as err:
        raise FormatError(f"{path}: not a readable Parquet file ({err}); rerun `mmaud-pipe extract`") from err
    check_format(meta, EXTRACT_FORMAT, EXTRACT_VERSION, str(path), REBUILD)
    try:
        return pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowInvalid) as err:
        raise FormatError(f"{path}: damaged Parquet data ({err}); rerun `mmaud-pipe extract --force`") from err


def list_column_frames(column: pa.ChunkedArray, width: int) -> list[np.ndarray]:
    """A list<float32> column of flat (x y z ...) rows -> one (N, width) array per row (views)."""
    array = column.combine_chunks()
    offsets = np.asarray(array.offsets)
    values = array.values.to_numpy(zero_copy_only=False)
    return [values[offsets[i] : offsets[i + 1]].reshape(-1, width) for i in range(len(array))]
