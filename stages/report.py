"""metrics/score.md: the score summary laid out like the paper's Tables 2 and 3."""

from __future__ import annotations

import json

from pipeline import typed
from pipeline.evaluate import BASELINE, Post
from pipeline.records import ScoreSummary, TrajectoryMetrics


def _row(name: str, r: TrajectoryMetrics) -> str:
    return f"| {name} | {r.position_rmse_m:.2f} | {r.velocity_rmse_mps:.2f} | {r.pose_mse_m2:.2f} |"


def render_report(summary: ScoreSummary) -> str:
    res, main = summary.results, summary.main
    head = "| method | position RMSE (m) | velocity RMSE (m/s) | pose MSE (m²) |\n|---|---|---|---|"
    lines = [f"# Scores on the {summary.split} split", "",
             f"Coverage: {json.dumps(typed.plain(summary.coverage))}", "",
             "## Table 2: baseline vs fusion", "", head,
             _row("LiDAR-only Kalman baseline", res[BASELINE][Post.none]),
             _row(f"fusion ({main}), outlier fix + smoothing", res[main][Post.both]), "",
             "## Table 3: loss and post-processing", "", head]
    if "fusion_rmse" in res:
        lines.append(_row("RMSE loss, no post-processing", res["fusion_rmse"][Post.none]))
    labels = {Post.none: "Smooth L1, no post-processing", Post.smoothing: "+ smoothing",
              Post.outlier_fix: "+ outlier fix", Post.both: "+ outlier fix and smoothing"}
    lines += [_row(labels[p], res[main][p]) for p in Post]
    lines += ["", "## Cross-attention: paper form (one key, softmax = 1) vs per-point tokens", "", head]
    for name in ("fusion_paper", "fusion_token"):
        if name in res:
            lines += [_row(f"{name}, raw", res[name][Post.none]), _row(f"{name}, both", res[name][Post.both])]
    lines += ["", "## Modalities", "", head]
    for name in ("lidar_only", "radar_only", main):
        if name in res:
            lines += [_row(f"{name}, raw", res[name][Post.none]), _row(f"{name}, both", res[name][Post.both])]
    return "\n".join(lines) + "\n"
