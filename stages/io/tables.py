"""Reading the project's own Parquet files: version checks and fast list-column access."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import FormatError
from pipeline.schema import EXTRACT_FORMAT, EXTRACT_VERSION, check_format


def read_extracted(path: Path, columns: list[str]) -> pa.Table:
    """Columns of an extracted file, after checking its format and version."""
    try:
        meta = pq.read_schema(path).metadata
    except (OSError, pa.ArrowInvalid) as err:
        raise FormatError(f"{path}: not a readable Parquet file ({err}); rerun `mmaud-pipe extract`") from err
    check_format(meta, EXTRACT_FORMAT, EXTRACT_VERSION, str(path), "rerun `mmaud-pipe extract` to rebuild it")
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
