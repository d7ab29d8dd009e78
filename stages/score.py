"""score stage: every estimator on the test flights, with the sanity predictors and the
classical baseline (`pipeline.evaluation.builders`) and the oracle association (which reads the
truth: `oracle.oracle_methods`), scored by `pipeline.evaluation.scoring`.

Loads the shards and the trained variants, calls the evaluation, and writes the metrics
JSON (the contract DVC reads), the Markdown report, per-sample predictions, PNG plots and
the UG2+ submission CSV.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline import mapping
from pipeline.cluster.background import unmapped_frames
from pipeline.config import BackgroundParams, ScoreParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import InputError
from pipeline.evaluation.builders import training_prior, trajectory_methods
from pipeline.evaluation.classification import classifier_test_flights, frames_lidar_saw, score_classification
from pipeline.evaluation.live import live_methods, live_test_frames
from pipeline.evaluation.methods import Form, Method, MethodName, VariantName
from pipeline.evaluation.metrics import gospa_settings
from pipeline.evaluation.oracle import live_oracle_methods, oracle_methods
from pipeline.evaluation.scoring import WorldTruth, exact_truth_m, recorded_truth_m, score
from pipeline.evaluation.tables import plotted_methods, report_tables
from pipeline.learning.classify import TypeClassifier, flight_drones
from pipeline.learning.variant import TrainedVariant, classifier_params, classify
from pipeline.records import ClassificationScores, ScoreSummary, VariantInfo
from pipeline.schema import ERROR_PLOT, PLOTS_DIR, PREDICTIONS_FILE, SUBMISSION_FILE, TRAJECTORY_PLOT
from stages.formats.atomic import disk_full_as_error, output_lock, write_bytes_atomic, write_json
from stages.formats.models import load_variants
from stages.formats.predictions import write_predictions, write_submission
from stages.formats.shards import concat_splits, load_all_splits, load_split, read_manifest, split_of_batches
from stages.formats.tum import TRUTH_NAME, method_file, write_tum
from stages.formats.world_truth import read_world_truth, truth_at_frames, truth_file
from stages.render import plots
from stages.render.score_markdown import render_score_markdown


def run(params: ScoreParams, shards_dir: Path, models_dir: Path, out_dir: Path, *, metrics_path: Path | None = None,
        report_path: Path | None = None, plots_dir: Path | None = None, world_truth_dir: Path | None = None,
        tum_dir: Path | None = None, live_shards_dir: Path | None = None) -> ScoreSummary:
    """Holds `out_dir` for the whole run: a second run into it is a BusyError. With
    `world_truth_dir` (synthetic recordings: what `synth` wrote beside them) every method is also
    scored on every frame of every test flight; with `tum_dir` every method's track and the
    recorded truth of every test flight are written as TUM files (for evo); with
    `live_shards_dir` (the same test flights clustered with `cluster --causal`) the causal
    trackers over them are scored too, as `<estimator>:live` (`pipeline.evaluation.live`)."""
    with output_lock(out_dir, "score"), disk_full_as_error(out_dir):
        return _run(params, shards_dir, models_dir, out_dir, metrics_path=metrics_path, report_path=report_path,
                    plots_dir=plots_dir, world_truth_dir=world_truth_dir, tum_dir=tum_dir,
                    live_shards_dir=live_shards_dir)


def _world_truth(world_truth_dir: Path | None, batch: SampleBatch, sequences: dict[str, np.ndarray]
                 ) -> tuple[dict[str, WorldTruth] | None, int | None]:
    """The world's truth at every frame of each test flight, and the world's seed; (None, None)
    when there is no such truth (a real recording) or it does not cover every test flight."""
    if world_truth_dir is None:
        return None, None
    missing = [s for s in sequences if not truth_file(world_truth_dir, s).exists()]
    if missing:
        raise InputError(f"{world_truth_dir}: no world truth for test flight {missing[0]}; write it with "
                         "`mmaud-pipe synth --truth-dir` or leave --world-truth out (real recordings have none)")
    out, seeds = {}, set()
    for name, idx in sequences.items():
        truth = read_world_truth(truth_file(world_truth_dir, name))
        out[name] = WorldTruth(*truth_at_frames(truth, batch.stamp_ns[idx]))
        seeds.add(truth.seed)
    return out, (seeds.pop() if len(seeds) == 1 else None)


def _run(params: ScoreParams, shards_dir: Path, models_dir: Path, out_dir: Path, *, metrics_path: Path | None,
         report_path: Path | None, plots_dir: Path | None, world_truth_dir: Path | None,
         tum_dir: Path | None, live_shards_dir: Path | None) -> ScoreSummary:
    variants = load_variants(models_dir)
    if params.main not in [v.name for v in variants]:
        raise InputError(f"{models_dir}: no trained model {params.main!r} (found {[v.name for v in variants]}); "
                         "run `mmaud-pipe train`")
    splits = load_all_splits(shards_dir)  # every shard read once: the test split and the classifier's flights
    batch = split_of_batches(splits, params.split, shards_dir)
    prior = training_prior(variants, params.main)
    sequences = sequences_of(batch)
    world, world_seed = _world_truth(world_truth_dir, batch, sequences)
    methods = trajectory_methods(batch, sequences, prior, variants, params)
    truth = exact_truth_m(batch, sequences, world)
    methods += oracle_methods(batch, sequences, prior, params, truth)
    if live_shards_dir is not None:
        live, map_frames = _causal_test_split(live_shards_dir, params.split)
        live = live_test_frames(live, batch, map_frames)
        methods += live_methods(live, prior, params)
        methods += live_oracle_methods(live, prior, params, truth)
    clusters_causal = bool(read_manifest(shards_dir).params.get("causal", False))
    scores = score(batch, methods, sequences, params, world, clusters_causal)
    seeds = ({"world": world_seed} if world_seed is not None else {}) | {
        v.name: int(v.record.train["seed"]) for v in variants}
    infos = {v.name: VariantInfo(model=v.record.model, loss=str(v.record.train["loss"]),
                                 epochs_trained=int(v.record.train["epochs"]), best_epoch=v.record.best_epoch)
             for v in variants}
    classifier = next((v for v in variants if isinstance(v.model, TypeClassifier)), None)
    classification, classes = None, {s: -1 for s in sequences}
    if classifier is not None:
        classification, classes = _classification(classifier, concat_splits(splits), sequences, params)
    summary = ScoreSummary(split=params.split, main=params.main, test_sequences=list(sequences), seeds=seeds,
                           bootstrap=mapping.plain(params.bootstrap), gospa=gospa_settings(params.gospa_cutoff_m),
                           coverage=scores.coverage, methods=scores.methods,
                           per_sequence=scores.per_sequence, pools=scores.pools, verdict=scores.verdict, variants=infos,
                           classification=classification)
    out_dir.mkdir(parents=True, exist_ok=True)
    by_name = {str(m.name): m for m in methods}
    write_predictions(out_dir / PREDICTIONS_FILE, batch,
                      {str(m.name): (m.position_m, m.velocity_mps, m.position_std_m) for m in methods})
    submitted = MethodName(VariantName(params.main), Form.outlier_fix_and_smoothing)
    write_submission(out_dir / SUBMISSION_FILE, batch, by_name[str(submitted)].position_m, sequences, classes)
    if tum_dir is not None:
        _write_tum(tum_dir, batch, sequences, methods)
    if metrics_path:
        write_json(metrics_path, summary)
    if report_path:
        write_bytes_atomic(report_path, markdown_text(summary, params).encode())
    _plots(batch, sequences, by_name, summary, plots_dir or out_dir / PLOTS_DIR)
    return summary


def _causal_test_split(live_shards_dir: Path, split: str) -> tuple[SampleBatch, int]:
    """The test split of shards clustered causally, and the frames at each flight's start that
    their clustering had no background map for (`background.unmapped_frames`: the first); an
    InputError when they were not clustered causally."""
    clustered = read_manifest(live_shards_dir).params
    if not clustered.get("causal", False):
        raise InputError(f"{live_shards_dir}: these shards were not clustered causally; write them with "
                         "`mmaud-pipe cluster --causal --split test --filter <shards>/filter`")
    background = mapping.build(BackgroundParams, clustered.get("background"), f"{live_shards_dir} params.background",
                               InputError)
    return load_split(live_shards_dir, split), unmapped_frames(background)


def _write_tum(tum_dir: Path, batch: SampleBatch, sequences: dict[str, np.ndarray], methods: list[Method]) -> None:
    """Per test flight: the recorded truth (its frames with ground truth: what score's position
    RMSE is over) and every method's track at every frame."""
    truth = recorded_truth_m(batch)
    for name, idx in sequences.items():
        write_tum(method_file(tum_dir, name, TRUTH_NAME), batch.stamp_ns[idx], truth[idx])
        for m in methods:
            write_tum(method_file(tum_dir, name, str(m.name)), batch.stamp_ns[idx], m.position_m[idx])


