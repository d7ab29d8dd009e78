"""Evaluation of trajectories on a split: every variant's per-frame predictions, their
post-processed forms, the Kalman baseline, and the metrics per sequence and pooled."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from pipeline.config import ScoreParams
from pipeline.dataset import SampleBatch
from pipeline.metrics import summarize, trajectory_errors
from pipeline.records import Coverage, MethodMetrics
from pipeline.tracking import fill_gaps, fix_outliers, kalman_track, moving_average


class Post(StrEnum):
    """The paper's post-processing options (section 2.3)."""

    none = "none"
    smoothing = "smoothing"
    outlier_fix = "outlier_fix"
    both = "both"


BASELINE = "kalman_baseline"


def post_process(positions: np.ndarray, params: ScoreParams) -> dict[Post, np.ndarray]:
    fixed, _ = fix_outliers(positions, params.outlier_jump_m)
    return {Post.none: positions, Post.smoothing: moving_average(positions, params.smoothing_window),
            Post.outlier_fix: fixed, Post.both: moving_average(fixed, params.smoothing_window)}


def sequences_of(batch: SampleBatch) -> dict[str, np.ndarray]:
    """Sample indices of each sequence, in time order."""
    out = {}
    for name in sorted(set(batch.sequence.tolist())):
        idx = np.flatnonzero(batch.sequence == name)
        out[name] = idx[np.argsort(batch.stamp_ns[idx], kind="stable")]
    return out


def baseline_candidates(batch: SampleBatch, idx: np.ndarray) -> list[np.ndarray]:
    """LiDAR only: kept Mid-360 cluster centroids (most drone-like first), else the Avia points' mean."""
    out = []
    for i in idx:
        n = int(batch.cluster_count[i])
        candidates = batch.clusters[i, :n, :3].numpy().astype(np.float64)
        if n == 0 and bool(batch.lidar_mask[i].any()):
            candidates = batch.lidar[i][batch.lidar_mask[i]].numpy().mean(axis=0, keepdims=True).astype(np.float64)
        out.append(candidates)
    return out


@dataclass(frozen=True)
class Evaluation:
    tracks: dict[str, dict[Post, np.ndarray]]  # method -> post-processing -> (N, 3) in batch order
    metrics: dict[str, dict[Post, MethodMetrics]]
    coverage: Coverage
    sequences: dict[str, np.ndarray]


def evaluate(batch: SampleBatch, raw: dict[str, np.ndarray], params: ScoreParams) -> Evaluation:
    """`raw`: each variant's per-frame predictions (N, 3) over `batch`."""
    sequences = sequences_of(batch)
    truth = batch.target.numpy().astype(np.float64)
    valid = batch.gt_valid.numpy()
    has_points = (batch.lidar_mask.any(1) | batch.radar_mask.any(1)).numpy()
    tracks: dict[str, dict[Post, np.ndarray]] = {}
    for name, predicted in raw.items():
        per_post = {p: np.full_like(predicted, np.nan) for p in Post}
        for idx in sequences.values():
            filled = fill_gaps(batch.stamp_ns[idx], predicted[idx], has_points[idx])
            for post, pos in post_process(filled, params).items():
                per_post[post][idx] = pos
        tracks[name] = per_post
    baseline = np.full((len(batch), 3), np.nan)
    baseline_ready = np.zeros(len(batch), bool)
    for idx in sequences.values():
        pos, ready = kalman_track(batch.stamp_ns[idx], baseline_candidates(batch, idx), params.kalman)
        baseline[idx] = fill_gaps(batch.stamp_ns[idx], np.nan_to_num(pos), ready)
        baseline_ready[idx] = ready
    tracks[BASELINE] = {Post.none: baseline}  # the baseline has no post-processing variants

    def metrics_of(pos: np.ndarray) -> MethodMetrics:
        """Per sequence and pooled (velocities never across sequence boundaries)."""
        errors = {s: trajectory_errors(batch.stamp_ns[idx], pos[idx], batch.gt_stamp_ns[idx], truth[idx],
                                       valid[idx] & np.isfinite(pos[idx]).all(1)) for s, idx in sequences.items()}
        pooled = summarize(np.concatenate([e[0] for e in errors.values()]),
                           np.concatenate([e[1] for e in errors.values()]))
        return MethodMetrics(overall=pooled, per_sequence={s: summarize(*e) for s, e in errors.items()})

    metrics = {method: {post: metrics_of(pos) for post, pos in posts.items()} for method, posts in tracks.items()}
    coverage = Coverage(samples=len(batch), with_ground_truth=int(valid.sum()), with_points=int(has_points.sum()),
                        positions_from_track_fill=int((~has_points).sum()),
                        baseline_initialised=int(baseline_ready.sum()))
    return Evaluation(tracks, metrics, coverage, sequences)
