"""verify: every shard of a shards directory against its manifest (sha256, rows, format version,
schema), so a copied or pulled shards directory can be trusted before train or score read it."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import FormatError
from pipeline.schema import SHARD_FORMAT, SHARD_VERSION, check_format, shard_schema
from stages.formats.atomic import sha256_file
from stages.formats.shards import FIX, read_manifest


def run(shards_dir: Path) -> list[str]:
    """Every difference between the shards on disk and the manifest, as one line each (none:
    the shards are whole). A manifest that cannot be read is the one difference."""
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
