"""The paper's LiDAR-360 pre-processing over whole sequences, and the model inputs it feeds.

Phase 1, per sequence: static-background removal, HDBSCAN per Mid-360 frame, tracklets through
K-frame blocks, ground-truth labels (`cluster_sequence`). Between the phases only the
tracklets' 9-D feature sequences are needed (`SequenceTracklets`). The LSTM filter is trained on
the training split's labelled tracklets and scored on every split
(`train_and_score_cluster_filter`). Phase 2, per frame: the LiDAR input is the Avia points plus the
Mid-360 points of the kept clusters, and everything is zero-padded (`model_inputs`).
"""

from __future__ import annotations

import fnmatch
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from pipeline.cluster.background import causal_static_voxels, foreground_mask, static_voxels
from pipeline.cluster.clusters import FrameClusters, cluster_frame
from pipeline.cluster.lstm_filter import (
    ClusterLSTM,
    PrefixProbabilities,
    classification_metrics,
    drone_probability,
    train_filter,
)
from pipeline.cluster.tracklets import Tracklet, build_tracklets, tracklet_features, tracklet_label
from pipeline.config import ClusterFilterParams, ClusterParams
from pipeline.dataset import ModelInputs
from pipeline.errors import ConfigError, InputError
from pipeline.padding import pad, pad_two
from pipeline.records import FilterMetrics, Overflow, SequenceClusterStats
from pipeline.schema import MAX_CLUSTERS


def split_of(sequence: str, drone: str | None, splits: dict[str, list[str]]) -> str:
    """The first split whose patterns name the drone type or glob-match the sequence name."""
    for split, patterns in splits.items():
        for pattern in patterns:
            if drone == pattern or fnmatch.fnmatch(sequence, pattern):
                return split
    return "other"


def static_background(frames: list[np.ndarray], params: ClusterParams) -> list[np.ndarray]:
    """Per frame, the sorted keys of the static voxels it is cleaned with: the whole sequence's
    map, or with `params.causal` the map of the windows before the frame's own (none when
    background removal is off)."""
    if not params.background.enabled:
        return [np.empty(0, np.int64)] * len(frames)
    if params.causal:
        return causal_static_voxels(frames, params.background)
    return [static_voxels(frames, params.background)] * len(frames)


def foreground_clusters(frames: list[np.ndarray], static: list[np.ndarray], params: ClusterParams
                        ) -> Iterator[tuple[np.ndarray, FrameClusters]]:
    """Per Mid-360 frame: its foreground points and their HDBSCAN clusters."""
    for frame, frame_static in zip(frames, static, strict=True):
        fg = frame[foreground_mask(frame, frame_static, params.background)]
        yield fg, cluster_frame(fg, params.hdbscan)


@dataclass(frozen=True)
class SequenceTracklets:
    """What phase 2 needs of a sequence's clustering: small, whatever the point counts."""

    name: str
    drone: str | None
    features: list[np.ndarray]  # per frame (C, 9)
    centroids: list[np.ndarray]  # per frame (C, 3)
    tracklets: list[Tracklet]
    tracklet_labels: np.ndarray  # 1 drone, 0 not, -1 no ground truth
    stats: SequenceClusterStats
    drone_cluster: np.ndarray  # per frame, the cluster nearest the truth within tracklets.label_distance_m; -1 none

    def tracklet_features(self) -> list[np.ndarray]:
        return [tracklet_features(t, self.features) for t in self.tracklets]


def label_tracklets(name: str, drone: str | None, stamps_ns: np.ndarray, clusters: list[FrameClusters],
                    gt_xyz: np.ndarray, gt_valid: np.ndarray, points_raw: int, points_foreground: int,
                    static_voxel_count: int, params: ClusterParams) -> SequenceTracklets:
    """Tracklets through the blocks, their ground-truth labels and the sequence's statistics."""
    centroids = [c.centroids for c in clusters]
    features = [c.features for c in clusters]
    drone_cluster = np.full(len(centroids), -1, np.int64)
    for f, cents in enumerate(centroids):
        if gt_valid[f] and len(cents):
            distance_m = np.linalg.norm(cents - gt_xyz[f], axis=1)
            if distance_m.min() <= params.tracklets.label_distance_m:
                drone_cluster[f] = int(np.argmin(distance_m))
    recovered = int((drone_cluster >= 0).sum())
    tracklets = build_tracklets(centroids, stamps_ns, params.tracklets)
    labels = np.array([tracklet_label(t, centroids, gt_xyz, gt_valid, params.tracklets) for t in tracklets],
                      np.int64)
    n_clusters = sum(len(c) for c in centroids)
    stats = SequenceClusterStats(
        frames=len(clusters), points_raw=int(points_raw), points_foreground=int(points_foreground),
        static_voxels=int(static_voxel_count), clusters=int(n_clusters),
        clusters_per_frame=round(n_clusters / max(len(clusters), 1), 3), frames_with_gt=int(np.sum(gt_valid)),
        frames_drone_cluster_found=recovered, tracks=len(tracklets), tracks_drone=int((labels == 1).sum()),
        tracks_unlabelled=int((labels == -1).sum()))
    return SequenceTracklets(name, drone, features, centroids, tracklets, labels, stats, drone_cluster)


