"""Trajectory metrics with their uncertainty (docs/EVALUATION.md has the definitions).

- Position error: 3-D distance to the ground truth interpolated to the frame stamp, over the
  frames that have truth.
- Velocity error: 3-D distance to the truth velocity (from the interpolated ground truth),
  over the frames that have one. A method's velocity is its own estimate where it has one
  (a filter or smoother state, a temporal model); otherwise differences of its track:
  central for offline methods, backward for causal ones (`pipeline.tracking.postprocess.track_velocity`).
- Each pooled RMSE carries a 95 % two-level bootstrap interval: the flights drawn with
  replacement (they are the independent units: one lost track decides a flight), then each drawn
  flight's frames in circular blocks of about `block_s`; a single flight's interval resamples its
  blocks only. A fixed seed.
- GOSPA beside the RMSE (order 2, cut-off `score.gospa_cutoff_m`, alpha 2; `GOSPA_*`), with the
  same interval, and the seconds on a wrong object (an error beyond the cut-off).
- Whole flights (synthetic recordings, against the world's exact truth at every frame): the RMSE
  over all frames, over each flight's first seconds, and the time to lock.
"""

from __future__ import annotations

import numpy as np

from pipeline.records import GospaSettings, TrajectoryFigures

# GOSPA (Rahmathullah, Garcia-Fernandez and Svensson, 2017) of order p = 2 and alpha = 2. Every
# method gives one position per frame and there is one truth, so a frame's GOSPA is min(error, c):
# assigned, the error cut at c; unassigned, one missed and one false target at c^p / alpha each,
# c^p together. Pooled: (mean of min(error, c)^p)^(1/p) over the scored frames, an RMSE of the cut
# errors. Stone Soup's GOSPAMetric gives the same for a single target (a 1 x 1 assignment), so it is
# not worth a dependency here; it would be for the multi-target tracks of issue 34.
GOSPA_ORDER = 2  # p: a root mean square, like the RMSE beside it
GOSPA_ALPHA = 2  # the only alpha for which GOSPA counts missed and false targets (no partial ones)


def gospa_settings(cutoff_m: float) -> GospaSettings:
    return GospaSettings(cutoff_m=cutoff_m, order=GOSPA_ORDER, alpha=GOSPA_ALPHA)


def frame_period_s(stamps_ns: np.ndarray) -> float:
    """A flight's frame period: the median difference of its stamps (0.1 s, 10 Hz, for one frame)."""
    return float(np.median(np.diff(stamps_ns)) / 1e9) if len(stamps_ns) > 1 else 0.1


def errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """3-D error per row where the truth is finite (rows in time order)."""
    known = np.isfinite(truth).all(axis=1)
    return np.linalg.norm(estimate[known] - truth[known], axis=1)


