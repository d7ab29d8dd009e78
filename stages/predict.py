"""predict stage: trained estimators on new recordings (with or without ground truth).

Per flight a trajectory Parquet (position, velocity, evidence flags, predicted drone type),
the UG2+ submission CSV (positions at the frame stamps, or at the stamps a query file lists:
linear between the frames around each stamp, so a causal method's answer there looks ahead
by at most one frame; outside a flight its end estimate is held) and trajectory plots. The
estimator is built by the same code `score` uses, so a flight gets the same trajectory here
as there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.config import PredictParams, ScoreParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import ConfigError, InputError
from pipeline.evaluation.builders import training_prior, trajectory_methods
from pipeline.evaluation.methods import MethodName
from pipeline.learning.classify import TypeClassifier
from pipeline.learning.variant import TrainedVariant, TypedFlight, classify
from pipeline.records import PredictedFlight, PredictSummary
from pipeline.schema import PLOTS_DIR, SUBMISSION_FILE, TRAJECTORY_PLOT
from stages.formats.atomic import disk_full_as_error, output_lock, write_bytes_atomic
from stages.formats.models import load_variants
from stages.formats.predictions import read_query_stamps, write_submission_rows
from stages.formats.shards import load_all, load_split
from stages.formats.trajectories import trajectory_file, write_trajectory
from stages.formats.tum import TUM_SUFFIX, write_tum
from stages.render import plots


def run(params: PredictParams, estimators: ScoreParams, shards_dir: Path, models_dir: Path, out_dir: Path, *,
        stamps_file: Path | None = None) -> PredictSummary:
    """Holds `out_dir` for the whole run: a second run into it is a BusyError."""
    with output_lock(out_dir, "predict"), disk_full_as_error(out_dir):
        return _run(params, estimators, shards_dir, models_dir, out_dir, stamps_file)


def _run(params: PredictParams, estimators: ScoreParams, shards_dir: Path, models_dir: Path, out_dir: Path,
         stamps_file: Path | None) -> PredictSummary:
    variants = load_variants(models_dir)
    batch = load_split(shards_dir, params.split) if params.split else load_all(shards_dir)
    sequences = sequences_of(batch)
    prior = training_prior(variants, estimators.main)
    (method,) = trajectory_methods(batch, sequences, prior, variants, estimators,
                                   wanted=MethodName.parse(params.method))
    method_name = str(method.name)
    types = _types(params, variants, batch, sequences)
    queries = read_query_stamps(stamps_file) if stamps_file is not None else None
    if queries is not None and (unknown := sorted(set(queries) - set(sequences))):
        raise InputError(f"{stamps_file}: sequence {unknown[0]!r} is not in {shards_dir} (it holds "
                         f"{', '.join(sequences)})")
    rows: list[tuple[str, int, np.ndarray, int]] = []
    flights = {}
    for name, idx in sequences.items():
        stamps = batch.stamp_ns[idx]
        typed_flight = types.get(name)
        write_trajectory(trajectory_file(out_dir, name), name, method_name, stamps, method.position_m[idx],
                         method.velocity_mps[idx], batch.lidar_mask[idx].any(1).numpy(),
                         batch.radar_mask[idx].any(1).numpy(), typed_flight.drone_type if typed_flight else None,
                         typed_flight.frame_types() if typed_flight else None,
                         typed_flight.result.frame_probabilities.max(axis=1) if typed_flight else None)
        write_tum(trajectory_file(out_dir, name).with_suffix(TUM_SUFFIX), stamps, method.position_m[idx])
        if queries is None or name in queries:
            at = queries[name] if queries is not None else stamps
            position = np.stack([np.interp(at, stamps, method.position_m[idx][:, a]) for a in range(3)], axis=1)
            class_id = typed_flight.class_id if typed_flight else -1
            rows += [(name, int(t), p, class_id) for t, p in zip(at, position, strict=True)]
        t_s = (stamps - stamps[0]) / 1e9
        write_bytes_atomic(out_dir / PLOTS_DIR / TRAJECTORY_PLOT.format(sequence=name),
                           plots.trajectories(t_s, np.zeros((len(idx), 3)), np.zeros(len(idx), bool),
                                              {method_name: method.position_m[idx]}, name))
        flights[name] = PredictedFlight(frames=len(idx), drone_type=typed_flight.drone_type if typed_flight else None,
                                        confidence=typed_flight.result.flight.confidence if typed_flight else None)
    write_submission_rows(out_dir / SUBMISSION_FILE, rows)
    return PredictSummary(method=method_name, classifier=params.classifier, flights=flights)


def _types(params: PredictParams, variants: list[TrainedVariant], batch: SampleBatch, sequences: dict[str, np.ndarray]
           ) -> dict[str, TypedFlight]:
    """Each flight's predicted drone type (none without a classifier)."""
    if params.classifier is None:
        return {}
    found = [v for v in variants if v.name == params.classifier]
    if not found or not isinstance(found[0].model, TypeClassifier):
        raise ConfigError(f"params predict.classifier: no trained classifier {params.classifier!r} among "
                          f"{[v.name for v in variants]}; train it (`mmaud-pipe train --variant drone_type`) or "
                          "set predict.classifier: null")
    return classify(found[0], batch, sequences)
