"""The shards: zero-padded training samples in Parquet, their manifest, and the tensors train
and score read back (`stages/verify.py` checks shards against their manifest). The codec of a
shard row (`shard_rows`, `batch_from_table`) is derived from `pipeline.schema.shard_schema` and
`shard_fixed_columns`, writer and reader side by side; docs/FORMAT.md documents the columns.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from pipeline.dataset import ModelInputs, SampleBatch, concat
from pipeline.errors import FormatError
from pipeline.padding import mask
from pipeline.records import ShardEntry, ShardManifest
from pipeline.schema import (
    FRAME_COLUMNS,
    GT_COLUMNS,
    GT_POSITION_COLUMNS,
    GT_VELOCITY_COLUMNS,
    SHARD_FILE,
    SHARD_FORMAT,
    SHARD_MANIFEST,
    SHARD_MAX_ROWS,
    SHARD_ROW_GROUP_ROWS,
    SHARD_VERSION,
    check_format,
    shard_fixed_columns,
    shard_schema,
    with_format_metadata,
)
from stages.formats.atomic import atomic_path, sha256_file

FIX = "rebuild the shards with `mmaud-pipe cluster` (or `dvc repro cluster`)"


# --- a shard row: the codec ----------------------------------------------------------------


def _encode_fixed(values: np.ndarray, shape: tuple[int, ...], rows: int) -> pa.Array:
    flat = np.ascontiguousarray(values, dtype="<f4").view(np.uint8).reshape(-1)
    width = 4 * math.prod(shape)
    return pa.FixedSizeBinaryArray.from_buffers(pa.binary(width), rows, [None, pa.py_buffer(flat)])


def _decode_fixed(column: pa.ChunkedArray | pa.Array, shape: tuple[int, ...]) -> np.ndarray:
    """fixed_size_binary column -> writable float32 array (copy: Arrow buffers are read-only)."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    width = array.type.byte_width
    data = np.frombuffer(array.buffers()[1], np.uint8)[array.offset * width : (array.offset + len(array)) * width]
    return data.view("<f4").reshape(len(array), *shape).copy()


def shard_rows(carried: pa.Table, split: str, inputs: ModelInputs, lidar_pad: int, radar_pad: int) -> pa.Table:
    """One row per frame: the extracted file's scalars (`carried`) and the padded inputs."""
    n = carried.num_rows
    schema = shard_schema(lidar_pad, radar_pad)
    fixed = shard_fixed_columns(lidar_pad, radar_pad)

    def column(name: str) -> pa.Array | pa.ChunkedArray:
        if name in fixed:
            return _encode_fixed(getattr(inputs, name), fixed[name], n)
        if name in FRAME_COLUMNS:  # as the extracted file has them
            return carried.column(name)
        if name == "split":
            return pa.array([split] * n, pa.string())
        if name == GT_COLUMNS.valid:
            return pa.array(carried.column(name).to_numpy(zero_copy_only=False))
        if name == GT_COLUMNS.stamp_ns:
            return pa.array(carried.column(name).fill_null(0).to_numpy(), pa.int64())
        if name in GT_POSITION_COLUMNS:  # zero where unknown
            return pa.array(np.nan_to_num(carried.column(name).to_numpy(zero_copy_only=False).astype(np.float64),
                                          nan=0.0))
        if name in GT_VELOCITY_COLUMNS:  # NaN where unknown
            return pa.array(carried.column(name).to_numpy(zero_copy_only=False).astype(np.float64))
        return pa.array(getattr(inputs, name))  # the counts

    return pa.table([column(f.name) for f in schema], schema=schema)


def batch_from_table(table: pa.Table, lidar_pad: int, radar_pad: int) -> SampleBatch:
    """Shard rows -> writable tensors with padding masks."""
    points = {name: torch.from_numpy(_decode_fixed(table.column(name), shape))
              for name, shape in shard_fixed_columns(lidar_pad, radar_pad).items()}

    def ints(name: str) -> np.ndarray:
        return table.column(name).to_numpy().astype(np.int64)

    def floats(*names: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([table.column(n).to_numpy() for n in names], axis=1).astype(np.float32))

    return SampleBatch(
        lidar_points=points["lidar_points"], lidar_mask=torch.from_numpy(mask(ints("lidar_count"), lidar_pad)),
        lidar_avia_count=torch.from_numpy(ints("lidar_avia_count")),
        radar_points=points["radar_points"], radar_mask=torch.from_numpy(mask(ints("radar_count"), radar_pad)),
        radar_doppler=points["radar_doppler"], radar_age_s=points["radar_age_s"],
        radar_doppler_known=torch.from_numpy(table.column("radar_doppler_known").to_numpy(zero_copy_only=False).copy()),
        gt_position_m=floats(*GT_POSITION_COLUMNS),
        gt_valid=torch.from_numpy(table.column(GT_COLUMNS.valid).to_numpy(zero_copy_only=False).copy()),
        gt_velocity_mps=floats(*GT_VELOCITY_COLUMNS),
        clusters=points["clusters"], cluster_count=torch.from_numpy(ints("cluster_count")),
        stamp_ns=table.column("stamp_ns").to_numpy().copy(),
        gt_stamp_ns=table.column(GT_COLUMNS.stamp_ns).to_numpy().copy(),
        sequence=np.asarray(table.column("sequence").to_pylist(), dtype=object),
        drone=np.asarray(table.column("drone").to_pylist(), dtype=object),
        class_id=table.column("class_id").to_numpy().copy(),
    )


