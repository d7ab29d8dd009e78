"""One module per on-disk artefact, its writer and reader side by side.

bags (ROS1 / rosbag2 / MCAP in and out; chunks is the ROS1 chunk codec, salvage the scan of a
damaged bag), challenge (UG2+ folders in), decoded (extract's spill of decoded streams),
extracted (aligned Parquet + summaries), foreground (cluster's spill between its two phases),
shards (the shard codec, manifest, verify), cluster_filter (the LSTM cluster filter's weights),
models (trained variants), predictions (score's Parquet and the UG2+ CSV), trajectories
(predict's), atomic (temp + rename, the output lock).
"""
