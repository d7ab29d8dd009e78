"""The world's exact truth of a synthetic recording: `<truth_dir>/<sequence>.parquet`, the prism's
position and velocity at every Mid-360 frame stamp. `synth` writes it beside the recordings; only
`score` reads it (whole-flight figures), never an estimator or a training step."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import FormatError
from pipeline.schema import (
    WORLD_TRUTH_FILE,
    WORLD_TRUTH_FORMAT,
    WORLD_TRUTH_SCHEMA,
    WORLD_TRUTH_VERSION,
    check_format,
    position_columns,
    velocity_columns,
    with_format_metadata,
)
from stages.formats.atomic import atomic_path

FIX = "write it again with `mmaud-pipe synth`"


def truth_file(truth_dir: Path, sequence: str) -> Path:
    return truth_dir / WORLD_TRUTH_FILE.format(sequence=sequence)


def write_world_truth(path: Path, sequence: str, seed: int, stamps_ns: np.ndarray, position_m: np.ndarray,
                      velocity_mps: np.ndarray) -> None:
    schema = with_format_metadata(WORLD_TRUTH_SCHEMA, WORLD_TRUTH_FORMAT, WORLD_TRUTH_VERSION,
                                  {"sequence": sequence, "seed": str(seed)})
    columns = [pa.array(np.asarray(stamps_ns, np.int64))]
    columns += [pa.array(np.asarray(position_m, np.float64)[:, a]) for a in range(3)]
    columns += [pa.array(np.asarray(velocity_mps, np.float64)[:, a]) for a in range(3)]
    with atomic_path(path) as tmp:
        pq.write_table(pa.table(columns, schema=schema), tmp, compression="zstd")


class WorldTruthFile(NamedTuple):
    stamps_ns: np.ndarray  # (n,)
    position_m: np.ndarray  # (n, 3)
    velocity_mps: np.ndarray  # (n, 3)
    seed: int  # the world's


def read_world_truth(path: Path) -> WorldTruthFile:
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as err:
        raise FormatError(f"{path}: unreadable world truth ({err}); {FIX}") from err
    check_format(table.schema.metadata, WORLD_TRUTH_FORMAT, WORLD_TRUTH_VERSION, str(path), FIX)
    stamps = table.column("stamp_ns").to_numpy()
    position = np.stack([table.column(name).to_numpy() for name in position_columns("")], axis=1)
    velocity = np.stack([table.column(name).to_numpy() for name in velocity_columns("")], axis=1)
    meta = table.schema.metadata or {}
    return WorldTruthFile(stamps, position, velocity, int(meta.get(b"seed", b"-1")))


def truth_at_frames(truth: WorldTruthFile, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The truth at each of a flight's frames, by stamp (NaN where the file holds none)."""
    order = np.argsort(truth.stamps_ns, kind="stable")
    known = truth.stamps_ns[order]
    at = np.clip(np.searchsorted(known, stamps_ns), 0, max(len(known) - 1, 0))
    hit = (known[at] == stamps_ns) if len(known) else np.zeros(len(stamps_ns), bool)
    position = np.where(hit[:, None], truth.position_m[order][at], np.nan)
    velocity = np.where(hit[:, None], truth.velocity_mps[order][at], np.nan)
    return position, velocity
