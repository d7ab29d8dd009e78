"""The depth / bias correction of the LiDAR candidates: trained on hits with a planted bias
along the line of sight it removes it on held-out frames, with none planted it moves nothing,
the same seed gives the same bytes, and the tracker over corrected candidates is the classical
one over moved positions, judged against it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.config import DepthCorrectionParams, ScoreParams, SmootherParams, TrainParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.evaluation.classical import multi_target_methods
from pipeline.evaluation.methods import Estimator, Form, MethodName, VariantName
from pipeline.learning.depth_correction import (
    candidate_features,
    lidar_offsets,
    offset_targets,
    predict_offsets,
    sensor_basis,
    train_depth_correction,
)
from pipeline.records import MethodKind
from pipeline.schema import MAX_CLUSTERS
from pipeline.tracking.evidence import candidate_evidence

LIDAR_PAD, RADAR_PAD, HITS = 16, 4, 8
PARAMS = DepthCorrectionParams(hidden_size=16)
TRAIN = TrainParams(epochs=60, batch_size=128, learning_rate=0.01, seed=0, threads=1)


def biased_hits(n: int, seed: int, bias_m: float, noise_m: float = 0.03) -> SampleBatch:
    """`n` frames, each one drone at a random place 5-40 m away; its kept Mid-360 cluster (HITS
    points round the centroid) sits `bias_m` nearer the rig than the truth along the line of
    sight, plus noise; two radar points near the truth (never corrected)."""
    rng = np.random.default_rng(seed)
    rng_m, az, el = rng.uniform(5, 40, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.2, 0.5, n)
    truth = np.stack([rng_m * np.cos(el) * np.cos(az), rng_m * np.cos(el) * np.sin(az), rng_m * np.sin(el)], 1)
    los = truth / np.linalg.norm(truth, axis=1, keepdims=True)
    centroid = truth - bias_m * los + rng.normal(0, noise_m, (n, 3))
    lidar = np.zeros((n, LIDAR_PAD, 3))
    lidar[:, :HITS] = centroid[:, None] + rng.normal(0, 0.1, (n, HITS, 3))
    clusters = np.zeros((n, MAX_CLUSTERS, 4))
    clusters[:, 0, :3], clusters[:, 0, 3] = centroid, 0.8
    radar = np.zeros((n, RADAR_PAD, 3))
    radar[:, :2] = truth[:, None] + rng.normal(0, 0.3, (n, 2, 3))
    stamps = np.arange(n, dtype=np.int64) * 100_000_000
    return SampleBatch(
        lidar_points=torch.from_numpy(lidar.astype(np.float32)),
        lidar_mask=torch.arange(LIDAR_PAD)[None].expand(n, -1) < HITS,
        lidar_avia_count=torch.zeros(n, dtype=torch.int64),
        radar_points=torch.from_numpy(radar.astype(np.float32)),
        radar_mask=torch.arange(RADAR_PAD)[None].expand(n, -1) < 2,
        radar_doppler=torch.zeros(n, RADAR_PAD), radar_age_s=torch.zeros(n, RADAR_PAD),
        radar_doppler_known=torch.zeros(n, dtype=torch.bool),
        gt_position_m=torch.from_numpy(truth.astype(np.float32)), gt_valid=torch.ones(n, dtype=torch.bool),
        gt_velocity_mps=torch.zeros(n, 3), clusters=torch.from_numpy(clusters.astype(np.float32)),
        cluster_count=torch.ones(n, dtype=torch.int64), stamp_ns=stamps, gt_stamp_ns=stamps.copy(),
        sequence=np.array([f"seq{seed}"] * n, dtype=object), drone=np.array(["m300"] * n, dtype=object),
        class_id=np.zeros(n, np.int16))


def _residual_along_sight(model, batch: SampleBatch) -> np.ndarray:
    """(M,) truth - corrected candidate along each candidate's line of sight."""
    cands = candidate_features(batch, PARAMS)
    world, _ = predict_offsets(model, cands, PARAMS)
    truth = batch.gt_position_m.numpy().astype(np.float64)[cands.frame]
    return np.einsum("mi,mi->m", sensor_basis(cands.position_m)[:, 0], truth - cands.position_m - world)