def frames_drone_cluster_kept(seq: SequenceTracklets, keep_probability: list[np.ndarray], threshold: float) -> int:
    """Frames whose drone cluster (`SequenceTracklets.drone_cluster`) the filter keeps: beside
    `frames_drone_cluster_found`, what the filter lost of what the clustering found."""
    return sum(int(keep_probability[f][c] >= threshold) for f, c in enumerate(seq.drone_cluster.tolist()) if c >= 0)


@dataclass(frozen=True)
class ClusterFilterResult:
    model: ClusterLSTM
    keep_probability: dict[str, list[np.ndarray]]  # sequence -> per frame, per cluster
    metrics: dict[str, FilterMetrics]  # per split, on the labelled tracklets


def train_and_score_cluster_filter(sequences: list[SequenceTracklets], splits: dict[str, str], params: ClusterParams
                           ) -> ClusterFilterResult:
    """The LSTM trained on the training split's labelled tracklets only, then applied everywhere."""
    if "train" not in splits.values() and "train" not in params.splits:
        raise ConfigError("params cluster.splits needs a 'train' split to train the LSTM filter (or pass a trained "
                          "one with `mmaud-pipe cluster --filter DIR`)")
    features = {s.name: s.tracklet_features() for s in sequences}
    trained_on = filter_training_sequences(splits, params.filter)
    train_x, train_y = [], []
    for s in sequences:
        if s.name in trained_on:
            for feats, label in zip(features[s.name], s.tracklet_labels, strict=True):
                if label >= 0:
                    train_x.append(feats)
                    train_y.append(label)
    if not train_x or len(set(train_y)) < 2:
        raise InputError("the training split has no labelled drone and non-drone tracklets; check the split "
                         f"params ({params.splits}) and that the training sequences have ground truth")
    return apply_cluster_filter(train_filter(train_x, np.array(train_y), params.filter), sequences, splits, params)


def filter_training_sequences(splits: dict[str, str], params: ClusterFilterParams) -> frozenset[str]:
    """The sequences the LSTM trains on: the training split's, and those `params.also_train_on`
    names outside it (a test flight never: ConfigError)."""
    extra = {name for name in splits if any(fnmatch.fnmatch(name, p) for p in params.also_train_on)}
    named_test = sorted(name for name in extra if splits[name] == "test")
    if named_test:
        raise ConfigError(f"params cluster.filter.also_train_on names the test flight {named_test[0]}; "
                          "the filter never trains on a test flight: narrow the pattern")
    return frozenset(name for name, split in splits.items() if split == "train") | frozenset(extra)


def apply_cluster_filter(model: ClusterLSTM, sequences: list[SequenceTracklets], splits: dict[str, str],
                         params: ClusterParams) -> ClusterFilterResult:
    """A trained LSTM over every tracklet: per-cluster keep probabilities, and its precision and
    recall per split on the tracklets that have ground-truth labels. Offline (the paper) a cluster
    gets its whole tracklet's probability; with `params.causal` the probability of the tracklet's
    frames up to the cluster's own (each frame decided when it arrives, scored as such)."""
    keep: dict[str, list[np.ndarray]] = {}
    buckets: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
    trained_on = filter_training_sequences(splits, params.filter)
    for s in sequences:
        per_frame = [np.zeros(len(c), np.float32) for c in s.centroids]
        split = splits[s.name]  # the flights of another split it trained on are scored apart: not held out
        bucket = f"{split}_trained_on" if split != "train" and s.name in trained_on else split
        labels, predicted = buckets.setdefault(bucket, ([], []))
        for t, label, prob in zip(s.tracklets, s.tracklet_labels, _tracklet_probabilities(model, s, params.causal),
                                  strict=True):
            for f, c, p in zip(t.frames, t.clusters, prob, strict=True):
                per_frame[f][c] = p
            if label >= 0:  # offline one decision per tracklet; causal one per frame, as it arrives
                decisions = prob if params.causal else prob[:1]
                labels.append(np.full(len(decisions), label))
                predicted.append(decisions >= params.filter.keep_threshold)
        keep[s.name] = per_frame
    metrics = {split: classification_metrics(np.concatenate(labels) if labels else np.zeros(0),
                                             np.concatenate(predicted) if predicted else np.zeros(0, bool))
               for split, (labels, predicted) in sorted(buckets.items())}
    return ClusterFilterResult(model, keep, metrics)


