"""Estimation over time: the robust smoother, radar repeat ages, the temporal model, and
that causal forms never read a future frame."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.config import FusionConfig, SmootherParams, TemporalConfig, TrainParams
from pipeline.dataset import sequences_of, truth_mean
from pipeline.learning.temporal import flight_inputs, predict_flight, train_temporal
from pipeline.recording.radar import repeat_ages_ns
from pipeline.tracking.detections import Detections
from pipeline.tracking.smoother import smooth, track_causal
from stages.formats.shards import load_split

NS = 1_000_000_000


def _constant_velocity_flight(seed: int = 0, n: int = 200, noise_m: float = 0.5, outliers: int = 15):
    """10 Hz, 2 m/s along x and -1 m/s along y; radar-like points with 0.5 m noise, gaps,
    gross outliers, and a Doppler per point."""
    rng = np.random.default_rng(seed)
    stamps = (np.arange(n) * 0.1 * NS).astype(np.int64)
    t = stamps / NS
    velocity = np.array([2.0, -1.0, 0.0])
    truth = np.array([10.0, 5.0, 6.0]) + t[:, None] * velocity
    evidence = []
    bad = set(rng.choice(n, outliers, replace=False).tolist())
    for i in range(n):
        if i % 7 == 3:  # missed frames: bridged by the motion model
            evidence.append(Detections())
            continue
        z = truth[i] + rng.normal(0, noise_m, 3)
        if i in bad:
            z = truth[i] + rng.uniform(-15, 15, 3)  # clutter far off
        u = z / np.linalg.norm(z)
        evidence.append(Detections(z[None], np.full((1, 3), noise_m**2), np.zeros(1),
                                      np.array([u @ velocity + rng.normal(0, 0.15)]), u[None], np.array([0.15**2])))
    return stamps, truth, velocity, evidence


def test_the_smoother_recovers_a_constant_velocity_track_through_outliers():
    stamps, truth, velocity, evidence = _constant_velocity_flight()
    params = replace(SmootherParams(), process_noise=0.5)  # the truth does not manoeuvre
    result = smooth(stamps, evidence, evidence, np.zeros(3), params, keep_primary=False)
    error = np.linalg.norm(result.position_m - truth, axis=1)
    assert np.sqrt(np.mean(error**2)) < 0.2  # per-axis measurement noise 0.5 m, 3-D ~0.87 m
    np.testing.assert_allclose(result.velocity_mps[20:-20], np.tile(velocity, (160, 1)), atol=0.25)
    causal = track_causal(stamps, evidence, evidence, np.zeros(3), params, keep_primary=False)
    assert np.sqrt(np.mean(np.linalg.norm(causal.position_m[20:] - truth[20:], axis=1) ** 2)) < 0.45


def test_a_repeated_radar_point_of_known_age_is_where_the_drone_was():
    """Stale copies seen 0.5 s later pull a plain smoother back along the track; with their
    age the smoother places them where they belong."""
    stamps, truth, _, evidence = _constant_velocity_flight(outliers=0, noise_m=0.2)
    stale = []
    for i, ev in enumerate(evidence):
        if i >= 5 and len(evidence[i - 5].positions_m):
            old = evidence[i - 5]
            stale.append(ev.extended(Detections(old.positions_m, old.position_var, np.full(1, 0.5))))
        else:
            stale.append(ev)
    params = replace(SmootherParams(), process_noise=0.5)
    with_age = smooth(stamps, stale, stale, np.zeros(3), params, keep_primary=False)
    blind = [Detections(ev.positions_m, ev.position_var) for ev in stale]  # ages forgotten
    without = smooth(stamps, blind, blind, np.zeros(3), params, keep_primary=False)
    err = lambda r: np.sqrt(np.mean(np.linalg.norm(r.position_m[10:-10] - truth[10:-10], axis=1) ** 2))  # noqa: E731
    assert err(with_age) < 0.15 < 0.4 < err(without)


def test_repeat_ages_of_exact_copies_within_the_window():
    a, b = np.array([[1.0, 2, 3]], np.float32), np.array([[4.0, 5, 6]], np.float32)
    frames = [a, np.concatenate([a, b]), b, a]
    stamps = np.array([0, 100, 200, 2000]) * 1_000_000
    ages = repeat_ages_ns(stamps, frames, window_ns=1_500_000_000, match_m=0.0)
    assert [x.tolist() for x in ages] == [[0], [100_000_000, 0], [100_000_000], [0]]  # the last: beyond 1.5 s


def test_repeat_ages_of_jittered_repeats_chain_to_the_first_appearance():
    """The vendor repeats past points jittered: within the match radius a point is a repeat, and a
    cluster that stays for seconds ages with it, past the window (each repeat is within it of the
    one before); a point farther than the radius is fresh."""
    rng = np.random.default_rng(0)
    centre = np.array([2.0, 0.5, 8.0])
    stamps = np.arange(0, 40) * 100_000_000  # 4 s at 10 Hz
    frames = [(centre + rng.normal(0, 0.03, (3, 3))).astype(np.float32) for _ in stamps]
    frames[20] = np.concatenate([frames[20], [[9.0, 9.0, 9.0]]]).astype(np.float32)
    ages = repeat_ages_ns(stamps, frames, window_ns=1_500_000_000, match_m=0.2)
    assert ages[0].tolist() == [0, 0, 0]
    assert (ages[39] == 3_900_000_000).all()  # the cluster has shown here for 3.9 s
    assert ages[20][-1] == 0  # the stray point is fresh
    none = repeat_ages_ns(stamps, frames, window_ns=1_500_000_000, match_m=0.0)
    assert all((x == 0).all() for x in none)  # no exact copies: with match 0 every point is fresh


def _perturbed(evidence: list[Detections], k: int) -> list[Detections]:
    """Frame k's measurement moved by 0.3 m (inside the gate: it is used)."""
    out = list(evidence)
    ev = out[k] if len(out[k].positions_m) else out[k + 1]
    out[k] = Detections(ev.positions_m + 0.3, ev.position_var)
    return out


