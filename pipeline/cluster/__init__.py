"""The paper's LiDAR-360 pre-processing: background removal, HDBSCAN, tracklets, LSTM filter."""