def block_indices(length: int, block: int, replicates: int, rng: np.random.Generator) -> np.ndarray:
    """(replicates, length) indices of block bootstrap resamples of one series.

    Circular blocks (Politis and Romano's circular block bootstrap): a block may wrap from
    the end to the start, so every frame is equally likely to be drawn. Plain moving blocks
    draw the first and last frames less often, which biases the interval low when a track's
    large errors sit at the start (before it has locked on)."""
    if length == 0:
        return np.zeros((replicates, 0), np.int64)
    block = max(1, min(block, length))
    blocks = -(-length // block)
    starts = rng.integers(0, length, size=(replicates, blocks))
    return ((starts[:, :, None] + np.arange(block)) % length).reshape(replicates, -1)[:, :length]


class Resampler:
    """Bootstrap resamples of several flights' series, drawn once and shared by every method
    scored on the same frames (their intervals are then paired). Two levels: each replicate draws
    the flights with replacement, then every drawn flight's frames in circular blocks. A single
    flight is resampled in blocks only."""

    def __init__(self, lengths: list[int], blocks: list[int], replicates: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        flights = len(lengths)
        self.lengths = np.asarray(lengths, np.int64)
        self.replicates = replicates
        draws = (rng.integers(0, flights, size=(replicates, flights)) if flights > 1
                 else np.zeros((replicates, flights), np.int64))
        # per flight: the replicates it was drawn in (once per draw) and each draw's block indices
        self.slots = []
        for f in range(flights):
            rows = np.nonzero(draws == f)[0]
            self.slots.append((rows, block_indices(lengths[f], blocks[f], len(rows), rng)))
        self.frames = self.lengths[draws].sum(axis=1) if flights else np.zeros(replicates, np.int64)

    def rmse_interval(self, series: list[np.ndarray]) -> tuple[float, float]:
        """2.5 and 97.5 percentiles of the pooled RMSE over the resamples."""
        lo, hi = self.mean_interval([np.asarray(s, np.float64) ** 2 for s in series])
        return float(np.sqrt(lo)), float(np.sqrt(hi))

    def mean_interval(self, series: list[np.ndarray]) -> tuple[float, float]:
        """2.5 and 97.5 percentiles of the pooled mean over the resamples (the square root is
        monotonic, so the RMSE interval is the root of the mean-square one)."""
        if sum(len(s) for s in series) == 0:
            return float("nan"), float("nan")
        totals = np.zeros(self.replicates)
        for values, (rows, idx) in zip(series, self.slots, strict=True):
            if len(values) and len(rows):
                np.add.at(totals, rows, np.asarray(values, np.float64)[idx].sum(axis=1))
        drawn = self.frames > 0  # a replicate that drew only flights without frames says nothing
        lo, hi = np.percentile(totals[drawn] / self.frames[drawn], [2.5, 97.5])
        return float(lo), float(hi)


def time_to_lock_s(stamps_ns: np.ndarray, error_m: np.ndarray, lock_m: float, hold_s: float) -> float | None:
    """Seconds from a flight's first frame to the first frame after which the error stays below
    `lock_m` for at least `hold_s` (None: it never does; NaN errors count as not locked)."""
    t = (np.asarray(stamps_ns, np.int64) - int(stamps_ns[0])) / 1e9 if len(stamps_ns) else np.zeros(0)
    below = np.asarray(error_m, np.float64) < lock_m
    n = len(t)
    # for each frame, the time of the next frame that is not below (the flight's end if none)
    next_break = np.empty(n)
    end = t[-1] if n else 0.0
    upcoming = np.inf
    for i in range(n - 1, -1, -1):
        if not below[i]:
            upcoming = t[i]
        next_break[i] = upcoming
    locked = below & (np.where(np.isfinite(next_break), next_break, end + 1e-9) - t >= hold_s - 1e-9)
    hits = np.flatnonzero(locked)
    return round(float(t[hits[0]]), 3) if len(hits) else None


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion (sound for few trials, e.g. flights)."""
    if trials == 0:
        return float("nan"), float("nan")
    p = successes / trials
    centre = (p + z**2 / (2 * trials)) / (1 + z**2 / trials)
    half = z * np.sqrt(p * (1 - p) / trials + z**2 / (4 * trials**2)) / (1 + z**2 / trials)
    return float(centre - half), float(centre + half)


def _round(value: float | np.floating, digits: int = 4) -> float:
    return round(float(value), digits) if np.isfinite(value) else float("nan")


def figures(position_err: list[np.ndarray], velocity_err: list[np.ndarray], position_resampler: Resampler,
            velocity_resampler: Resampler, track_loss_m: float, frame_s: list[float], gospa_cutoff_m: float
            ) -> TrajectoryFigures:
    """The contract's figures over one or more flights (lists hold one series per flight; `frame_s`
    each flight's frame period, the time one scored frame stands for)."""
    pos = np.concatenate(position_err) if position_err else np.zeros(0)
    vel = np.concatenate(velocity_err) if velocity_err else np.zeros(0)
    nan = float("nan")
    p_lo, p_hi = position_resampler.rmse_interval(position_err)
    v_lo, v_hi = velocity_resampler.rmse_interval(velocity_err)
    cut = [np.minimum(e, gospa_cutoff_m) for e in position_err]  # each frame's GOSPA (see GOSPA_ORDER)
    g_lo, g_hi = position_resampler.rmse_interval(cut)
    gospa = np.concatenate(cut) if cut else np.zeros(0)
    wrong_s = sum(float(np.sum(e > gospa_cutoff_m)) * dt for e, dt in zip(position_err, frame_s, strict=True))
    scored_s = sum(len(e) * dt for e, dt in zip(position_err, frame_s, strict=True))
    return TrajectoryFigures(
        position_rmse_m=_round(np.sqrt(np.mean(pos**2))) if len(pos) else nan,
        position_rmse_ci95_lo_m=_round(p_lo), position_rmse_ci95_hi_m=_round(p_hi),
        velocity_rmse_mps=_round(np.sqrt(np.mean(vel**2))) if len(vel) else nan,
        velocity_rmse_ci95_lo_mps=_round(v_lo), velocity_rmse_ci95_hi_mps=_round(v_hi),
        position_median_m=_round(np.median(pos)) if len(pos) else nan,
        position_p90_m=_round(np.percentile(pos, 90)) if len(pos) else nan,
        position_p95_m=_round(np.percentile(pos, 95)) if len(pos) else nan,
        track_loss_share=_round(np.mean(pos > track_loss_m)) if len(pos) else nan,
        pose_mse_m2=_round(np.mean(pos**2)) if len(pos) else nan,
        gospa_m=_round(np.sqrt(np.mean(gospa**2))) if len(gospa) else nan,
        gospa_ci95_lo_m=_round(g_lo), gospa_ci95_hi_m=_round(g_hi),
        wrong_object_s=_round(wrong_s, 3), scored_s=_round(scored_s, 3),
        wrong_object_share=_round(wrong_s / scored_s) if scored_s else nan,
        frames=len(pos), velocity_frames=len(vel))
