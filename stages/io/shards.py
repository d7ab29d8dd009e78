"""Reading shards back: manifest and version checks, verification, tensors for train/score."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.dataset import SampleBatch, batch_from_table, concat
from pipeline.errors import FormatError
from pipeline.schema import SHARD_FORMAT, SHARD_MANIFEST, SHARD_VERSION, check_format, shard_schema
from stages.io.atomic import sha256_file

FIX = "rebuild the shards with `mmaud-pipe cluster` (or `dvc repro cluster`)"


def read_manifest(shards_dir: Path) -> dict[str, Any]:
    path = shards_dir / SHARD_MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise FormatError(f"{path}: missing; {FIX}") from err
    except (OSError, json.JSONDecodeError) as err:
        raise FormatError(f"{path}: unreadable manifest ({err}); {FIX}") from err
    if manifest.get("format") != SHARD_FORMAT:
        raise FormatError(f"{path}: not a {SHARD_FORMAT} manifest; {FIX}")
    if manifest.get("format_version") != SHARD_VERSION:
        raise FormatError(f"{path}: shard format version {manifest.get('format_version')}, this mmaud-pipe "
                          f"reads version {SHARD_VERSION}; {FIX}")
    return manifest


def verify(shards_dir: Path) -> list[str]:
    """Every difference between the shards on disk and the manifest, as one line each."""
    try:
        manifest = read_manifest(shards_dir)
    except FormatError as err:
        return [str(err)]
    problems = []
    expected_schema = shard_schema(manifest["lidar_pad"], manifest["radar_pad"])
    listed = {e["path"]: e for e in manifest["shards"]}
    on_disk = {p.relative_to(shards_dir).as_posix() for p in shards_dir.rglob("*.parquet")}
    for rel in sorted(set(listed) - on_disk):
        problems.append(f"{shards_dir / rel}: missing (listed in the manifest)")
    for rel in sorted(on_disk - set(listed)):
        problems.append(f"{shards_dir / rel}: extra shard, not in the manifest")
    for rel in sorted(set(listed) & on_disk):
        path, entry = shards_dir / rel, listed[rel]
        digest = sha256_file(path)
        if digest != entry["sha256"]:
            problems.append(f"{path}: sha256 {digest[:16]}... differs from the manifest's {entry['sha256'][:16]}...")
            continue
        try:
            meta = pq.read_metadata(path)
            schema = pq.read_schema(path)
        except (OSError, pa.ArrowInvalid) as err:
            problems.append(f"{path}: unreadable Parquet ({err})")
            continue
        if meta.num_rows != entry["rows"]:
            problems.append(f"{path}: {meta.num_rows} rows, the manifest says {entry['rows']}")
        try:
            check_format(schema.metadata, SHARD_FORMAT, SHARD_VERSION, str(path), FIX)
        except FormatError as err:
            problems.append(str(err))
        if not schema.remove_metadata().equals(expected_schema):
            problems.append(f"{path}: schema differs from the manifest's shard schema")
    return problems


def load_split(shards_dir: Path, split: str) -> SampleBatch:
    """All samples of one split as tensors. FormatError on a wrong version or damaged shard."""
    manifest = read_manifest(shards_dir)
    lidar_pad, radar_pad = manifest["lidar_pad"], manifest["radar_pad"]
    batches = []
    for entry in manifest["shards"]:
        if entry["split"] != split:
            continue
        path = shards_dir / entry["path"]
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
                          f"{sorted({e['split'] for e in manifest['shards']})}); check params cluster.splits")
    return concat(batches)
