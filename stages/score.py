"""score stage: the test split through every trained variant and the Kalman baseline.

Writes predictions, `metrics` JSON, a Markdown report laid out like the paper's Tables 2
and 3, PNG plots, and the UG2+ submission CSV.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.dataset import SampleBatch
from pipeline.errors import ConfigError, InputError
from pipeline.metrics import summarize, trajectory_errors
from pipeline.tracking import KalmanParams, fill_gaps, fix_outliers, kalman_track, moving_average
from pipeline.train import predict
from stages import plots
from stages.io.atomic import atomic_path, write_bytes_atomic
from stages.io.shards import load_split
from stages.train import CONFIG, load_model

POST = ("none", "smoothing", "outlier_fix", "both")


@dataclass(frozen=True)
class ScoreParams:
    main: str = "fusion_paper"
    split: str = "test"
    outlier_jump_m: float = 2.0
    smoothing_window: int = 5
    kalman: KalmanParams = field(default_factory=KalmanParams)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ScoreParams:
        values = dict(values)
        if "kalman" in values:
            values["kalman"] = KalmanParams(**values["kalman"])
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"params score: unknown keys {sorted(unknown)}")
        return cls(**values)


def post_process(positions: np.ndarray, params: ScoreParams) -> dict[str, np.ndarray]:
    fixed, _ = fix_outliers(positions, params.outlier_jump_m)
    return {"none": positions, "smoothing": moving_average(positions, params.smoothing_window),
            "outlier_fix": fixed, "both": moving_average(fixed, params.smoothing_window)}


def _sequences(batch: SampleBatch) -> dict[str, np.ndarray]:
    """Sample indices of each sequence, in time order."""
    out = {}
    for name in sorted(set(batch.sequence.tolist())):
        idx = np.flatnonzero(batch.sequence == name)
        out[name] = idx[np.argsort(batch.stamp_ns[idx], kind="stable")]
    return out


def baseline_candidates(batch: SampleBatch, idx: np.ndarray) -> list[np.ndarray]:
    """LiDAR only: kept Mid-360 cluster centroids (most drone-like first), else the Avia points' mean."""
    out = []
    for i in idx:
        n = int(batch.cluster_count[i])
        cands = batch.clusters[i, :n, :3].numpy().astype(np.float64)
        if n == 0 and bool(batch.lidar_mask[i].any()):
            cands = batch.lidar[i][batch.lidar_mask[i]].numpy().mean(axis=0, keepdims=True).astype(np.float64)
        out.append(cands)
    return out


def run(shards_dir: Path, models_dir: Path, out_dir: Path, params: ScoreParams, *, metrics_path: Path | None = None,
        report_path: Path | None = None, plots_dir: Path | None = None) -> dict[str, Any]:
    variants = sorted(p.name for p in models_dir.iterdir() if (p / CONFIG).exists()) if models_dir.is_dir() else []
    if params.main not in variants:
        raise InputError(f"{models_dir}: no trained model {params.main!r} (found {variants}); run `mmaud-pipe train`")
    batch = load_split(shards_dir, params.split)
    sequences = _sequences(batch)
    truth = batch.target.numpy().astype(np.float64)
    valid = batch.gt_valid.numpy()
    has_points = (batch.lidar_mask.any(1) | batch.radar_mask.any(1)).numpy()
    tracks: dict[str, dict[str, np.ndarray]] = {}  # method -> post -> (N, 3) in batch order
    configs = {}
    for name in variants:
        model, config = load_model(models_dir / name)
        configs[name] = config
        raw = predict(model, batch).astype(np.float64)
        per_post = {p: np.full_like(raw, np.nan) for p in POST}
        for idx in sequences.values():
            filled = fill_gaps(batch.stamp_ns[idx], raw[idx], has_points[idx])
            for post, pos in post_process(filled, params).items():
                per_post[post][idx] = pos
        tracks[name] = per_post
    baseline = {"none": np.full((len(batch), 3), np.nan)}  # the baseline has no post-processing variants
    baseline_ready = np.zeros(len(batch), bool)
    for idx in sequences.values():
        pos, ready = kalman_track(batch.stamp_ns[idx], baseline_candidates(batch, idx), params.kalman)
        baseline["none"][idx] = fill_gaps(batch.stamp_ns[idx], np.nan_to_num(pos), ready)
        baseline_ready[idx] = ready
    tracks["kalman_baseline"] = baseline

    def metrics_of(pos: np.ndarray) -> dict[str, Any]:
        """Per sequence and pooled (velocities never across sequence boundaries)."""
        errors = {s: trajectory_errors(batch.stamp_ns[idx], pos[idx], batch.gt_stamp_ns[idx], truth[idx],
                                       valid[idx] & np.isfinite(pos[idx]).all(1)) for s, idx in sequences.items()}
        pooled = summarize(np.concatenate([e[0] for e in errors.values()]),
                           np.concatenate([e[1] for e in errors.values()]))
        return {"overall": pooled, "per_sequence": {s: summarize(*e) for s, e in errors.items()}}

    results = {method: {post: metrics_of(pos) for post, pos in posts.items()} for method, posts in tracks.items()}
    coverage = {"samples": len(batch), "with_ground_truth": int(valid.sum()),
                "with_points": int(has_points.sum()),
                "positions_from_track_fill": int((~has_points).sum()),
                "baseline_initialised": int(baseline_ready.sum())}
    summary = {"split": params.split, "main": params.main, "coverage": coverage,
               "results": {m: {p: r["overall"] for p, r in posts.items()} for m, posts in results.items()},
               "per_sequence": {m: {p: r["per_sequence"] for p, r in posts.items()} for m, posts in results.items()},
               "variants": {n: {"model": c["model"], "loss": c["train"]["loss"]} for n, c in configs.items()}}
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_predictions(out_dir / "predictions.parquet", batch, tracks)
    _write_submission(out_dir / "mmaud_results.csv", batch, tracks[params.main]["both"], sequences)
    if metrics_path:
        write_bytes_atomic(metrics_path, (json.dumps(summary, indent=2, sort_keys=True) + "\n").encode())
    if report_path:
        write_bytes_atomic(report_path, render_report(summary).encode())
    plot_dir = plots_dir or out_dir / "plots"
    for name, idx in sequences.items():
        t_s = (batch.stamp_ns[idx] - batch.stamp_ns[idx][0]) / 1e9
        shown = {"Kalman baseline": baseline["none"][idx], f"{params.main} (outlier fix + smoothing)":
                 tracks[params.main]["both"][idx], f"{params.main} (raw)": tracks[params.main]["none"][idx]}
        plots.trajectories(t_s, truth[idx], valid[idx], shown, name, plot_dir / f"{name}-trajectory.png")
        errors = {k: np.linalg.norm(v - truth[idx], axis=1) for k, v in shown.items()}
        plots.errors_over_time(t_s, valid[idx], errors, f"{name}: error over time", plot_dir / f"{name}-error.png")
    return summary


