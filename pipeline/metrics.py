"""Trajectory metrics: position RMSE (m), velocity RMSE (m/s), the challenge's pose MSE (m^2)."""

from __future__ import annotations

import numpy as np


def velocities(stamps_ns: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Finite-difference velocities between consecutive rows, and each pair's dt (s)."""
    dt = np.diff(stamps_ns).astype(np.float64) / 1e9
    return np.diff(positions, axis=0) / np.maximum(dt, 1e-9)[:, None], dt


def trajectory_metrics(stamps_ns: np.ndarray, predicted: np.ndarray, truth_stamps_ns: np.ndarray,
                       truth: np.ndarray, valid: np.ndarray, max_dt_s: float = 0.25) -> dict[str, float]:
    """Metrics over rows with ground truth. Velocities by finite differences over consecutive
    valid rows <= max_dt_s apart: predictions over the row stamps, truth over its own stamps
    (pairs that matched the same ground-truth sample are skipped)."""
    err = np.linalg.norm(predicted[valid] - truth[valid], axis=1)
    v_pred, dt = velocities(stamps_ns, predicted)
    v_true, dt_true = velocities(truth_stamps_ns, truth)
    pair = valid[1:] & valid[:-1] & (dt <= max_dt_s) & (dt_true > 0) & (dt_true <= max_dt_s)
    pair &= np.isfinite(v_pred).all(1) & np.isfinite(v_true).all(1)
    v_err = np.linalg.norm(v_pred[pair] - v_true[pair], axis=1)
    return {
        "position_rmse_m": round(float(np.sqrt(np.mean(err**2))), 4) if len(err) else float("nan"),
        "velocity_rmse_mps": round(float(np.sqrt(np.mean(v_err**2))), 4) if len(v_err) else float("nan"),
        "pose_mse_m2": round(float(np.mean(err**2)), 4) if len(err) else float("nan"),
        "samples": int(valid.sum()),
    }
