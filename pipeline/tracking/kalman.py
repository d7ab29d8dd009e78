"""Constant-velocity Kalman filtering and RTS smoothing, per axis, in numpy: the predictor,
the updater and the RTS pass of the LiDAR-only baseline (`pipeline.tracking.baseline`).

The state of each axis is [position, velocity]; the motion model is the order-2
`pipeline.tracking.motion.MotionModel` (white acceleration). The three axes are independent
(diagonal measurement noise), so every step works on (3, 2) states and (3, 2, 2) covariances
at once. The robust smoother over richer detections (Doppler couples the axes) stacks the
same model's blocks into one full state (`pipeline.tracking.smoother`).

Why hand-written rather than filterpy or Stone Soup: filterpy's `KalmanFilter` is one dense
6-D filter stepped by Python calls, and is no longer maintained; Stone Soup has gating,
initiators and deleters as components but builds Python objects per state and detection.
What is needed here (per-frame measurement noise, gating, M-of-N track management,
re-seeding, RTS over track segments) is a few lines each on top of these primitives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.tracking.motion import MotionModel


def predict(x: np.ndarray, p: np.ndarray, dt_s: float, model: MotionModel) -> tuple[np.ndarray, np.ndarray]:
    """x (3, 2), p (3, 2, 2) -> predicted state and covariance after dt."""
    return predict_with(x, p, model.transition(dt_s), model.process_noise(dt_s))


def predict_with(x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`predict` with the model's transition f and process noise q over dt given (one axis's
    blocks): many tracks predicted over one frame's dt build them once."""
    return x @ f.T, f @ p @ f.T + q


def innovation(x: np.ndarray, p: np.ndarray, z: np.ndarray, r_var: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Position innovation (3,), its variance (3,), and the Mahalanobis distance squared."""
    nu = z - x[:, 0]
    s = p[:, 0, 0] + r_var
    return nu, s, float((nu**2 / s).sum())


def update(x: np.ndarray, p: np.ndarray, z: np.ndarray, r_var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position measurement z (3,) with per-axis variance r_var (3,)."""
    nu, s, _ = innovation(x, p, z, r_var)
    k = p[:, :, 0] / s[:, None]  # (3, 2) gain
    x = x + k * nu[:, None]
    p = p - k[:, :, None] * p[:, 0, None, :]
    return x, 0.5 * (p + np.swapaxes(p, 1, 2))  # keep it symmetric


def initial_state(z: np.ndarray, position_var: np.ndarray, velocity_std_mps: float,
                  velocity: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    x = np.stack([z, np.zeros(3) if velocity is None else velocity], axis=1)
    p = np.zeros((3, 2, 2))
    p[:, 0, 0] = position_var
    p[:, 1, 1] = velocity_std_mps**2
    return x, p


@dataclass
class FilterTrace:
    """What the RTS pass needs of a forward run over frames first..first+n-1."""

    first: int
    x_pred: list[np.ndarray]  # (3, 2) per frame (the first frame's is its initial state)
    p_pred: list[np.ndarray]
    x_filt: list[np.ndarray]
    p_filt: list[np.ndarray]
    dt_s: list[float]  # dt from the previous frame (0 for the first)

    @classmethod
    def start(cls, first: int, x: np.ndarray, p: np.ndarray) -> FilterTrace:
        return cls(first, [x], [p], [x], [p], [0.0])

    def add(self, x_pred: np.ndarray, p_pred: np.ndarray, x: np.ndarray, p: np.ndarray, dt_s: float) -> None:
        self.x_pred.append(x_pred)
        self.p_pred.append(p_pred)
        self.x_filt.append(x)
        self.p_filt.append(p)
        self.dt_s.append(dt_s)

    def __len__(self) -> int:
        return len(self.x_filt)

    def until(self, frame: int) -> FilterTrace:
        """The run cut after `frame` (a sequence frame index)."""
        k = frame - self.first + 1
        return FilterTrace(self.first, self.x_pred[:k], self.p_pred[:k], self.x_filt[:k], self.p_filt[:k],
                           self.dt_s[:k])


def rts_smooth(trace: FilterTrace, model: MotionModel) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel over one forward run: smoothed states (n, 3, 2) and covariances."""
    n = len(trace)
    xs = np.array(trace.x_filt, dtype=np.float64)
    ps = np.array(trace.p_filt, dtype=np.float64)
    for k in range(n - 2, -1, -1):
        f = model.transition(trace.dt_s[k + 1])
        p_pred = trace.p_pred[k + 1]
        gain = ps[k] @ f.T @ np.linalg.inv(p_pred)  # (3, 2, 2)
        xs[k] = xs[k] + np.einsum("aij,aj->ai", gain, xs[k + 1] - trace.x_pred[k + 1])
        ps[k] = ps[k] + gain @ (ps[k + 1] - p_pred) @ np.swapaxes(gain, 1, 2)
    return xs, ps
