"""File formats at the boundary: bags in and out, atomic writes, Parquet."""
