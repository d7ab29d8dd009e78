"""Trajectory metrics and their intervals (pipeline/evaluation/metrics.py)."""

from __future__ import annotations

import numpy as np

from pipeline.config import GtMode
from pipeline.evaluation.metrics import Resampler, errors, figures, time_to_lock_s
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


def _ar1(rng: np.random.Generator, n: int, scale: float, phi: float = 0.9) -> np.ndarray:
    e = np.zeros(n)
    e[0] = rng.normal(0, scale / np.sqrt(1 - phi**2))
    for t in range(1, n):
        e[t] = phi * e[t - 1] + rng.normal(0, scale)
    return e


def test_the_two_level_bootstrap_covers_an_rmse_that_varies_between_flights():
    """Nine flights, each with its own error level (one lost track decides a flight): the
    population RMSE is known. Resampling the flights, then blocks within them, covers it in most
    seeds; blocks within the nine flights alone do not (they take the nine levels as fixed)."""
    phi = 0.9
    levels = np.exp(np.linspace(-1.0, 1.5, 2001))  # the population of flight levels (log-uniform)
    true_rmse = float(np.sqrt(np.mean(levels**2)))  # the AR(1) unit scale has stationary variance 1
    two, one = 0, 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        flights = [np.abs(_ar1(rng, 200, np.sqrt(1 - phi**2)) * rng.choice(levels)) for _ in range(9)]
        lo, hi = Resampler([200] * 9, [20] * 9, 500, seed).rmse_interval(flights)
        two += lo <= true_rmse <= hi
        blocks_only = [Resampler([200], [20], 500, seed + k) for k in range(9)]
        pooled = np.concatenate([r.slots[0][1] + 200 * k for k, r in enumerate(blocks_only)], axis=1)
        sq = np.concatenate(flights) ** 2
        lo1, hi1 = np.sqrt(np.percentile(sq[pooled].mean(axis=1), [2.5, 97.5]))
        one += lo1 <= true_rmse <= hi1
    assert two >= 30  # nominal 95 %; at least 75 % of 40 seeds
    assert one < two  # the one-level interval is too narrow for a population of flights


def test_time_to_lock_of_a_made_up_error_series():
    stamps = np.arange(0, 100) * 100_000_000  # 10 s at 10 Hz
    err = np.full(100, 3.0)
    err[20:80] = 0.5  # below from 2.0 s to 7.9 s ...
    err[35] = 1.5  # ... but for a blip at 3.5 s: 2.0-3.4 s is too short a stretch
    assert time_to_lock_s(stamps, err, lock_m=1.0, hold_s=2.0) == 3.6
    err[50:] = 5.0  # lost at 5.0 s: 3.6-4.9 s is too short as well
    assert time_to_lock_s(stamps, err, lock_m=1.0, hold_s=2.0) is None
    err[:] = 0.2
    err[50] = np.nan  # a frame without truth is not below
    assert time_to_lock_s(stamps, err, lock_m=1.0, hold_s=2.0) == 0.0
    err[10] = 2.0
    assert time_to_lock_s(stamps, err, lock_m=1.0, hold_s=2.0) == 1.1


def test_gospa_cuts_each_error_at_the_cut_off_and_counts_the_seconds_beyond_it():
    """Two flights, 10 Hz and 20 Hz: GOSPA (order 2, alpha 2, c = 2 m) is the RMSE of the errors
    cut at c, with the RMSE's own interval over the cut errors; the seconds beyond c are each
    frame's period, pooled as a share of the scored time."""
    flights = [np.array([0.5, 3.0]), np.array([1.0, 5.0, 6.0, 0.2])]
    resampler = Resampler([2, 4], [1, 2], 200, 0)
    f = figures(flights, flights, resampler, resampler, track_loss_m=2.0, frame_s=[0.1, 0.05], gospa_cutoff_m=2.0)
    cut = np.array([0.5, 2.0, 1.0, 2.0, 2.0, 0.2])
    assert f.gospa_m == round(float(np.sqrt(np.mean(cut**2))), 4) == 1.4883  # sqrt(13.29 / 6)
    assert (f.gospa_ci95_lo_m, f.gospa_ci95_hi_m) == tuple(round(v, 4) for v in resampler.rmse_interval(
        [np.minimum(e, 2.0) for e in flights]))
    assert f.gospa_ci95_lo_m <= f.gospa_m <= f.gospa_ci95_hi_m and f.gospa_m < f.position_rmse_m
    assert (f.wrong_object_s, f.scored_s, f.wrong_object_share) == (0.2, 0.4, 0.5)  # 0.1 s + 2 x 0.05 s of 0.4 s
    near = [np.array([0.5, 1.5]), np.array([0.1, 1.9])]  # every error below c: GOSPA is the RMSE
    paired = Resampler([2, 2], [1, 1], 200, 0)
    g = figures(near, near, paired, paired, track_loss_m=2.0, frame_s=[0.1, 0.1], gospa_cutoff_m=2.0)
    assert (g.gospa_m, g.gospa_ci95_lo_m, g.gospa_ci95_hi_m) == (g.position_rmse_m, g.position_rmse_ci95_lo_m,
                                                                g.position_rmse_ci95_hi_m)
    assert g.wrong_object_s == g.wrong_object_share == 0.0
