"""Trajectory metrics and their intervals (pipeline/evaluation/metrics.py)."""

from __future__ import annotations

import numpy as np

from pipeline.config import GtMode
from pipeline.evaluation.metrics import Resampler, errors
from pipeline.recording.align import truth_at_stamps
from pipeline.tracking.postprocess import track_velocity

MS = 1_000_000


def test_metric_with_other_truth_stamps_and_a_moving_drone():
    """Ground truth at 5 Hz on its own clock, frames at 10 Hz with an offset, 3 m/s along x:
    a perfect track scores 0 m and 0 m/s, and a 1 m offset scores exactly 1 m."""
    velocity = np.array([3.0, -1.0, 0.5])
    gt_ns = (np.arange(0, 10_000, 200) + 37) * MS
    gt = (gt_ns / 1e9)[:, None] * velocity
    frames_ns = np.arange(1000, 9000, 100) * MS
    truth = truth_at_stamps(frames_ns, gt_ns, gt, GtMode.interpolate, 250 * MS, 100 * MS)
    assert truth.valid.all()
    perfect = (frames_ns / 1e9)[:, None] * velocity
    np.testing.assert_allclose(errors(perfect, truth.xyz_m), 0, atol=1e-9)
    for causal in (True, False):
        np.testing.assert_allclose(errors(track_velocity(frames_ns, perfect, causal), truth.velocity_mps), 0,
                                   atol=1e-9)
    np.testing.assert_allclose(errors(perfect + [0, 1, 0], truth.xyz_m), 1.0)


def test_block_bootstrap_interval_covers_the_true_rmse_in_most_seeds():
    """AR(1) errors (correlated like a tracker's, 10 Hz) with a known stationary RMSE."""
    phi, sigma = 0.9, 1.0
    true_rmse = sigma / np.sqrt(1 - phi**2)
    covered = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        flights = []
        for _ in range(3):
            e = np.zeros(400)
            e[0] = rng.normal(0, true_rmse)
            for t in range(1, 400):
                e[t] = phi * e[t - 1] + rng.normal(0, sigma)
            flights.append(np.abs(e))
        lo, hi = Resampler([400] * 3, [20] * 3, 500, seed).rmse_interval(flights)
        covered += lo <= true_rmse <= hi
    assert covered >= 32  # nominal 95 %; at least 80 % of 40 seeds


def test_errors_skip_frames_without_truth():
    truth = np.array([[0.0, 0, 0], [np.nan, np.nan, np.nan], [1.0, 0, 0]])
    assert errors(np.zeros((3, 3)), truth).tolist() == [0.0, 1.0]
