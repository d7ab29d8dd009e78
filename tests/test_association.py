"""Learned association: trained on frames with a moving drone and a stationary radar clutter
cluster, it ranks the drone's candidates above the clutter it was trained to reject, and the
tracker that takes its scores as weights follows the drone where the classical one follows
the clutter."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.config import AssociationParams, SmootherParams, TrainParams
from pipeline.dataset import SampleBatch
from pipeline.learning.association import (
    CandidateScorer,
    candidate_tokens,
    choose_min_probability,
    drone_probability,
    train_association,
    variance_scale,
)
from pipeline.schema import MAX_CLUSTERS
from pipeline.tracking.evidence import candidate_track

RADAR_PAD, LIDAR_PAD = 16, 8
CLUTTER_M = np.array([12.0, -3.0, 1.0])  # a lamp post: the radar sees it every frame, still


def clutter_world(n: int, seed: int, drone_radar: bool = True) -> SampleBatch:
    """`n` frames at 10 Hz: a drone flying a circle (a kept Mid-360 cluster near it, and where
    `drone_radar` two radar points with Doppler), and six radar points of a stationary object
    (Doppler 0, repeats of growing age) that no cluster shows."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 10.0
    phase = rng.uniform(0, 2 * np.pi)
    target = np.stack([8 + 4 * np.cos(0.3 * t + phase), 4 * np.sin(0.3 * t + phase), 3 + 0.5 * np.sin(t)], 1)
    radar = np.zeros((n, RADAR_PAD, 3))
    doppler = np.zeros((n, RADAR_PAD))
    age = np.zeros((n, RADAR_PAD))
    radar_count = np.zeros(n, np.int64)
    clusters = np.zeros((n, MAX_CLUSTERS, 4))
    for i in range(n):
        k = 0
        if drone_radar:
            radar[i, :2] = target[i] + rng.normal(0, 0.3, (2, 3))
            doppler[i, :2] = rng.normal(1.2, 0.3, 2) * rng.choice([-1, 1])
            k = 2
        radar[i, k:k + 6] = CLUTTER_M + rng.normal(0, 0.08, (6, 3))
        age[i, k:k + 6] = rng.uniform(0.0, 1.5, 6)
        radar_count[i] = k + 6
        clusters[i, 0, :3] = target[i] + rng.normal(0, 0.1, 3)
        clusters[i, 0, 3] = rng.uniform(0.3, 0.9)
    radar_mask = np.arange(RADAR_PAD)[None] < radar_count[:, None]
    stamps = np.arange(n, dtype=np.int64) * 100_000_000
    return SampleBatch(
        lidar_points=torch.zeros(n, LIDAR_PAD, 3), lidar_mask=torch.zeros(n, LIDAR_PAD, dtype=torch.bool),
        lidar_avia_count=torch.zeros(n, dtype=torch.int64),
        radar_points=torch.from_numpy(radar.astype(np.float32)), radar_mask=torch.from_numpy(radar_mask),
        radar_doppler=torch.from_numpy(doppler.astype(np.float32)),
        radar_age_s=torch.from_numpy(age.astype(np.float32)), radar_doppler_known=torch.ones(n, dtype=torch.bool),
        gt_position_m=torch.from_numpy(target.astype(np.float32)), gt_valid=torch.ones(n, dtype=torch.bool),
        gt_velocity_mps=torch.zeros(n, 3), clusters=torch.from_numpy(clusters.astype(np.float32)),
        cluster_count=torch.ones(n, dtype=torch.int64), stamp_ns=stamps, gt_stamp_ns=stamps.copy(),
        sequence=np.array([f"seq{seed}"] * n, dtype=object), drone=np.array(["mavic3"] * n, dtype=object),
        class_id=np.zeros(n, np.int16))


PARAMS = AssociationParams(width=16, heads=2, dropout=0.0)
TRAIN = TrainParams(epochs=8, learning_rate=0.01, seed=0)


