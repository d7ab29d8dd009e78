"""Classical estimation over time: Kalman filters, the robust smoother and causal tracker, gap filling."""
