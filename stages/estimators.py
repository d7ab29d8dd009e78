"""Every trajectory estimator over a batch of flights: the trained variants loaded from a
models directory, and the methods built from them, the sanity predictors and the baselines.
`score` builds them all; `predict` builds the one it is asked for, with the same code, so a
flight gets the same trajectory with or without ground truth."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline import typed
from pipeline.classify import FlightTypes, TypeClassifier, classify_flights
from pipeline.config import ClassifierParams, Modalities, ScoreParams
from pipeline.dataset import SampleBatch
from pipeline.errors import ConfigError, FormatError, InputError
from pipeline.evaluate import (
    Kind,
    Method,
    PerFrame,
    VelocitySource,
    baseline_methods,
    per_frame_forms,
    sanity_methods,
    smoother_methods,
)
from pipeline.model import FusionNet, has_evidence
from pipeline.records import ModelRecord
from pipeline.temporal import TemporalNet, flight_inputs, predict_flight
from pipeline.train import predict_distribution
from stages.formats.models import is_model_dir, load_model


@dataclass(frozen=True)
class Trained:
    name: str
    model: FusionNet | TemporalNet | TypeClassifier
    record: ModelRecord


def load_variants(models_dir: Path) -> list[Trained]:
    """Every trained variant under `models_dir` (one sub-directory each), by name."""
    names = sorted(p.name for p in models_dir.iterdir() if is_model_dir(p)) if models_dir.is_dir() else []
    if not names:
        raise InputError(f"{models_dir}: no trained models; run `mmaud-pipe train` (or `dvc repro`)")
    return [Trained(name, *load_model(models_dir / name)) for name in names]


def trajectory_methods(batch: SampleBatch, sequences: dict[str, np.ndarray], prior_m: np.ndarray,
                       variants: list[Trained], params: ScoreParams, wanted: str | None = None) -> list[Method]:
    """The methods of the evaluation (docs/EVALUATION.md); only `wanted` (a method name) when given."""
    def needed(estimator: str) -> bool:
        return wanted is None or wanted.split(":")[0] == estimator

    methods: list[Method] = []
    main_modalities = Modalities.fusion
    for v in variants:
        if isinstance(v.model, TemporalNet):
            if needed(v.name):
                methods.append(_temporal_method(v.name, v.model, v.record, batch, sequences))
            continue
        if not isinstance(v.model, FusionNet):
            continue  # the classifier
        if v.name == params.main:
            main_modalities = v.model.config.modalities
        if not needed(v.name):
            continue
        config = v.model.config
        known = has_evidence(batch.lidar_mask, batch.radar_mask, config.modalities).numpy()
        what = f"fusion network {v.name} ({config.modalities.value}, {v.record.train['loss']}), per frame"
        mean, std = predict_distribution(v.model, batch)
        est = PerFrame(v.name, Kind.learned, what, mean.astype(np.float64), known,
                       reads_clusters=config.modalities != Modalities.radar)
        methods += per_frame_forms(est, batch, sequences, prior_m, params)
        if v.name == params.main or std is not None:  # the smoothers: for the main variant and uncertainty heads
            methods += smoother_methods(v.name, Kind.learned, what + (" with its predicted std" if std is not None
                                                                      else ""), batch, sequences, prior_m, params,
                                        est, std)
    classical = []
    if needed("constant") or needed("hold_last_cluster") or needed("hold_last_radar") or needed("reference_only"):
        classical += sanity_methods(batch, sequences, prior_m, main_modalities, params)
    if needed("kalman"):
        classical += baseline_methods(batch, sequences, prior_m, params)
    if needed("candidates"):
        classical += smoother_methods("candidates", Kind.baseline, "classical: LiDAR clusters, Avia median and radar "
                                      "points (Doppler, repeat age) as candidates, no network", batch, sequences,
                                      prior_m, params)
    methods = classical + methods
    if wanted is not None:
        methods = [m for m in methods if m.name == wanted]
        if not methods:
            raise ConfigError(f"no estimator {wanted!r} among the trained variants {[v.name for v in variants]} "
                              "and the classical methods; see the method names in metrics/score.json")
    return methods


def training_prior(variants: list[Trained], main: str) -> np.ndarray:
    """The training flights' mean position, as the main variant's training recorded it (the
    constant predictor, and where tracks start before any evidence)."""
    ordered = sorted(variants, key=lambda v: v.name != main)
    for v in ordered:
        if v.record.prior_m is not None:
            return np.asarray(v.record.prior_m, np.float64)
    raise FormatError("no trained model records the training flights' mean position; retrain with "
                      "`mmaud-pipe train` (or `dvc repro train`)")


def classifier_params(record: ModelRecord) -> ClassifierParams:
    return typed.build(ClassifierParams, record.classifier, f"variant {record.variant}: classifier", FormatError)


@dataclass(frozen=True)
class TypedFlight:
    """A flight's predicted drone type."""

    classes: list[str]
    result: FlightTypes
    class_id: int  # the predicted type as the class id the recordings use (-1: not in the map)

    @property
    def drone_type(self) -> str:
        return self.classes[self.result.flight.index]

    def frame_types(self) -> list[str]:
        return [self.classes[k] for k in self.result.frame_probabilities.argmax(axis=1)]


def classifier_prior(record: ModelRecord) -> np.ndarray:
    """Where the classifier's tracks start: its training flights' mean position (else the origin)."""
    return np.asarray(record.prior_m or np.zeros(3), np.float64)


def classify(classifier: Trained, batch: SampleBatch, sequences: dict[str, np.ndarray]) -> dict[str, TypedFlight]:
    """Each flight's predicted drone type by a trained classifier variant."""
    assert isinstance(classifier.model, TypeClassifier)
    params = classifier_params(classifier.record)
    ids = classifier.record.class_ids or {}
    results = classify_flights(classifier.model, batch, sequences, classifier_prior(classifier.record), params)
    return {name: TypedFlight(params.classes, r, int(ids.get(params.classes[r.flight.index], -1)))
            for name, r in results.items()}


def flight_class_ids(classifier: Trained, batch: SampleBatch, sequences: dict[str, np.ndarray]) -> dict[str, int]:
    """Each flight's predicted drone type, as the class id the recordings use (-1: not in the map)."""
    return {name: t.class_id for name, t in classify(classifier, batch, sequences).items()}


def _temporal_method(name: str, model: TemporalNet, record: ModelRecord, batch: SampleBatch,
                     sequences: dict[str, np.ndarray]) -> Method:
    """A sequence model over each whole flight."""
    n = len(batch)
    pos, vel = np.zeros((n, 3)), np.zeros((n, 3))
    prior = np.asarray(record.prior_m if record.prior_m is not None else np.zeros(3), np.float64)
    for rows in sequences.values():
        pos[rows], vel[rows] = predict_flight(model, batch, flight_inputs(batch, rows, prior, model.temporal))
    form = "bidirectional GRU over the offline smoother's track" if model.temporal.bidirectional else \
        "forward GRU over the causal filter's track"
    return Method(f"{name}:gru", Kind.learned, not model.temporal.bidirectional, VelocitySource.state,
                  f"learned temporal model {name}: {form}", pos, vel)