# --- writing ----------------------------------------------------------------------------------


def write_shards(rows: pa.Table, sequence: str, split: str, shards_dir: Path, lidar_pad: int, radar_pad: int,
                 params_fingerprint: str) -> list[ShardEntry]:
    """A sequence's rows as shards of at most SHARD_MAX_ROWS, each written atomically."""
    schema = with_format_metadata(shard_schema(lidar_pad, radar_pad), SHARD_FORMAT, SHARD_VERSION,
                                  {"lidar_pad": str(lidar_pad), "radar_pad": str(radar_pad),
                                   "params": params_fingerprint})
    entries = []
    for index, start in enumerate(range(0, max(rows.num_rows, 1), SHARD_MAX_ROWS)):
        part = rows.slice(start, SHARD_MAX_ROWS).cast(schema)
        rel = SHARD_FILE.format(split=split, sequence=sequence, index=index)
        path = shards_dir / rel
        with atomic_path(path) as tmp:
            pq.write_table(part, tmp, row_group_size=SHARD_ROW_GROUP_ROWS, compression="zstd",
                           compression_level=3, use_dictionary=["sequence", "split", "drone"],
                           write_statistics=["sequence", "stamp_ns", "split"])
        entries.append(ShardEntry(path=rel, rows=part.num_rows, sha256=sha256_file(path), sequence=sequence,
                                  split=split))
    return entries


def write_manifest(shards_dir: Path, manifest: ShardManifest, before_replace: Callable[[], None] | None = None
                   ) -> None:
    """Written last: its presence is what tells readers the shards are whole. `before_replace`
    runs once its text is on disk, just before the rename (cluster moves the new shards then)."""
    with atomic_path(shards_dir / SHARD_MANIFEST, before_replace) as tmp:
        tmp.write_bytes(manifest.to_json().encode())


# --- reading ----------------------------------------------------------------------------------


def read_manifest(shards_dir: Path) -> ShardManifest:
    path = shards_dir / SHARD_MANIFEST
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise FormatError(f"{path}: missing; {FIX}") from err
    except (OSError, json.JSONDecodeError) as err:
        raise FormatError(f"{path}: unreadable manifest ({err}); {FIX}") from err
    if not isinstance(data, dict) or data.get("format") != SHARD_FORMAT:
        raise FormatError(f"{path}: not a {SHARD_FORMAT} manifest; {FIX}")
    if data.get("format_version") != SHARD_VERSION:
        raise FormatError(f"{path}: shard format version {data.get('format_version')}, this mmaud-pipe "
                          f"reads version {SHARD_VERSION}; {FIX}")
    try:
        return ShardManifest.from_json(json.dumps(data), str(path))
    except FormatError as err:
        raise FormatError(f"{err}; {FIX}") from err


def load_all_splits(shards_dir: Path) -> dict[str, SampleBatch]:
    """Every split's samples, each shard read once, by split name (sorted)."""
    manifest = read_manifest(shards_dir)
    return {split: _load(shards_dir, manifest, split) for split in sorted({e.split for e in manifest.shards})}


def concat_splits(splits: dict[str, SampleBatch]) -> SampleBatch:
    """The samples of every split (as `load_all`) from `load_all_splits`."""
    return concat(list(splits.values()))


def split_of_batches(splits: dict[str, SampleBatch], split: str, shards_dir: Path) -> SampleBatch:
    """One split of `load_all_splits`, or the error `load_split` gives."""
    if split not in splits:
        raise _no_split(shards_dir, split, sorted(splits))
    return splits[split]


def load_all(shards_dir: Path) -> SampleBatch:
    """Every split's samples (e.g. for a classifier whose flights cross the trajectory splits)."""
    return concat_splits(load_all_splits(shards_dir))


def load_split(shards_dir: Path, split: str) -> SampleBatch:
    """All samples of one split as tensors. FormatError on a wrong version or damaged shard."""
    return _load(shards_dir, read_manifest(shards_dir), split)


def _no_split(shards_dir: Path, split: str, found: list[str]) -> FormatError:
    return FormatError(f"{shards_dir}: no shards of split {split!r} (splits: {found}); check params cluster.splits")


def _load(shards_dir: Path, manifest: ShardManifest, split: str) -> SampleBatch:
    lidar_pad, radar_pad = manifest.lidar_pad, manifest.radar_pad
    batches = []
    for entry in manifest.shards:
        if entry.split != split:
            continue
        path = shards_dir / entry.path
        try:
            parquet = pq.ParquetFile(path)
            check_format(parquet.schema_arrow.metadata, SHARD_FORMAT, SHARD_VERSION, str(path), FIX)
            for group in range(parquet.num_row_groups):
                batches.append(batch_from_table(parquet.read_row_group(group), lidar_pad, radar_pad))
        except FormatError:
            raise
        except (OSError, pa.ArrowInvalid, ValueError) as err:
            raise FormatError(f"{path}: damaged shard ({type(err).__name__}: {err}); run `mmaud-pipe verify "
                              f"{shards_dir}` and {FIX}") from err
    if not batches:
        raise _no_split(shards_dir, split, sorted({e.split for e in manifest.shards}))
    return concat(batches)
