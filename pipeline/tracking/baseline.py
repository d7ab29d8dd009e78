"""The paper's classical baseline, made fair: a LiDAR-only constant-velocity Kalman tracker
with track management, in a causal (filter) and an offline (RTS-smoothed) form.

Detections per frame (`pipeline.tracking.detections.Detections`): the kept Mid-360 clusters
(LSTM drone probability >= the keep threshold; the most drone-like seeds a track) and, as a
gated fallback, the median of the Avia points (the upward Avia sees the drone overhead, but
also birds). Track management:
- association: the nearest detection by Mahalanobis distance inside `gate_chi2`;
- confirmation: M of the last N frames associated (`confirm_hits` of `confirm_frames`);
  a tentative track that misses it is dropped;
- re-seeding on track quality: a track is dropped and re-seeded when it has coasted
  `max_coast_s` without an update, when its mean normalised innovation over the last
  `nis_window` updates exceeds `nis_max` (it follows something that does not move like
  its model), or when it has lived on Avia points alone for `avia_only_max_s` while a kept
  cluster stands outside its gate (a bird overhead must not hold the track against the
  LSTM's evidence);
- the Avia fallback seeds a track only when no kept cluster is in the frame.
Output: a confirmed track's state (position and velocity); without one the last estimate is
held (velocity 0), and before the first the prior (the training flights' mean position).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pipeline.config import KalmanParams
from pipeline.tracking import kalman
from pipeline.tracking.detections import Detections
from pipeline.tracking.motion import MotionModel
from pipeline.tracking.postprocess import fill_gaps, track_velocity


@dataclass(frozen=True)
class TrackEstimate:
    position_m: np.ndarray  # (n, 3)
    velocity_mps: np.ndarray  # (n, 3)
    confirmed: np.ndarray  # (n,) bool: a confirmed track gave this frame's estimate
    seeds: int  # tracks started (first seed and re-seeds)


@dataclass
class _Track:
    x: np.ndarray
    p: np.ndarray
    trace: kalman.FilterTrace
    last_update_ns: int
    last_cluster_ns: int
    last_update_frame: int  # offline, the track ends here: its coasting tail is not evidence
    hits: deque[bool] = field(default_factory=deque)
    nis: deque[float] = field(default_factory=deque)
    confirmed: bool = False


def _seed_choice(c: Detections) -> int | None:
    """Most drone-like kept cluster, else the Avia fallback, else none."""
    if not len(c.positions_m):
        return None
    clusters = np.flatnonzero(c.from_cluster)
    if len(clusters):
        return int(clusters[np.argmax(c.drone_probability[clusters])])
    return 0


def track(stamps_ns: np.ndarray, detections: list[Detections], prior_m: np.ndarray, params: KalmanParams
          ) -> tuple[TrackEstimate, TrackEstimate]:
    """(causal, offline) estimates for every frame of one sequence, from the frames' kept
    clusters and Avia fallback (their `position_var` the same on every axis)."""
    model = MotionModel(order=2, noise=params.accel_noise_mps2)
    n = len(stamps_ns)
    pos, vel = np.zeros((n, 3)), np.zeros((n, 3))
    confirmed_at = np.zeros(n, bool)
    finished: list[kalman.FilterTrace] = []  # confirmed tracks, for the offline pass
    current: _Track | None = None
    held = np.asarray(prior_m, np.float64)
    seeds = 0
    for i in range(n):
        c, t_ns = detections[i], int(stamps_ns[i])
        drop = False
        if current is not None:
            dt = (t_ns - int(stamps_ns[i - 1])) / 1e9
            x_pred, p_pred = kalman.predict(current.x, current.p, dt, model)
            x, p = x_pred, p_pred
            best, best_d2 = None, np.inf
            for j in range(len(c.positions_m)):
                _, _, d2 = kalman.innovation(x_pred, p_pred, c.positions_m[j], c.position_var[j])
                if d2 <= params.gate_chi2 and d2 < best_d2:
                    best, best_d2 = j, d2
            if best is not None:
                x, p = kalman.update(x_pred, p_pred, c.positions_m[best], c.position_var[best])
                current.last_update_ns, current.last_update_frame = t_ns, i
                if c.from_cluster[best]:
                    current.last_cluster_ns = t_ns
                current.nis.append(best_d2 / 3)
            current.x, current.p = x, p
            current.trace.add(x_pred, p_pred, x, p, dt)
            current.hits.append(best is not None)
            while len(current.hits) > params.confirm_frames:
                current.hits.popleft()
            while len(current.nis) > params.nis_window:
                current.nis.popleft()
            if not current.confirmed and sum(current.hits) >= params.confirm_hits:
                current.confirmed = True
            outside_cluster = bool(c.from_cluster.any()) and (best is None or not c.from_cluster[best])
            drop = (
                (not current.confirmed and len(current.hits) >= params.confirm_frames)
                or (t_ns - current.last_update_ns) / 1e9 > params.max_coast_s
                or (len(current.nis) >= params.nis_window and float(np.mean(current.nis)) > params.nis_max)
                or (outside_cluster and (t_ns - current.last_cluster_ns) / 1e9 > params.avia_only_max_s)
            )
        if current is not None and current.confirmed:
            pos[i], vel[i], confirmed_at[i] = current.x[:, 0], current.x[:, 1], True
            held = current.x[:, 0].copy()
        else:
            pos[i] = held
        if drop and current is not None:
            if current.confirmed:
                finished.append(current.trace.until(current.last_update_frame))
            current = None
        if current is None:
            pick = _seed_choice(c)
            if pick is not None and (c.from_cluster[pick] or not drop):
                x, p = kalman.initial_state(c.positions_m[pick], c.position_var[pick], params.init_velocity_std_mps)
                # an Avia-seeded track gets avia_only_max_s from its seeding to meet a kept cluster
                current = _Track(x, p, kalman.FilterTrace.start(i, x, p), t_ns, t_ns, i, deque([True]))
                seeds += 1
    if current is not None and current.confirmed:
        finished.append(current.trace.until(current.last_update_frame))
    causal = TrackEstimate(pos, vel, confirmed_at, seeds)
    return causal, _offline(stamps_ns, finished, model, causal, seeds)


def _offline(stamps_ns: np.ndarray, traces: list[kalman.FilterTrace], model: MotionModel, causal: TrackEstimate,
             seeds: int) -> TrackEstimate:
    """RTS over every confirmed track, from its seed to its last update; frames no track covers
    (between tracks, and their coasting tails) are interpolated between the smoothed tracks
    (velocities there by central differences)."""
    n = len(stamps_ns)
    pos, vel = np.zeros((n, 3)), np.full((n, 3), np.nan)
    covered = np.zeros(n, bool)
    for trace in traces:
        xs, _ = kalman.rts_smooth(trace, model)
        rows = slice(trace.first, trace.first + len(trace))
        pos[rows], vel[rows] = xs[:, :, 0], xs[:, :, 1]
        covered[rows] = True
    if not covered.any():
        return TrackEstimate(causal.position_m.copy(), causal.velocity_mps.copy(), covered, seeds)
    pos = fill_gaps(stamps_ns, pos, covered)
    gap_vel = track_velocity(stamps_ns, pos, causal=False)
    vel = np.where(covered[:, None], vel, gap_vel)
    return TrackEstimate(pos, vel, covered, seeds)
