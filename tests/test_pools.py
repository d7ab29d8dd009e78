"""Pools of test flights scored alone beside the whole pool (params score.pools,
pipeline/evaluation/scoring.py): the paper's conditions, its rooftop M300 flights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from pipeline.config import BootstrapParams, ScoreParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import ConfigError
from pipeline.evaluation.methods import Estimator, Form, Method, MethodName, VariantName, VelocitySource
from pipeline.evaluation.scoring import score
from pipeline.evaluation.tables import paper_tables
from pipeline.records import MethodKind
from pipeline.schema import MAX_CLUSTERS
from pipeline.synth.config import Pattern, demo_flights

PARAMS_YAML = Path(__file__).resolve().parent.parent / "params.yaml"
FRAMES = 20  # a flight, at 10 Hz
ROOFTOP = ["2023-08-24-12-20-44_m300", "2023-08-24-15-41-07_m300"]
CARPARK = "2023-08-24-14-33-21_m300"


def three_flights() -> SampleBatch:
    """Two rooftop flights and a carpark flight, `FRAMES` frames each, the drone at the origin."""
    names = [*ROOFTOP, CARPARK]
    n = FRAMES * len(names)
    stamps = np.concatenate([k * 10**12 + np.arange(FRAMES, dtype=np.int64) * 100_000_000 for k in range(3)])
    return SampleBatch(
        lidar_points=torch.zeros(n, 1, 3), lidar_mask=torch.zeros(n, 1, dtype=torch.bool),
        lidar_avia_count=torch.zeros(n, dtype=torch.int64), radar_points=torch.zeros(n, 1, 3),
        radar_mask=torch.zeros(n, 1, dtype=torch.bool), radar_doppler=torch.zeros(n, 1), radar_age_s=torch.zeros(n, 1),
        radar_doppler_known=torch.zeros(n, dtype=torch.bool), gt_position_m=torch.zeros(n, 3),
        gt_valid=torch.ones(n, dtype=torch.bool), gt_velocity_mps=torch.zeros(n, 3),
        clusters=torch.zeros(n, MAX_CLUSTERS, 4), cluster_count=torch.zeros(n, dtype=torch.int64), stamp_ns=stamps,
        gt_stamp_ns=stamps.copy(), sequence=np.repeat(np.array(names, dtype=object), FRAMES),
        drone=np.array(["m300"] * n, dtype=object), class_id=np.zeros(n, np.int16))


def _method(name: MethodName, kind: MethodKind, offset_m: np.ndarray) -> Method:
    position = np.zeros((len(offset_m), 3))
    position[:, 0] = offset_m
    return Method(name, kind, True, VelocitySource.zero, "", position, np.zeros_like(position), reads_clusters=False)


def test_a_pool_is_scored_alone_beside_the_whole_pool():
    """1 m off on the rooftop flights, 3 m on the carpark flight: the rooftop pool reads 1 m."""
    batch = three_flights()
    sequences = sequences_of(batch)
    offset = np.where(batch.sequence == CARPARK, 3.0, 1.0)
    methods = [_method(MethodName(Estimator.constant), MethodKind.sanity, offset),
               _method(MethodName(Estimator.kalman, Form.tracker), MethodKind.baseline, offset / 2)]
    params = ScoreParams(bootstrap=BootstrapParams(replicates=200), pools={"rooftop": ["*-12-20-44_m300",
                                                                                       "*-15-41-07_m300"]})
    scores = score(batch, methods, sequences, params)
    pool = scores.pools["rooftop"]
    assert pool.flights == ROOFTOP and pool.globs == params.pools["rooftop"]
    rooftop, whole = pool.methods["constant"], scores.methods["constant"]
    assert (rooftop.position_rmse_m, rooftop.position_rmse_ci95_lo_m, rooftop.position_rmse_ci95_hi_m) == (1, 1, 1)
    assert rooftop.frames == 2 * FRAMES and whole.frames == 3 * FRAMES
    assert whole.position_rmse_m == round(np.sqrt((40 * 1 + 20 * 9) / 60), 4)  # 1.9149
    assert whole.gospa_m == round(np.sqrt(2.0), 4) and rooftop.gospa_m == 1.0  # the carpark's 3 m cut at 2 m
    assert (rooftop.wrong_object_s, whole.wrong_object_s) == (0.0, 2.0)  # 20 frames at 0.1 s beyond 2 m
    assert pool.methods["kalman:tracker"].position_rmse_m == 0.5
    assert scores.methods["kalman:tracker"] == score(batch, methods, sequences,
                                                     ScoreParams(bootstrap=params.bootstrap)).methods["kalman:tracker"]


def test_a_pool_glob_that_matches_no_test_flight_is_a_config_error_naming_the_key():
    batch = three_flights()
    methods = [_method(MethodName(Estimator.constant), MethodKind.sanity, np.ones(len(batch)))]
    params = ScoreParams(pools={"paper_conditions": [ROOFTOP[0], "*_m300_v9"]})
    with pytest.raises(ConfigError, match=r"^params score\.pools\.paper_conditions: '\*_m300_v9' matches no test "):
        score(batch, methods, sequences_of(batch), params)


def test_params_yaml_pools_the_demos_rooftop_m300_test_flights_as_the_papers_conditions():
    chosen = yaml.safe_load(PARAMS_YAML.read_text())["score"]["pools"]["paper_conditions"]
    rooftop_m300 = [f.name for f in demo_flights() if f.split == "test" and f.drone == "m300"
                    and f.pattern == Pattern.rooftop]
    assert sorted(chosen) == sorted(rooftop_m300) and len(chosen) == 5


def test_the_papers_orderings_are_read_in_the_whole_pool_and_in_each_pool():
    """The fusion 0.5 m off on the rooftop flights and 3 m on the carpark one, the Kalman 1 m off
    everywhere: on the rooftop pool the paper's ordering (fusion below Kalman) holds by interval; in
    the whole pool the fusion reads 1.78 m, above the Kalman's 1 m, its interval reaching below."""
    batch = three_flights()
    rooftop = batch.sequence != CARPARK
    kalman = MethodName(Estimator.kalman, Form.tracker)
    fused = MethodName(VariantName("fusion_paper"), Form.outlier_fix_and_smoothing)
    methods = [_method(MethodName(Estimator.constant), MethodKind.sanity, np.full(len(batch), 4.0)),
               _method(kalman, MethodKind.baseline, np.ones(len(batch))),
               _method(fused, MethodKind.learned, np.where(rooftop, 0.5, 3.0))]
    params = ScoreParams(bootstrap=BootstrapParams(replicates=200), pools={"rooftop": ROOFTOP})
    scores = score(batch, methods, sequences_of(batch), params)
    table2, table3 = paper_tables(scores.methods, scores.pools, "fusion_paper", "fusion_rmse")
    assert [row.method for row in table2.rows] == [str(kalman), str(fused)]
    assert [row.paper_position_m for row in table2.rows] == [2.79, 1.67]
    readings = {c.pool: (c.lower, c.higher, c.reading) for c in table2.claims}
    assert readings == {"whole pool": (str(fused), str(kalman), "reversed"),
                        "rooftop": (str(fused), str(kalman), "by_interval")}
    assert round(next(c.lower_m for c in table2.claims if c.pool == "whole pool"), 2) == 1.78
    assert table3.rows == [r for r in table3.rows if r.method == str(fused)] and table3.claims == []
