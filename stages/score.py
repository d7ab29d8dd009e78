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
from pipeline.errors import InputError
from pipeline.evaluate import (
    Kind,
    Method,
    PerFrame,
    Post,
    baseline_methods,
    per_frame_forms,
    sanity_methods,
    score,
    sequences_of,
    training_prior,
)
from pipeline.model import has_evidence
from pipeline.records import ScoreSummary, VariantInfo
from pipeline.schema import ERROR_PLOT, PLOTS_DIR, PREDICTIONS_FILE, SUBMISSION_FILE, TRAJECTORY_PLOT
from pipeline.train import predict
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
    prior = training_prior(*ground_truth(shards_dir, params.prior_split))
    sequences = sequences_of(batch)
    estimators, infos, modalities = [], {}, {}
    for name in variants:
        model, record = load_model(models_dir / name)
        modalities[name] = model.config.modalities
        infos[name] = VariantInfo(model=record.model, loss=str(record.train["loss"]),
                                  epochs_trained=int(record.train["epochs"]), best_epoch=record.best_epoch)
        known = has_evidence(batch.lidar_mask, batch.radar_mask, model.config.modalities).numpy()
        what = f"fusion network {name} ({model.config.modalities.value}, {infos[name].loss}), per frame"
        estimators.append(PerFrame(name, Kind.learned, what, predict(model, batch).astype(np.float64), known))
    methods: list[Method] = sanity_methods(batch, sequences, prior, modalities.get(params.main, Modalities.fusion),
                                           params)
    methods += baseline_methods(batch, sequences, prior, params)
    for est in estimators:
        methods += per_frame_forms(est, batch, sequences, prior, params)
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
