"""score stage: the test split through every trained variant and the Kalman baseline.

Loads the shards and models, calls `pipeline.evaluate`, and writes predictions, the
metrics JSON, the Markdown report, PNG plots and the UG2+ submission CSV.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.config import ScoreParams
from pipeline.errors import InputError
from pipeline.evaluate import BASELINE, Post, evaluate
from pipeline.records import ScoreSummary, VariantInfo
from pipeline.schema import ERROR_PLOT, PLOTS_DIR, PREDICTIONS_FILE, SUBMISSION_FILE, TRAJECTORY_PLOT
from pipeline.train import predict
from stages import plots
from stages.formats.atomic import write_bytes_atomic, write_json
from stages.formats.models import is_model_dir, load_model
from stages.formats.predictions import write_predictions, write_submission
from stages.formats.shards import load_split
from stages.report import render_report


def run(params: ScoreParams, shards_dir: Path, models_dir: Path, out_dir: Path, *, metrics_path: Path | None = None,
        report_path: Path | None = None, plots_dir: Path | None = None) -> ScoreSummary:
    variants = sorted(p.name for p in models_dir.iterdir() if is_model_dir(p)) if models_dir.is_dir() else []
    if params.main not in variants:
        raise InputError(f"{models_dir}: no trained model {params.main!r} (found {variants}); run `mmaud-pipe train`")
    batch = load_split(shards_dir, params.split)
    raw, infos = {}, {}
    for name in variants:
        model, record = load_model(models_dir / name)
        infos[name] = VariantInfo(model=record.model, loss=str(record.train["loss"]))
        raw[name] = predict(model, batch).astype(np.float64)
    evaluation = evaluate(batch, raw, params)
    metrics = evaluation.metrics
    summary = ScoreSummary(
        split=params.split, main=params.main, coverage=evaluation.coverage,
        results={m: {p.value: r.overall for p, r in posts.items()} for m, posts in metrics.items()},
        per_sequence={m: {p.value: r.per_sequence for p, r in posts.items()} for m, posts in metrics.items()},
        variants=infos)
    out_dir.mkdir(parents=True, exist_ok=True)
    tracks = evaluation.tracks
    write_predictions(out_dir / PREDICTIONS_FILE, batch, {m: {p.value: v for p, v in posts.items()}
                                                          for m, posts in tracks.items()})
    write_submission(out_dir / SUBMISSION_FILE, batch, tracks[params.main][Post.both], evaluation.sequences)
    if metrics_path:
        write_json(metrics_path, summary)
    if report_path:
        write_bytes_atomic(report_path, render_report(summary).encode())
    plot_dir = plots_dir or out_dir / PLOTS_DIR
    truth = batch.target.numpy().astype(np.float64)
    valid = batch.gt_valid.numpy()
    for name, idx in evaluation.sequences.items():
        t_s = (batch.stamp_ns[idx] - batch.stamp_ns[idx][0]) / 1e9
        shown = {"Kalman baseline": tracks[BASELINE][Post.none][idx],
                 f"{params.main} (outlier fix + smoothing)": tracks[params.main][Post.both][idx],
                 f"{params.main} (raw)": tracks[params.main][Post.none][idx]}
        write_bytes_atomic(plot_dir / TRAJECTORY_PLOT.format(sequence=name),
                           plots.trajectories(t_s, truth[idx], valid[idx], shown, name))
        errors = {k: np.linalg.norm(v - truth[idx], axis=1) for k, v in shown.items()}
        write_bytes_atomic(plot_dir / ERROR_PLOT.format(sequence=name),
                           plots.errors_over_time(t_s, valid[idx], errors, f"{name}: error over time"))
    return summary
