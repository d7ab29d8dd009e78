"""Per-frame tracks made whole and post-processed: gap filling (causal: hold the last
estimate; offline: interpolate), the paper's outlier fix and moving average (section 2.3),
both of which look at the next frames too (offline), and a track's velocity by differences."""

from __future__ import annotations

import numpy as np


def hold_gaps(positions: np.ndarray, known: np.ndarray, prior_m: np.ndarray) -> np.ndarray:
    """Causal: where `known` is False, the last known position; before the first, the prior."""
    out = np.asarray(positions, np.float64).copy()
    idx = np.where(known, np.arange(len(out)), -1)
    last = np.maximum.accumulate(idx) if len(idx) else idx
    out[~known] = np.where((last[~known] >= 0)[:, None], out[np.maximum(last[~known], 0)], prior_m)
    return out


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


def track_velocity(stamps_ns: np.ndarray, positions: np.ndarray, causal: bool) -> np.ndarray:
    """(n, 3) velocities of one sequence's track by differences: backward (uses only the past)
    or central (one-sided at the ends). A single frame has velocity 0."""
    n = len(stamps_ns)
    out = np.zeros((n, 3))
    if n < 2:
        return out
    t = np.asarray(stamps_ns, np.int64)
    if causal:
        out[1:] = np.diff(positions, axis=0) / (np.diff(t) / 1e9)[:, None]
        out[0] = out[1]
        return out
    out[1:-1] = (positions[2:] - positions[:-2]) / ((t[2:] - t[:-2]) / 1e9)[:, None]
    out[0] = (positions[1] - positions[0]) / ((t[1] - t[0]) / 1e9)
    out[-1] = (positions[-1] - positions[-2]) / ((t[-1] - t[-2]) / 1e9)
    return out
