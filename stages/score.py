"""score stage: every estimator on the test flights, with the sanity predictors and the
classical baseline, scored by `pipeline.evaluate`.

Loads the shards and the trained variants, calls the evaluation, and writes the metrics
JSON (the contract DVC reads), the Markdown report, per-sample predictions, PNG plots and
the UG2+ submission CSV.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline import typed
from pipeline.config import Modalities, ScoreParams
from pipeline.dataset import SampleBatch, sequences_of, truth_mean
from pipeline.errors import InputError
from pipeline.evaluate import (
    Kind,
    Method,
    PerFrame,
    Post,
    VelocitySource,
    baseline_methods,
    per_frame_forms,
    sanity_methods,
    score,
    smoother_methods,
)
from pipeline.model import has_evidence
from pipeline.records import ModelRecord, ScoreSummary, VariantInfo
from pipeline.schema import ERROR_PLOT, PLOTS_DIR, PREDICTIONS_FILE, SUBMISSION_FILE, TRAJECTORY_PLOT
from pipeline.temporal import TemporalNet, flight_inputs, predict_flight
from pipeline.train import predict_distribution
from stages import plots
from stages.formats.atomic import write_bytes_atomic, write_json
from stages.formats.models import is_model_dir, load_model
from stages.formats.predictions import write_predictions, write_submission
from stages.formats.shards import ground_truth, load_split
from stages.report import render_report


def run(params: ScoreParams, shards_dir: Path, models_dir: Path, out_dir: Path, *, metrics_path: Path | None = None,
        report_path: Path | None = None, plots_dir: Path | None = None) -> ScoreSummary:
    variants = sorted(p.name for p in models_dir.iterdir() if is_model_dir(p)) if models_dir.is_dir() else []
    if params.main not in variants:
        raise InputError(f"{models_dir}: no trained model {params.main!r} (found {variants}); run `mmaud-pipe train`")
    batch = load_split(shards_dir, params.split)
    prior = truth_mean(*ground_truth(shards_dir, params.prior_split))
    sequences = sequences_of(batch)
    main_modalities = Modalities.fusion
    methods: list[Method] = []
    learned: list[Method] = []
    infos = {}
    for name in variants:
        model, record = load_model(models_dir / name)
        infos[name] = VariantInfo(model=record.model, loss=str(record.train["loss"]),
                                  epochs_trained=int(record.train["epochs"]), best_epoch=record.best_epoch)
        if isinstance(model, TemporalNet):
            learned.append(_temporal_method(name, model, record, batch, sequences))
            continue
        if name == params.main:
            main_modalities = model.config.modalities
        known = has_evidence(batch.lidar_mask, batch.radar_mask, model.config.modalities).numpy()
        what = f"fusion network {name} ({model.config.modalities.value}, {infos[name].loss}), per frame"
        mean, std = predict_distribution(model, batch)
        est = PerFrame(name, Kind.learned, what, mean.astype(np.float64), known)
        learned += per_frame_forms(est, batch, sequences, prior, params)
        if name == params.main or std is not None:  # the smoothers: for the main variant and uncertainty heads
            learned += smoother_methods(name, Kind.learned, what + (" with its predicted std" if std is not None
                                                                    else ""), batch, sequences, prior, params, est, std)
    methods += sanity_methods(batch, sequences, prior, main_modalities, params)
    methods += baseline_methods(batch, sequences, prior, params)
    methods += smoother_methods("candidates", Kind.baseline, "classical: LiDAR clusters, Avia median and radar points "
                                "(Doppler, repeat age) as candidates, no network", batch, sequences, prior, params)
    methods += learned
    scores = score(batch, methods, sequences, params)
    summary = ScoreSummary(split=params.split, main=params.main, test_sequences=list(sequences),
                           bootstrap=typed.plain(params.bootstrap), coverage=scores.coverage, methods=scores.methods,
                           per_sequence=scores.per_sequence, verdict=scores.verdict, variants=infos)
    out_dir.mkdir(parents=True, exist_ok=True)
    by_name = {m.name: m for m in methods}
    write_predictions(out_dir / PREDICTIONS_FILE, batch, {m.name: (m.position_m, m.velocity_mps) for m in methods})
    write_submission(out_dir / SUBMISSION_FILE, batch, by_name[f"{params.main}:{Post.both.value}"].position_m,
                     sequences)
    if metrics_path:
        write_json(metrics_path, summary)
    if report_path:
        write_bytes_atomic(report_path, render_report(summary).encode())
    _plots(batch, sequences, by_name, summary, plots_dir or out_dir / PLOTS_DIR)
    return summary


def _temporal_method(name: str, model: TemporalNet, record: ModelRecord, batch: SampleBatch,
                     sequences: dict[str, np.ndarray]) -> Method:
    """A sequence model over each whole test flight."""
    n = len(batch)
    pos, vel = np.zeros((n, 3)), np.zeros((n, 3))
    prior = np.asarray(record.prior_m if record.prior_m is not None else np.zeros(3), np.float64)
    for rows in sequences.values():
        pos[rows], vel[rows] = predict_flight(model, batch, flight_inputs(batch, rows, prior, model.temporal))
    form = "bidirectional GRU over the offline smoother's track" if model.temporal.bidirectional else \
        "forward GRU over the causal filter's track"
    return Method(f"{name}:gru", Kind.learned, not model.temporal.bidirectional, VelocitySource.state,
                  f"learned temporal model {name}: {form}", pos, vel)


def _plots(batch, sequences: dict[str, np.ndarray], methods: dict[str, Method], summary: ScoreSummary,
           plot_dir: Path) -> None:
    """Per flight: trajectories of the truth and a few methods, and their errors over time."""
    shown = [summary.verdict.best_sanity_position, "kalman:rts", f"{summary.main}:{Post.both.value}",
             f"{summary.main}:causal"]
    truth = batch.target.numpy().astype(np.float64)
    valid = batch.gt_valid.numpy()
    for name, idx in sequences.items():
        t_s = (batch.stamp_ns[idx] - batch.stamp_ns[idx][0]) / 1e9
        tracks = {m: methods[m].position_m[idx] for m in dict.fromkeys(shown) if m in methods}
        write_bytes_atomic(plot_dir / TRAJECTORY_PLOT.format(sequence=name),
                           plots.trajectories(t_s, truth[idx], valid[idx], tracks, name))
        errors = {m: np.linalg.norm(p - truth[idx], axis=1) for m, p in tracks.items()}
        write_bytes_atomic(plot_dir / ERROR_PLOT.format(sequence=name),
                           plots.errors_over_time(t_s, valid[idx], errors, f"{name}: 3-D position error"))
