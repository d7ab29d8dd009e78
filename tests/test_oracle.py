"""The oracle association (pipeline/evaluation/oracle.py): of a frame's classical candidates
it keeps only those within 1 m of the truth, then runs the smoother and the tracker of
`candidates:*` over them; over the causally clustered shards, the tracker as `oracle_association:live`."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.config import ScoreParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import InputError
from pipeline.evaluation.live import live_test_frames
from pipeline.evaluation.methods import Estimator, Form, MethodName
from pipeline.evaluation.oracle import ORACLE_RADIUS_M, live_oracle_methods, oracle_methods, oracle_scale
from pipeline.evaluation.scoring import score
from pipeline.records import MethodKind
from pipeline.schema import MAX_CLUSTERS
from pipeline.tracking.evidence import candidate_evidence

RADAR_PAD, LIDAR_PAD = 4, 4
DRONE_M = np.array([10.0, 2.0, 3.0])  # hovering
CLUTTER_M = DRONE_M + np.array([5.0, 0.0, 0.0])  # a static return 5 m away, the more drone-like cluster


def hover_with_clutter(n: int, seen_at_m: np.ndarray = DRONE_M) -> SampleBatch:
    """`n` frames at 10 Hz of a drone hovering at DRONE_M, seen as a kept Mid-360 cluster at
    `seen_at_m` (its truth unless given), beside a kept cluster at CLUTTER_M that the cluster
    filter finds more drone-like (listed first); no radar, no Avia."""
    clusters = np.zeros((n, MAX_CLUSTERS, 4))
    clusters[:, 0, :3], clusters[:, 0, 3] = CLUTTER_M, 0.9
    clusters[:, 1, :3], clusters[:, 1, 3] = seen_at_m, 0.5
    stamps = np.arange(n, dtype=np.int64) * 100_000_000
    return SampleBatch(
        lidar_points=torch.zeros(n, LIDAR_PAD, 3), lidar_mask=torch.zeros(n, LIDAR_PAD, dtype=torch.bool),
        lidar_avia_count=torch.zeros(n, dtype=torch.int64), radar_points=torch.zeros(n, RADAR_PAD, 3),
        radar_mask=torch.zeros(n, RADAR_PAD, dtype=torch.bool), radar_doppler=torch.zeros(n, RADAR_PAD),
        radar_age_s=torch.zeros(n, RADAR_PAD), radar_doppler_known=torch.zeros(n, dtype=torch.bool),
        gt_position_m=torch.from_numpy(np.tile(DRONE_M, (n, 1)).astype(np.float32)),
        gt_valid=torch.ones(n, dtype=torch.bool), gt_velocity_mps=torch.zeros(n, 3),
        clusters=torch.from_numpy(clusters.astype(np.float32)), cluster_count=torch.full((n,), 2, dtype=torch.int64),
        stamp_ns=stamps, gt_stamp_ns=stamps.copy(), sequence=np.array(["hover"] * n, dtype=object),
        drone=np.array(["m300"] * n, dtype=object), class_id=np.zeros(n, np.int16))


def test_the_oracle_keeps_the_drones_candidate_and_drops_the_clutter_5_m_away():
    batch = hover_with_clutter(1)
    params = ScoreParams().smoother
    everything = candidate_evidence(batch, 0, params)
    assert len(everything.positions_m) == 2  # the clutter (first) and the drone
    kept = candidate_evidence(batch, 0, params, oracle_scale(batch, np.array([DRONE_M]))[0])
    np.testing.assert_allclose(kept.positions_m, [DRONE_M])
    np.testing.assert_array_equal(kept.position_var, everything.position_var[1:])  # its weight unchanged


def test_the_oracle_radius_is_1_m_and_a_frame_without_truth_keeps_nothing():
    batch = hover_with_clutter(3)
    truth = np.array([DRONE_M + [ORACLE_RADIUS_M - 0.01, 0, 0], DRONE_M + [ORACLE_RADIUS_M + 0.01, 0, 0],
                      [np.nan] * 3])
    scale = oracle_scale(batch, truth)
    assert scale.shape == (3, RADAR_PAD + MAX_CLUSTERS + 1)
    kept = [int(np.isfinite(row).sum()) for row in scale]
    assert kept == [1, 0, 0]  # just inside; just outside; no truth
    assert np.isfinite(scale[0, RADAR_PAD + 1])  # the drone's cluster (the second)


def test_the_oracle_tracks_hold_the_drone_where_the_clutter_is_the_likelier_cluster():
    batch = hover_with_clutter(30)
    truth = np.tile(DRONE_M, (30, 1))
    methods = oracle_methods(batch, sequences_of(batch), np.zeros(3), ScoreParams(), truth)
    assert [str(m.name) for m in methods] == ["oracle_association:smoother", "oracle_association:tracker"]
    assert all(m.kind == MethodKind.oracle for m in methods)
    for m in methods:
        error_m = np.linalg.norm(m.position_m - truth, axis=1)
        assert error_m[10:].max() < 0.1, (str(m.name), error_m.max())  # after the track has settled from the prior


def test_the_live_oracle_tracks_the_causal_shards_candidates_and_is_a_live_oracle_row():
    """Over the causal shards the drone's cluster sits 0.5 m off the truth (inside the radius), over
    the offline ones on it: the live row follows the causal shards' candidate, the offline row the
    offline one, and the live row is scored causal end to end, as an oracle."""
    n, offset = 30, np.array([0.5, 0.0, 0.0])
    batch, live = hover_with_clutter(n), hover_with_clutter(n, DRONE_M + offset)
    truth = np.tile(DRONE_M, (n, 1))
    params = ScoreParams(bootstrap=ScoreParams().bootstrap.__class__(replicates=20))
    methods = live_oracle_methods(live_test_frames(live, batch, 0), np.zeros(3), params, truth)
    assert [m.name for m in methods] == [MethodName(Estimator.oracle_association, Form.live)]
    (m,) = methods
    assert m.kind == MethodKind.oracle and m.causal and m.clusters_causal
    np.testing.assert_allclose(np.linalg.norm(m.position_m[10:] - truth[10:], axis=1), 0.5, atol=0.05)
    offline = oracle_methods(batch, sequences_of(batch), np.zeros(3), params, truth)[1]
    assert np.linalg.norm(offline.position_m[10:] - truth[10:], axis=1).max() < 0.1
    sanity = replace(offline, name=MethodName(Estimator.constant), kind=MethodKind.sanity)
    result = score(batch, [m, sanity], sequences_of(batch), params).methods[str(m.name)]
    assert result.kind == MethodKind.oracle and result.causal


def test_the_live_rows_frame_check_refuses_causal_shards_of_other_frames():
    batch = hover_with_clutter(5)
    with pytest.raises(InputError, match="other test frames"):
        live_test_frames(batch.select(np.arange(4)), batch, 0)
