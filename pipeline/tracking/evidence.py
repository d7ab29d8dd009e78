"""Per-frame evidence for the smoother and the causal tracker, as `Detections`: the raw
candidates a frame offers, and a per-frame estimator's output as a measurement with its
uncertainty; and the track of one sequence from them."""

from __future__ import annotations

import numpy as np

from pipeline.config import SmootherParams
from pipeline.dataset import SampleBatch
from pipeline.tracking.detections import Detections
from pipeline.tracking.smoother import Smoothed, smooth, track_causal


def kept_clusters(batch: SampleBatch, i: int) -> np.ndarray:
    """(C, 3) kept Mid-360 cluster centroids of frame i, most drone-like first."""
    return batch.clusters[i, : int(batch.cluster_count[i]), :3].numpy().astype(np.float64)


def candidate_evidence(batch: SampleBatch, i: int, params: SmootherParams,
                       var_scale: np.ndarray | None = None, lidar_offset_m: np.ndarray | None = None) -> Detections:
    """Frame i's raw candidates: radar points (with repeat age, and Doppler where the source
    carries it) first, then the kept Mid-360 cluster centroids and the Avia points' median.
    `var_scale` (T,): what each candidate's variance is multiplied by, in the padded order of
    `pipeline.learning.association.candidate_positions` (inf: the candidate is dropped).
    `lidar_offset_m` (clusters pad + 1, 3): added to each kept cluster centroid and (the last
    row) to the Avia median, a learned correction (`pipeline.learning.depth_correction`)."""
    n = int(batch.radar_mask[i].sum())
    radar = batch.radar_points[i, :n].numpy().astype(np.float64)
    doppler = batch.radar_doppler[i, :n].numpy().astype(np.float64)
    age = batch.radar_age_s[i, :n].numpy().astype(np.float64)
    clusters = kept_clusters(batch, i)
    n_avia = int(batch.lidar_avia_count[i])
    avia = (np.median(batch.lidar_points[i, :n_avia].numpy().astype(np.float64), axis=0, keepdims=True) if n_avia
            else np.zeros((0, 3)))
    if lidar_offset_m is not None:
        clusters = clusters + lidar_offset_m[: len(clusters)]
        avia = avia + lidar_offset_m[len(lidar_offset_m) - 1 :][: len(avia)]
    positions = np.concatenate([radar, clusters, avia])
    var = np.concatenate([np.full((n, 3), params.radar_noise_m**2),
                          np.full((len(clusters), 3), params.cluster_noise_m**2),
                          np.full((len(avia), 3), params.avia_noise_m**2)])
    ages = np.concatenate([age, np.zeros(len(clusters) + len(avia))])
    from_cluster = np.concatenate([np.zeros(n, bool), np.ones(len(clusters), bool), np.zeros(len(avia), bool)])
    probability = np.concatenate([np.zeros(n), batch.clusters[i, : len(clusters), 3].numpy().astype(np.float64),
                                  np.zeros(len(avia))])
    from_avia = np.concatenate([np.zeros(n + len(clusters), bool), np.ones(len(avia), bool)])
    if not bool(batch.radar_doppler_known[i]):  # no Doppler in the recording: no velocity reading
        evidence = Detections(positions, var, ages, from_cluster=from_cluster, drone_probability=probability,
                              from_avia=from_avia)
    else:
        direction = radar / np.maximum(np.linalg.norm(radar, axis=1, keepdims=True), 1e-6)
        evidence = Detections(positions, var, ages, doppler, direction, np.full(n, params.doppler_noise_mps**2),
                              from_cluster=from_cluster, drone_probability=probability, from_avia=from_avia)
    if var_scale is None:
        return evidence
    pad_r, pad_c = batch.radar_points.shape[1], batch.clusters.shape[1]
    scale = np.concatenate([var_scale[:n], var_scale[pad_r:pad_r + len(clusters)],
                            var_scale[pad_r + pad_c:pad_r + pad_c + len(avia)]])
    kept = np.isfinite(scale)
    evidence.position_var = evidence.position_var * np.where(kept, scale, 1.0)[:, None]
    return evidence.only(kept)


def network_evidence(position_m: np.ndarray, known: np.ndarray, std_m: np.ndarray | None, i: int,
                     params: SmootherParams) -> Detections:
    """A per-frame estimate (N, 3) as a measurement of frame i, with its predicted per-axis
    std (N, 3), or a fixed one when the estimator has none; nothing where `known` is False."""
    if not known[i]:
        return Detections()
    std = np.full(3, params.fixed_std_m) if std_m is None else np.maximum(std_m[i], params.min_std_m)
    return Detections(position_m[i][None].astype(np.float64), (std**2)[None].astype(np.float64))



def candidate_track(batch: SampleBatch, idx: np.ndarray, prior_m: np.ndarray, params: SmootherParams,
                    causal: bool, own: list[Detections] | None = None,
                    var_scale: np.ndarray | None = None) -> Smoothed:
    """The track of one sequence (rows `idx`, in time order) from its candidates: the offline
    smoother or the causal tracker. With `own` (a per-frame estimator's measurements) that
    estimate is one more candidate offline, and the causal tracker seeds on it and keeps it
    every frame (weighted by its innovation); without, the track is classical. `var_scale`
    (N, T): the learned association's weights on the candidates (`candidate_evidence`)."""
    cands = [candidate_evidence(batch, int(i), params, None if var_scale is None else var_scale[int(i)])
             for i in idx]
    stamps = batch.stamp_ns[idx]
    if own is None:
        if causal:
            return track_causal(stamps, cands, cands, prior_m, params, keep_primary=False)
        return smooth(stamps, cands, cands, prior_m, params, keep_primary=False)
    if causal:
        return track_causal(stamps, own, cands, prior_m, params)
    pooled = [o.extended(c) for o, c in zip(own, cands, strict=True)]
    return smooth(stamps, pooled, pooled, prior_m, params, keep_primary=False)