def test_the_causal_filter_never_reads_a_future_frame():
    stamps, truth, _, evidence = _constant_velocity_flight()
    params = SmootherParams()
    base = track_causal(stamps, evidence, evidence, np.zeros(3), params, keep_primary=False)
    good = [i for i, ev in enumerate(evidence)
            if len(ev.positions_m) and np.linalg.norm(ev.positions_m[0] - truth[i]) < 1]
    for k in (good[40], good[100]):  # frames with a measurement near the truth: the filter uses them
        moved = track_causal(stamps, _perturbed(evidence, k), _perturbed(evidence, k), np.zeros(3), params,
                              keep_primary=False)
        np.testing.assert_array_equal(moved.position_m[:k], base.position_m[:k])
        np.testing.assert_array_equal(moved.velocity_mps[:k], base.velocity_mps[:k])
        assert not np.array_equal(moved.position_m[k:], base.position_m[k:])  # the change does arrive


def _tiny_temporal(bidirectional: bool) -> tuple[FusionConfig, TemporalConfig, TrainParams]:
    frame = FusionConfig(width=32, head_hidden=16, dropout=0.0, radar_motion=True)
    config = TemporalConfig(bidirectional=bidirectional, hidden_size=32, window_frames=16, window_stride_frames=8)
    return frame, config, TrainParams(epochs=120, learning_rate=3e-3, seed=0)


def test_the_temporal_model_overfits_a_tiny_shard_set(small_shards):
    batch = load_split(small_shards, "train")
    first = next(iter(sequences_of(batch).values()))[:48]
    tiny = batch.select(first)
    prior = truth_mean(tiny.gt_position_m.numpy(), tiny.gt_valid.numpy())
    frame, config, params = _tiny_temporal(bidirectional=True)
    reference = flight_inputs(tiny, np.arange(len(tiny)), prior, config)
    known = np.isfinite(reference.target).all(1)
    before = np.median(np.linalg.norm(reference.track[known, :3] - reference.target[known], axis=1))
    trained = train_temporal(tiny, None, frame, config, params, prior)
    position, _ = predict_flight(trained.model, tiny, reference)
    after = np.median(np.linalg.norm(position[known] - reference.target[known], axis=1))
    assert trained.curve[-1].train_loss < 0.3 * trained.curve[0].train_loss
    assert after < 0.1 and after < 0.5 * before


@pytest.mark.parametrize("k", [20, 33])
def test_the_causal_temporal_model_never_reads_a_future_frame(small_shards, k):
    batch = load_split(small_shards, "test")
    rows = next(iter(sequences_of(batch).values()))[:48]
    seq = batch.select(rows)
    frame, config, _ = _tiny_temporal(bidirectional=False)
    torch.manual_seed(0)
    from pipeline.learning.temporal import TemporalNet

    model = TemporalNet(frame, config).eval()
    prior = np.zeros(3)
    base = predict_flight(model, seq, flight_inputs(seq, np.arange(len(seq)), prior, config))
    seq.radar_points[k] += 30.0  # frame k's radar points elsewhere, and a LiDAR point
    seq.radar_mask[k, 0] = True
    seq.lidar_points[k, 0] = torch.tensor([3.0, -4.0, 5.0])
    seq.lidar_mask[k, 0] = True
    moved = predict_flight(model, seq, flight_inputs(seq, np.arange(len(seq)), prior, config))
    for b, m in zip(base, moved, strict=True):
        np.testing.assert_array_equal(m[:k], b[:k])
    assert not np.array_equal(moved[0][k:], base[0][k:])


def test_doppler_readings_stay_with_their_radar_points_through_pooling_and_gating():
    """A network's estimate put before the radar points must not shift which point a Doppler
    reading belongs to; gating keeps or drops each reading with its own point."""
    radar = Detections(np.array([[10.0, 0, 5], [40.0, 40, 5]]), np.full((2, 3), 0.25), np.zeros(2),
                          np.array([3.0, 0.0]), np.array([[1.0, 0, 0], [0.7, 0.7, 0]]), np.full(2, 0.01))
    network = Detections(np.array([[10.2, 0.1, 5.0]]), np.full((1, 3), 0.5))
    pooled = network.extended(radar)
    assert pooled.doppler_of.tolist() == [1, 2]
    near_drone = pooled.only(np.array([True, True, False]))  # the far (clutter) point gated out
    assert near_drone.doppler_mps.tolist() == [3.0] and near_drone.doppler_of.tolist() == [1]
    np.testing.assert_array_equal(near_drone.positions_m[near_drone.doppler_of[0]], [10.0, 0, 5])
