"""One module per on-disk artefact, its writer and reader side by side.

bags (ROS1 / rosbag2 / MCAP in and out), challenge (UG2+ folders in), decoded (extract's
spill of decoded streams), extracted (aligned Parquet + summaries), foreground (cluster's
spill between its two phases), shards (+ manifest, verify), models (fusion weights and
the LSTM filter), predictions (score's Parquet and the UG2+ CSV), atomic (temp + rename).
"""
