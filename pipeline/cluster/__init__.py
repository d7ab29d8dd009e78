"""The paper's LiDAR-360 pre-processing: background removal, HDBSCAN, tracks, LSTM filter."""