def test_the_sensor_basis_is_orthonormal_with_the_line_of_sight_first():
    p = np.array([[10.0, 0.0, 0.0], [3.0, -4.0, 2.0], [0.0, 0.0, 5.0]])
    basis = sensor_basis(p)
    np.testing.assert_allclose(basis @ basis.transpose(0, 2, 1), np.tile(np.eye(3), (3, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(basis[:, 0], p / np.linalg.norm(p, axis=1, keepdims=True))
    np.testing.assert_allclose(basis[0], [[1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=1e-12)  # sight, up, lateral


def test_a_planted_bias_along_the_line_of_sight_is_removed_on_held_out_frames():
    batch, validation, held_out = biased_hits(600, 1, 0.2), biased_hits(150, 2, 0.2), biased_hits(300, 3, 0.2)
    raw = offset_targets(held_out, candidate_features(held_out, PARAMS))[0][:, 0]
    assert abs(raw.mean() - 0.2) < 0.01  # what is planted
    run = train_depth_correction(batch, validation, PARAMS, TRAIN)
    residual = _residual_along_sight(run.model, held_out)
    assert abs(residual.mean()) < 0.05
    assert np.median(np.abs(residual)) < 0.06


def test_no_bias_in_gives_a_near_zero_correction():
    run = train_depth_correction(biased_hits(600, 1, 0.0), biased_hits(150, 2, 0.0), PARAMS, TRAIN)
    world, std = predict_offsets(run.model, candidate_features(biased_hits(300, 3, 0.0), PARAMS), PARAMS)
    assert np.abs(world.mean(axis=0)).max() < 0.02
    assert np.median(np.linalg.norm(world, axis=1)) < 0.05
    assert np.all(std > 0)


def test_the_same_seed_gives_the_same_bytes():
    batch, validation, held_out = biased_hits(300, 1, 0.2), biased_hits(80, 2, 0.2), biased_hits(50, 3, 0.2)
    train = TrainParams(epochs=10, batch_size=64, learning_rate=0.01, seed=4, threads=1)
    first, second = (train_depth_correction(batch, validation, PARAMS, train) for _ in range(2))
    for key, value in first.model.state_dict().items():
        assert value.numpy().tobytes() == second.model.state_dict()[key].numpy().tobytes(), key
    assert lidar_offsets(first.model, held_out, PARAMS).tobytes() == \
        lidar_offsets(second.model, held_out, PARAMS).tobytes()


def test_corrections_move_the_lidar_candidates_and_leave_the_radar():
    batch = biased_hits(3, 0, 0.2)
    offset = np.zeros((MAX_CLUSTERS + 1, 3))
    offset[0] = [0.1, -0.2, 0.3]
    raw = candidate_evidence(batch, 1, SmootherParams())
    moved = candidate_evidence(batch, 1, SmootherParams(), lidar_offset_m=offset)
    np.testing.assert_array_equal(moved.positions_m[:2], raw.positions_m[:2])  # the radar points
    np.testing.assert_allclose(moved.positions_m[2], raw.positions_m[2] + offset[0])  # the kept cluster
    np.testing.assert_array_equal(moved.position_var, raw.position_var)


def test_the_corrected_tracker_is_the_classical_one_judged_against_it():
    batch = biased_hits(40, 0, 0.2)
    sequences = sequences_of(batch)
    prior = np.zeros(3)
    classical = multi_target_methods(batch, sequences, prior, ScoreParams())
    zero = np.zeros((len(batch), MAX_CLUSTERS + 1, 3))
    corrected = multi_target_methods(batch, sequences, prior, ScoreParams(),
                                     corrected=(VariantName("depth_correction"), "no offset", zero))
    for c, m in zip(classical, corrected, strict=True):
        assert m.name == MethodName(VariantName("depth_correction"), c.name.form)
        assert m.anchor == MethodName(Estimator.multi_target, c.name.form) and m.kind == MethodKind.learned
        np.testing.assert_array_equal(m.position_m, c.position_m)
    assert {m.name.form for m in corrected} == {Form.smoother, Form.tracker}


@pytest.mark.parametrize("within_m", [1e-6])
def test_no_candidate_near_the_truth_is_an_input_error(within_m):
    from pipeline.errors import InputError

    with pytest.raises(InputError, match="within_m"):
        train_depth_correction(biased_hits(20, 1, 0.2), None, DepthCorrectionParams(within_m=within_m), TRAIN)
