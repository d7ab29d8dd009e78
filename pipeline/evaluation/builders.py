"""Every method of the evaluation over a batch of flights: those built from the trained
variants, and the classical ones (`classical.classical_methods`: the sanity predictors and the
baselines). `score` builds them all; `predict` builds the one it is asked for, with the same
code, so a flight gets the same trajectory with or without ground truth."""

from __future__ import annotations

import numpy as np

from pipeline.config import Modalities, ScoreParams
from pipeline.dataset import SampleBatch
from pipeline.errors import ConfigError, FormatError
from pipeline.evaluation.classical import (
    classical_methods,
    multi_target_methods,
    per_frame_forms,
    smoother_forms,
    smoother_methods,
)
from pipeline.evaluation.methods import ANCHORS, Form, Method, MethodName, PerFrame, VariantName, VelocitySource
from pipeline.learning.association import CandidateScorer, drone_probability, variance_scale
from pipeline.learning.depth_correction import DepthCorrector, lidar_offsets
from pipeline.learning.model import FusionNet, has_evidence
from pipeline.learning.temporal import TemporalNet, flight_inputs, predict_flight
from pipeline.learning.train import predict_distribution
from pipeline.learning.variant import TrainedVariant, association_params, depth_correction_params
from pipeline.records import MethodKind, ModelRecord


def trajectory_methods(batch: SampleBatch, sequences: dict[str, np.ndarray], prior_m: np.ndarray,
                       variants: list[TrainedVariant], params: ScoreParams, wanted: MethodName | None = None
                       ) -> list[Method]:
    """The methods of the evaluation (docs/EVALUATION.md); only `wanted` when given."""
    def needed(estimator: str) -> bool:
        return wanted is None or wanted.estimator == estimator

    methods: list[Method] = []
    for v in variants:
        if isinstance(v.model, CandidateScorer):
            if needed(v.name):
                methods += _association_methods(VariantName(v.name), v.model, v.record, batch, sequences, prior_m,
                                                params, wanted)
            continue
        if isinstance(v.model, DepthCorrector):
            if needed(v.name):
                offsets = lidar_offsets(v.model, batch, depth_correction_params(v.record))
                what = (f"depth correction {v.name}: each kept cluster and Avia median moved by a small network's "
                        "offset to the prism (trained on the training flights' truth)")
                methods += multi_target_methods(batch, sequences, prior_m, params,
                                                corrected=(VariantName(v.name), what, offsets))
            continue
        if isinstance(v.model, TemporalNet):
            if needed(v.name):
                methods.append(_temporal_method(VariantName(v.name), v.model, v.record, batch, sequences))
            continue
        if not isinstance(v.model, FusionNet):
            continue  # the classifier
        if not needed(v.name):
            continue
        config = v.model.config
        known = has_evidence(batch.lidar_mask, batch.radar_mask, config.modalities).numpy()
        what = f"fusion network {v.name} ({config.modalities.value}, {v.record.train['loss']}), per frame"
        mean, std = predict_distribution(v.model, batch)
        est = PerFrame(VariantName(v.name), MethodKind.learned, what, mean.astype(np.float64), known,
                       reads_clusters=config.modalities != Modalities.radar, anchor=ANCHORS[config.modalities])
        methods += per_frame_forms(est, batch, sequences, prior_m, params)
        if v.name == params.main or std is not None:  # the smoothers: for the main variant and uncertainty heads
            methods += smoother_methods(VariantName(v.name), MethodKind.learned,
                                        what + (" with its predicted std" if std is not None else ""), batch,
                                        sequences, prior_m, params, est, std, forms=smoother_forms(wanted))
    methods = classical_methods(batch, sequences, prior_m, params, wanted) + methods
    if wanted is not None:
        methods = [m for m in methods if m.name == wanted]
        if not methods:
            raise ConfigError(f"no estimator {str(wanted)!r} among the trained variants {[v.name for v in variants]} "
                              "and the classical methods; see the method names in metrics/score.json")
    return methods


def training_prior(variants: list[TrainedVariant], main: str) -> np.ndarray:
    """The training flights' mean position, as the main variant's training recorded it (the
    constant predictor, and where tracks start before any evidence)."""
    ordered = sorted(variants, key=lambda v: v.name != main)
    for v in ordered:
        if v.record.prior_m is not None:
            return np.asarray(v.record.prior_m, np.float64)
    raise FormatError("no trained model records the training flights' mean position; retrain with "
                      "`mmaud-pipe train` (or `dvc repro train`)")


def _temporal_method(name: VariantName, model: TemporalNet, record: ModelRecord, batch: SampleBatch,
                     sequences: dict[str, np.ndarray]) -> Method:
    """A sequence model over each whole flight."""
    n = len(batch)
    pos, vel = np.zeros((n, 3)), np.zeros((n, 3))
    prior = np.asarray(record.prior_m if record.prior_m is not None else np.zeros(3), np.float64)
    for rows in sequences.values():
        pos[rows], vel[rows] = predict_flight(model, batch, flight_inputs(batch, rows, prior, model.temporal))
    form = "bidirectional GRU over the offline smoother's track" if model.temporal.bidirectional else \
        "forward GRU over the causal filter's track"
    return Method(MethodName(name, Form.gru), MethodKind.learned, not model.temporal.bidirectional,
                  VelocitySource.state, f"learned temporal model {name}: {form}", pos, vel)


def _association_methods(name: VariantName, model: CandidateScorer, record: ModelRecord, batch: SampleBatch,
                         sequences: dict[str, np.ndarray], prior_m: np.ndarray, params: ScoreParams,
                         wanted: MethodName | None) -> list[Method]:
    """The smoother and the causal tracker over the classical candidates, each weighted by the
    learned association's probability that it is the drone."""
    config = association_params(record)
    scale = variance_scale(drone_probability(model, batch), config)
    what = (f"learned association {name}: the classical candidates, each weighted by a self-attention "
            "scorer's probability that it is the drone (trained on the training flights' truth)")
    return smoother_methods(name, MethodKind.learned, what, batch, sequences, prior_m, params, var_scale=scale,
                            forms=smoother_forms(wanted))