@pytest.fixture(scope="module")
def trained():
    return train_association(clutter_world(300, 1), clutter_world(100, 2), PARAMS, TRAIN)


def test_tokens_follow_the_candidate_order_and_mask_the_padding():
    batch = clutter_world(3, 0)
    tokens, valid, positions = candidate_tokens(batch)
    assert tokens.shape == (3, RADAR_PAD + MAX_CLUSTERS + 1, 11)
    assert valid[:, :8].all() and not valid[:, 8:RADAR_PAD].any() and valid[:, RADAR_PAD].all()
    assert not valid[:, RADAR_PAD + 1:].any()  # no second cluster, no Avia points
    assert torch.equal(positions[:, RADAR_PAD], batch.clusters[:, 0, :3].double())
    assert (tokens[~valid] == 0).all()


def test_the_drone_ranks_above_the_stationary_clutter_it_was_trained_to_reject(trained):
    probability = drone_probability(trained.model, clutter_world(50, 3))
    drone = np.concatenate([probability[:, :2], probability[:, RADAR_PAD:RADAR_PAD + 1]], 1)
    clutter = probability[:, 2:8]
    assert (drone.min(1) > clutter.max(1)).all()
    assert clutter.max() < 0.2 and drone.min() > 0.5
    assert trained.curve[trained.best_epoch - 1].val_rmse_m < 0.5  # its top pick lies at the drone


def test_a_tracker_weighted_by_the_scores_is_not_pulled_onto_clutter_the_drone_flies_past(trained):
    """The drone (its cluster only, no radar return of its own) flies at 2 m/s through 0.6 m of
    the clutter: the classical causal tracker is pulled towards the six clutter points as it
    passes; weighted by the scores it stays on the drone's cluster."""
    base = clutter_world(80, 4, drone_radar=False)
    t = np.arange(len(base)) / 10.0
    truth = CLUTTER_M + np.stack([2.0 * (t - 4.0), np.full_like(t, 0.3), np.full_like(t, 0.5)], 1)
    clusters = base.clusters.clone()
    clusters[:, 0, :3] = torch.from_numpy(truth + np.random.default_rng(0).normal(0, 0.1, truth.shape))
    batch = replace(base, clusters=clusters, gt_position_m=torch.from_numpy(truth.astype(np.float32)))
    idx = np.arange(len(batch))
    classical = candidate_track(batch, idx, truth[0], SmootherParams(), causal=True)
    scale = variance_scale(drone_probability(trained.model, batch), PARAMS)
    weighted = candidate_track(batch, idx, truth[0], SmootherParams(), causal=True, var_scale=scale)
    worst = {name: np.linalg.norm(track.position_m - truth, axis=1).max()
             for name, track in (("classical", classical), ("weighted", weighted))}
    assert worst["weighted"] < 0.35 < 0.45 < worst["classical"]


class FixedScores(CandidateScorer):
    """Every radar point scored 0.25, every cluster 0.95: a scorer whose clutter sits at a known level."""

    def forward(self, tokens, valid):
        radar = tokens[..., 0] > 0.5
        return torch.where(radar, torch.logit(torch.tensor(0.25)), torch.logit(torch.tensor(0.95)))


def test_the_threshold_chosen_on_validation_lets_the_track_coast_where_only_clutter_is_seen():
    """The drone's cluster is missing for 5 s: a threshold below the clutter's 0.25 lets the
    tracker re-seed on the clutter; the first grid value above it makes it coast instead."""
    flight = clutter_world(120, 5, drone_radar=False)
    unseen = flight.cluster_count.clone()
    unseen[40:90] = 0
    flight = replace(flight, cluster_count=unseen)
    prior_m = flight.gt_position_m[0].double().numpy()
    chosen, figures = choose_min_probability(FixedScores(PARAMS), flight, PARAMS, prior_m, SmootherParams())
    assert chosen == 0.3
    assert figures[0.3] < 0.5 * figures[0.2] and figures[0.05] == figures[0.2]
