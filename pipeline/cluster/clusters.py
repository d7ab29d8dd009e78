"""Per-frame HDBSCAN clusters and their 9-D statistics [mean, std, max - min] of xyz."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pipeline.config import HdbscanParams

FEATURE_DIM = 9


class FrameClusters(NamedTuple):
    labels: np.ndarray  # (P,) int label per foreground point, -1 noise
    features: np.ndarray  # (C, 9) float32
    centroids: np.ndarray  # (C, 3) float32


def cluster_frame(points: np.ndarray, params: HdbscanParams) -> FrameClusters:
    """HDBSCAN on one frame's foreground points (hdbscan package, boruvka/kd-tree)."""
    import hdbscan

    n = len(points)
    if n < max(params.min_cluster_size, params.min_samples + 1, 2):
        empty = np.zeros((0, FEATURE_DIM), np.float32)
        return FrameClusters(np.full(n, -1, np.int64), empty, empty[:, :3].copy())
    model = hdbscan.HDBSCAN(min_cluster_size=params.min_cluster_size, min_samples=params.min_samples,
                            cluster_selection_epsilon=params.cluster_selection_epsilon_m,
                            allow_single_cluster=params.allow_single_cluster, core_dist_n_jobs=1)
    labels = model.fit_predict(points.astype(np.float64)).astype(np.int64)
    features = cluster_features(points, labels)
    return FrameClusters(labels, features, features[:, :3].copy())


def cluster_features(points: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(C, 9) [mean, std, max - min] per cluster label 0..C-1, vectorised (no Python loop)."""
    n_clusters = int(labels.max()) + 1 if len(labels) else 0
    if n_clusters <= 0:
        return np.zeros((0, FEATURE_DIM), np.float32)
    keep = labels >= 0
    lab, pts = labels[keep], points[keep].astype(np.float64)
    count = np.bincount(lab, minlength=n_clusters).astype(np.float64)[:, None]
    total = np.zeros((n_clusters, 3))
    np.add.at(total, lab, pts)
    mean = total / count
    sq = np.zeros((n_clusters, 3))
    np.add.at(sq, lab, (pts - mean[lab]) ** 2)
    std = np.sqrt(sq / count)
    lo = np.full((n_clusters, 3), np.inf)
    hi = np.full((n_clusters, 3), -np.inf)
    np.minimum.at(lo, lab, pts)
    np.maximum.at(hi, lab, pts)
    return np.concatenate([mean, std, hi - lo], axis=1).astype(np.float32)
