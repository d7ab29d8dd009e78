"""The shards: zero-padded training samples in Parquet, their manifest, verification, and
the tensors train and score read back. Writer and readers side by side; columns are
declared in `pipeline.schema.shard_schema` and documented in docs/FORMAT.md.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.dataset import ModelInputs, SampleBatch, batch_from_table, concat
from pipeline.errors import FormatError
from pipeline.records import ShardEntry, ShardManifest
from pipeline.schema import (
    MAX_CLUSTERS,
    SHARD_FILE,
    SHARD_FORMAT,
    SHARD_MANIFEST,
    SHARD_MAX_ROWS,
    SHARD_ROW_GROUP_ROWS,
    SHARD_VERSION,
    check_format,
    shard_schema,
    with_format_metadata,
)
from stages.formats.atomic import atomic_path, sha256_file

FIX = "rebuild the shards with `mmaud-pipe cluster` (or `dvc repro cluster`)"


# --- writing ----------------------------------------------------------------------------------


def _fixed(values: np.ndarray, width: int, rows: int) -> pa.Array:
    flat = np.ascontiguousarray(values, dtype="<f4").view(np.uint8).reshape(-1)
    return pa.FixedSizeBinaryArray.from_buffers(pa.binary(width), rows, [None, pa.py_buffer(flat)])


def shard_rows(carried: pa.Table, split: str, inputs: ModelInputs, lidar_pad: int, radar_pad: int) -> pa.Table:
    """One row per frame: the extracted file's scalars (`carried`) and the padded inputs."""
    n = carried.num_rows
    gt_valid = carried.column("gt_valid").to_numpy(zero_copy_only=False)
    cols = {
        "sequence": carried.column("sequence"), "frame_index": carried.column("frame_index"),
        "stamp_ns": carried.column("stamp_ns"), "split": pa.array([split] * n, pa.string()),
        "drone": carried.column("drone"), "class_id": carried.column("class_id"),
        "gt_valid": pa.array(gt_valid),
        "gt_stamp_ns": pa.array(carried.column("gt_stamp_ns").fill_null(0).to_numpy(), pa.int64()),
        **{f"gt_{a}_m": pa.array(np.nan_to_num(carried.column(f"gt_{a}_m").to_numpy(zero_copy_only=False)
                                               .astype(np.float64), nan=0.0)) for a in "xyz"},
        **{f"gt_v{a}_mps": pa.array(carried.column(f"gt_v{a}_mps").to_numpy(zero_copy_only=False).astype(np.float64))
           for a in "xyz"},
        "lidar_count": pa.array(inputs.lidar_count), "lidar_avia_count": pa.array(inputs.lidar_avia_count),
        "lidar_points": _fixed(inputs.lidar_points, lidar_pad * 12, n),
        "radar_count": pa.array(inputs.radar_count), "radar_points": _fixed(inputs.radar_points, radar_pad * 12, n),
        "radar_doppler": _fixed(inputs.radar_doppler, radar_pad * 4, n),
        "radar_age_s": _fixed(inputs.radar_age_s, radar_pad * 4, n),
        "cluster_count": pa.array(inputs.cluster_count), "clusters": _fixed(inputs.clusters, MAX_CLUSTERS * 16, n),
    }
    schema = shard_schema(lidar_pad, radar_pad)
    return pa.table([cols[f.name] for f in schema], schema=schema)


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


def verify(shards_dir: Path) -> list[str]:
    """Every difference between the shards on disk and the manifest, as one line each."""
    try:
        manifest = read_manifest(shards_dir)
    except FormatError as err:
        return [str(err)]
    problems = []
    expected_schema = shard_schema(manifest.lidar_pad, manifest.radar_pad)
    listed = {e.path: e for e in manifest.shards}
    on_disk = {p.relative_to(shards_dir).as_posix() for p in shards_dir.rglob("*.parquet")}
    for rel in sorted(set(listed) - on_disk):
        problems.append(f"{shards_dir / rel}: missing (listed in the manifest)")
    for rel in sorted(on_disk - set(listed)):
        problems.append(f"{shards_dir / rel}: extra shard, not in the manifest")
    for rel in sorted(set(listed) & on_disk):
        path, entry = shards_dir / rel, listed[rel]
        digest = sha256_file(path)
        if digest != entry.sha256:
            problems.append(f"{path}: sha256 {digest[:16]}... differs from the manifest's {entry.sha256[:16]}...")
            continue
        try:
            meta = pq.read_metadata(path)
            schema = pq.read_schema(path)
        except (OSError, pa.ArrowInvalid) as err:
            problems.append(f"{path}: unreadable Parquet ({err})")
            continue
        if meta.num_rows != entry.rows:
            problems.append(f"{path}: {meta.num_rows} rows, the manifest says {entry.rows}")
        try:
            check_format(schema.metadata, SHARD_FORMAT, SHARD_VERSION, str(path), FIX)
        except FormatError as err:
            problems.append(str(err))
        if not schema.remove_metadata().equals(expected_schema):
            problems.append(f"{path}: schema differs from the manifest's shard schema")
    return problems


def load_all(shards_dir: Path) -> SampleBatch:
    """Every split's samples (e.g. for a classifier whose flights cross the trajectory splits)."""
    manifest = read_manifest(shards_dir)
    return concat([load_split(shards_dir, split) for split in sorted({e.split for e in manifest.shards})])


def load_split(shards_dir: Path, split: str) -> SampleBatch:
    """All samples of one split as tensors. FormatError on a wrong version or damaged shard."""
    manifest = read_manifest(shards_dir)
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
        raise FormatError(f"{shards_dir}: no shards of split {split!r} (splits: "
                          f"{sorted({e.split for e in manifest.shards})}); check params cluster.splits")
    return concat(batches)
