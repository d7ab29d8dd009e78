"""Trajectory metrics: position RMSE (m), velocity RMSE (m/s), the challenge's pose MSE (m^2)."""

from __future__ import annotations

import numpy as np

from pipeline.records import TrajectoryMetrics


def velocities(stamps_ns: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Finite-difference velocities between consecutive rows, and each pair's dt (s)."""
    dt = np.diff(stamps_ns).astype(np.float64) / 1e9
    return np.diff(positions, axis=0) / np.maximum(dt, 1e-9)[:, None], dt


def trajectory_errors(stamps_ns: np.ndarray, predicted: np.ndarray, truth_stamps_ns: np.ndarray,
                      truth: np.ndarray, valid: np.ndarray, max_dt_s: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """3-D position errors over rows with ground truth, and velocity errors by finite
    differences over consecutive valid rows <= max_dt_s apart: predictions over the row
    stamps, truth over its own stamps (pairs that matched the same ground-truth sample are
    skipped)."""
    err = np.linalg.norm(predicted[valid] - truth[valid], axis=1)
    v_pred, dt = velocities(stamps_ns, predicted)
    v_true, dt_true = velocities(truth_stamps_ns, truth)
    pair = valid[1:] & valid[:-1] & (dt <= max_dt_s) & (dt_true > 0) & (dt_true <= max_dt_s)
    pair &= np.isfinite(v_pred).all(1) & np.isfinite(v_true).all(1)
    return err, np.linalg.norm(v_pred[pair] - v_true[pair], axis=1)


def summarize(position_err: np.ndarray, velocity_err: np.ndarray) -> TrajectoryMetrics:
    """RMSEs and pose MSE from error arrays (pool several sequences by concatenating them)."""
    nan = float("nan")
    return TrajectoryMetrics(
        position_rmse_m=round(float(np.sqrt(np.mean(position_err**2))), 4) if len(position_err) else nan,
        velocity_rmse_mps=round(float(np.sqrt(np.mean(velocity_err**2))), 4) if len(velocity_err) else nan,
        pose_mse_m2=round(float(np.mean(position_err**2)), 4) if len(position_err) else nan,
        samples=len(position_err),
    )


def trajectory_metrics(stamps_ns: np.ndarray, predicted: np.ndarray, truth_stamps_ns: np.ndarray,
                       truth: np.ndarray, valid: np.ndarray, max_dt_s: float = 0.25) -> TrajectoryMetrics:
    """`summarize` of `trajectory_errors` for one sequence."""
    return summarize(*trajectory_errors(stamps_ns, predicted, truth_stamps_ns, truth, valid, max_dt_s))