def _write_predictions(path: Path, batch: SampleBatch, tracks: dict[str, dict[str, np.ndarray]]) -> None:
    cols: dict[str, Any] = {"sequence": pa.array(batch.sequence.tolist(), pa.string()),
                            "stamp_ns": pa.array(batch.stamp_ns, pa.int64()),
                            "gt_valid": pa.array(batch.gt_valid.numpy())}
    for a, axis in enumerate("xyz"):
        cols[f"gt_{axis}_m"] = pa.array(batch.target[:, a].numpy().astype(np.float64))
    for method, posts in tracks.items():
        for post, pos in posts.items():
            for a, axis in enumerate("xyz"):
                cols[f"{method}.{post}.{axis}_m"] = pa.array(pos[:, a])
    with atomic_path(path) as tmp:
        pq.write_table(pa.table(cols), tmp, compression="zstd")


def _write_submission(path: Path, batch: SampleBatch, positions: np.ndarray, sequences: dict[str, np.ndarray]) -> None:
    """UG2+ format. Classification is the class id the recording carries; mmaud-pipe does not classify."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["Sequence", "Timestamp", "Position", "Classification"])
    for name, idx in sequences.items():
        for i in idx:
            sec, nsec = divmod(int(batch.stamp_ns[i]), 1_000_000_000)
            x, y, z = positions[i]
            writer.writerow([name, f"{sec}.{nsec // 1000:06d}", f"({x:.4f},{y:.4f},{z:.4f})", int(batch.class_id[i])])
    write_bytes_atomic(path, buf.getvalue().encode())


def _row(name: str, r: dict[str, float]) -> str:
    return f"| {name} | {r['position_rmse_m']:.2f} | {r['velocity_rmse_mps']:.2f} | {r['pose_mse_m2']:.2f} |"


def render_report(summary: dict[str, Any]) -> str:
    res, main = summary["results"], summary["main"]
    head = "| method | position RMSE (m) | velocity RMSE (m/s) | pose MSE (m²) |\n|---|---|---|---|"
    lines = [f"# Scores on the {summary['split']} split", "",
             f"Coverage: {json.dumps(summary['coverage'])}", "",
             "## Table 2: baseline vs fusion", "", head,
             _row("LiDAR-only Kalman baseline", res["kalman_baseline"]["none"]),
             _row(f"fusion ({main}), outlier fix + smoothing", res[main]["both"]), "",
             "## Table 3: loss and post-processing", "", head]
    if "fusion_rmse" in res:
        lines.append(_row("RMSE loss, no post-processing", res["fusion_rmse"]["none"]))
    labels = {"none": "Smooth L1, no post-processing", "smoothing": "+ smoothing", "outlier_fix": "+ outlier fix",
              "both": "+ outlier fix and smoothing"}
    lines += [_row(labels[p], res[main][p]) for p in POST]
    lines += ["", "## Cross-attention: paper form (one key, softmax = 1) vs per-point tokens", "", head]
    for name in ("fusion_paper", "fusion_token"):
        if name in res:
            lines += [_row(f"{name}, raw", res[name]["none"]), _row(f"{name}, both", res[name]["both"])]
    lines += ["", "## Modalities", "", head]
    for name in ("lidar_only", "radar_only", main):
        if name in res:
            lines += [_row(f"{name}, raw", res[name]["none"]), _row(f"{name}, both", res[name]["both"])]
    return "\n".join(lines) + "\n"