def markdown_text(summary: ScoreSummary, params: ScoreParams) -> str:
    """metrics/score.md of `summary`."""
    return render_score_markdown(summary, report_tables(summary, params))


def _classification(classifier: TrainedVariant, everything: SampleBatch, trajectory_flights: dict[str, np.ndarray],
                    params: ScoreParams) -> tuple[ClassificationScores, dict[str, int]]:
    """The classifier scored on its held-out flights (or `params.classifier_flights`) in any split,
    and the class id it predicts for each trajectory test flight (the submission's column: never
    the label); each flight classified once."""
    own = classifier_params(classifier.record)
    flights = own if params.classifier_flights is None else replace(own, test_flights=params.classifier_flights)
    scored = classifier_test_flights(everything, flights)
    rows = sequences_of(everything)
    typed_flights = classify(classifier, everything, {**scored, **{s: rows[s] for s in trajectory_flights}})
    scores = score_classification({n: typed_flights[n].result for n in scored}, flight_drones(everything), flights,
                                  params.bootstrap, {n: frames_lidar_saw(everything, r) for n, r in scored.items()},
                                  classifier.record.calibration, own.train_flights)
    return scores, {s: typed_flights[s].class_id for s in trajectory_flights}


def _plots(batch: SampleBatch, sequences: dict[str, np.ndarray], methods: dict[str, Method], summary: ScoreSummary,
           plot_dir: Path) -> None:
    """Per flight: the truth and the plotted methods (`plotted_methods`); their errors over time."""
    shown = plotted_methods(summary)
    truth = batch.gt_position_m.numpy().astype(np.float64)
    valid = batch.gt_valid.numpy()
    for name, idx in sequences.items():
        t_s = (batch.stamp_ns[idx] - batch.stamp_ns[idx][0]) / 1e9
        tracks = {m: methods[m].position_m[idx] for m in shown if m in methods}
        write_bytes_atomic(plot_dir / TRAJECTORY_PLOT.format(sequence=name),
                           plots.trajectories(t_s, truth[idx], valid[idx], tracks, name))
        errors = {m: np.linalg.norm(p - truth[idx], axis=1) for m, p in tracks.items()}
        write_bytes_atomic(plot_dir / ERROR_PLOT.format(sequence=name),
                           plots.errors_over_time(t_s, valid[idx], errors, f"{name}: 3-D position error"))
