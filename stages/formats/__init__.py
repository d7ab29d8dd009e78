"""One module per on-disk artefact, its writer and reader side by side.

bags/ (a package, one module per container: ros1, mcap, sqlite3, each with its reader helpers
and its salvage scan; chunks the chunk codec they share; the package itself opens, scans and
writes any of them), challenge (UG2+ folders in), decoded (extract's spill of decoded streams),
extracted (aligned Parquet + summaries), foreground (cluster's spill between its two phases),
shards (the shard codec, manifest, verify), cluster_filter (the LSTM cluster filter's weights),
models (trained variants), predictions (score's Parquet and the UG2+ CSV), trajectories
(predict's), atomic (temp + rename, the output lock).
"""