def _tracklet_probabilities(model: ClusterLSTM, seq: SequenceTracklets, causal: bool) -> list[np.ndarray]:
    """Per tracklet, the drone probability at each of its frames: the whole tracklet's at every frame,
    or (causal) the probability of its prefix ending there. Causal prefixes are scored one frame
    at a time, as a live system would: each tracklet seen in the frame steps its LSTM state once
    (`PrefixProbabilities`), in a batch of only that frame's tracklets, so no later frame can
    change one of them, not even in the last bit (batch sizes do)."""
    features = seq.tracklet_features()
    if not causal:
        return [np.full(len(f), p, np.float32) for f, p in zip(features, drone_probability(model, features),
                                                                 strict=True)]
    out = [np.zeros(len(f), np.float32) for f in features]
    ending: dict[int, list[tuple[int, int]]] = {}  # frame -> (tracklet, position in it)
    for t, tracklet in enumerate(seq.tracklets):
        for k, f in enumerate(tracklet.frames):
            ending.setdefault(f, []).append((t, k))
    prefixes = PrefixProbabilities(model)
    for f in sorted(ending):
        seen = ending[f]
        prob = prefixes.step([t for t, _ in seen], np.stack([features[t][k] for t, k in seen]),
                             [k == len(features[t]) - 1 for t, k in seen])
        for (t, k), p in zip(seen, prob, strict=True):
            out[t][k] = p
    return out


def model_inputs(avia: list[np.ndarray], foreground: list[np.ndarray], labels: list[np.ndarray],
                 centroids: list[np.ndarray], keep_probability: list[np.ndarray], radar: list[np.ndarray],
                 doppler: list[np.ndarray | None], age_ns: list[np.ndarray], params: ClusterParams,
                 overflow: Overflow) -> ModelInputs:
    """Avia + kept Mid-360 cluster points, range-gated radar (with Doppler, where the source
    carries it, and age), kept centroids; counts overflow."""
    n = len(avia)
    out = ModelInputs(
        lidar_points=np.zeros((n, params.lidar_pad, 3), np.float32), lidar_count=np.zeros(n, np.int16),
        lidar_avia_count=np.zeros(n, np.int16), radar_points=np.zeros((n, params.radar_pad, 3), np.float32),
        radar_doppler=np.zeros((n, params.radar_pad), np.float32), radar_doppler_known=np.zeros(n, bool),
        radar_age_s=np.zeros((n, params.radar_pad), np.float32), radar_count=np.zeros(n, np.int16),
        clusters=np.zeros((n, MAX_CLUSTERS, 4), np.float32), cluster_count=np.zeros(n, np.int8))
    threshold = params.filter.keep_threshold
    for f in range(n):
        prob = keep_probability[f]
        kept = np.flatnonzero(prob >= threshold)
        kept = kept[np.argsort(-prob[kept], kind="stable")]
        mid = foreground[f][np.isin(labels[f], kept)]
        out.lidar_points[f], out.lidar_count[f], out.lidar_avia_count[f], over = pad_two(avia[f], mid, params.lidar_pad)
        overflow.lidar += int(over)
        in_range = (radar[f] ** 2).sum(axis=1) <= params.radar_max_range_m**2
        overflow.radar_range_gated += int((~in_range).sum())
        age_s = (np.asarray(age_ns[f], np.float64) / 1e9).reshape(-1, 1)
        known = doppler[f] is not None
        out.radar_doppler_known[f] = known
        dop = doppler[f] if known else np.zeros((len(radar[f]), 1), np.float32)
        radar_in = np.concatenate([radar[f], dop, age_s], axis=1)[in_range]
        padded, out.radar_count[f], over = pad(radar_in, params.radar_pad)
        out.radar_points[f], out.radar_doppler[f], out.radar_age_s[f] = padded[:, :3], padded[:, 3], padded[:, 4]
        overflow.radar += int(over)
        top = kept[:MAX_CLUSTERS]
        out.cluster_count[f] = len(top)
        out.clusters[f, : len(top), :3] = centroids[f][top]
        out.clusters[f, : len(top), 3] = prob[top]
        overflow.clusters += int(len(kept) > MAX_CLUSTERS)
    return out
