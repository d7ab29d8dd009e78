"""Post-processing of per-frame positions (section 2.3) and the Kalman baseline (Table 2)."""

from __future__ import annotations

import numpy as np

from pipeline.config import KalmanParams


def fill_gaps(stamps_ns: np.ndarray, positions: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Positions where `known` is False, linearly interpolated in time from known neighbours
    (held constant beyond the ends). All-unknown input stays NaN."""
    out = positions.astype(np.float64).copy()
    if not known.any():
        out[:] = np.nan
        return out
    t = stamps_ns.astype(np.float64)
    for axis in range(3):
        out[~known, axis] = np.interp(t[~known], t[known], positions[known, axis])
    return out


def fix_outliers(positions: np.ndarray, jump_m: float) -> tuple[np.ndarray, int]:
    """A point that jumps more than `jump_m` from both neighbours is replaced by their mean."""
    out = positions.copy()
    if len(out) < 3:
        return out, 0
    d_prev = np.linalg.norm(positions[1:-1] - positions[:-2], axis=1)
    d_next = np.linalg.norm(positions[1:-1] - positions[2:], axis=1)
    bad = np.flatnonzero((d_prev > jump_m) & (d_next > jump_m)) + 1
    out[bad] = (positions[bad - 1] + positions[bad + 1]) / 2
    return out, len(bad)


def moving_average(positions: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average; near the ends the window shrinks symmetrically, so a straight
    track stays straight (no lag, no padding bias)."""
    if window <= 1 or len(positions) == 0:
        return positions.copy()
    n = len(positions)
    csum = np.concatenate([np.zeros((1, 3)), np.cumsum(positions, axis=0)])
    idx = np.arange(n)
    half = np.minimum(np.minimum(idx, n - 1 - idx), window // 2)
    lo, hi = idx - half, idx + half + 1
    return (csum[hi] - csum[lo]) / (hi - lo)[:, None]


def kalman_track(stamps_ns: np.ndarray, candidates: list[np.ndarray], params: KalmanParams
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity Kalman filter over per-frame candidate positions (N_f, 3), sorted by
    confidence (first = best). Nearest-neighbour association (Mahalanobis) inside the gate;
    the best candidate seeds the track, and re-seeds it after `max_coast_s` without updates.
    Returns (positions (F, 3), initialised (F,) bool). A wrong association propagates until
    the track coasts out: that is the baseline's known weakness."""
    n = len(stamps_ns)
    out = np.full((n, 3), np.nan)
    ready = np.zeros(n, bool)
    x, p = np.zeros(6), np.eye(6)
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    r = np.eye(3) * params.measurement_noise_m**2
    started = False
    last_ns = last_update_ns = 0

    def seed(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.concatenate([z, np.zeros(3)]),
                np.diag([params.measurement_noise_m**2] * 3 + [params.init_velocity_std_mps**2] * 3))

    for i in range(n):
        cands = candidates[i]
        if started:
            dt = (stamps_ns[i] - last_ns) / 1e9
            f = np.eye(6)
            f[:3, 3:] = np.eye(3) * dt
            q = np.kron(np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]]) * params.accel_noise_mps2**2,
                        np.eye(3))
            x, p = f @ x, f @ p @ f.T + q
            last_ns = stamps_ns[i]
            if len(cands):
                s = h @ p @ h.T + r
                s_inv = np.linalg.inv(s)
                innovation = cands - x[:3]
                d2 = np.einsum("ni,ij,nj->n", innovation, s_inv, innovation)
                j = int(np.argmin(d2))
                if d2[j] <= params.gate_chi2:
                    k = p @ h.T @ s_inv
                    x = x + k @ innovation[j]
                    p = (np.eye(6) - k @ h) @ p
                    last_update_ns = stamps_ns[i]
                elif (stamps_ns[i] - last_update_ns) / 1e9 > params.max_coast_s:
                    x, p = seed(cands[0])
                    last_update_ns = stamps_ns[i]
        elif len(cands):
            x, p = seed(cands[0])
            started, last_ns, last_update_ns = True, stamps_ns[i], stamps_ns[i]
        if started:
            out[i], ready[i] = x[:3], True
    return out, ready
