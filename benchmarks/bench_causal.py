"""Live budget: ms per frame on one core for what a live system runs each frame.

(a) causal clustering (`cluster.causal`: the background map from past windows, refreshed once
per window, its share counted per frame; HDBSCAN on the frame's foreground; the LSTM filter on
every tracklet prefix ending at the frame) against the paper's offline path (one map of the whole
sequence, whole-block tracklet probabilities) on the same full-density Mid-360 frames, same run;
(b) the causal tracker over the candidates of the demo's test shards against the offline
smoother over the same frames (needs `dvc repro` first for data/shards);
(c) the learned association live: scoring each test frame's candidates one frame at a time
(batch 1) and the causal tracker weighted by the scores, against the classical causal tracker
over the same frames (needs data/models/association, trained on request);
(d) the multi-target tracker (`pipeline.tracking.multi_target.track_drone`: the causal pass, the
global association and the smoother over the chosen detections, an upper bound of the live pass
alone) against the one-track causal tracker over the same candidates, same run (needs data/shards).

    python -m benchmarks.bench_causal [--frames 200] [--shards data/shards] [--models data/models] [--parts a,b,d]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from benchmarks.bench_cluster import frames_full_density
from benchmarks.common import OUT, report
from pipeline.cluster.lstm_filter import ClusterLSTM
from pipeline.cluster.sequence import apply_cluster_filter, foreground_clusters, label_tracklets, static_background
from pipeline.config import ClusterParams, MultiTargetParams, SmootherParams
from pipeline.dataset import sequences_of, truth_mean
from pipeline.learning.variant import association_params
from pipeline.tracking.evidence import candidate_evidence, candidate_track
from pipeline.tracking.multi_target import track_drone
from stages.formats.shards import load_split


def _clustering_ms(frames: list[np.ndarray], params: ClusterParams) -> float:
    stamps = np.arange(len(frames), dtype=np.int64) * 100_000_000
    torch.manual_seed(0)
    model = ClusterLSTM(params.filter.hidden_size, params.filter.num_layers)  # the filter's shape; weights untrained
    start = time.perf_counter()
    static = static_background(frames, params)
    clusters = [c for _fg, c in foreground_clusters(frames, static, params)]
    seq = label_tracklets("s", None, stamps, clusters, np.zeros((len(frames), 3)), np.zeros(len(frames), bool), 0, 0,
                          0, params)
    apply_cluster_filter(model, [seq], {"s": "test"}, params)
    return (time.perf_counter() - start) / len(frames) * 1e3


def bench_clustering(n_frames: int) -> dict:
    frames, _ = frames_full_density(n_frames)
    _clustering_ms(frames[:20], ClusterParams())  # imports and first calls out of the timing
    offline = _clustering_ms(frames, ClusterParams())
    causal = _clustering_ms(frames, ClusterParams(causal=True))
    return {"frames": len(frames), "points_per_frame": int(np.mean([len(f) for f in frames])),
            "offline_ms_per_frame": round(offline, 2), "causal_ms_per_frame": round(causal, 2),
            "causal_over_offline": round(causal / offline, 2)}


def bench_tracker(shards: Path) -> dict:
    test, train = load_split(shards, "test"), load_split(shards, "train")
    prior = truth_mean(train.gt_position_m.numpy(), train.gt_valid.numpy())
    params = SmootherParams()
    flights = sequences_of(test)
    times = {}
    for causal in (False, True):
        start = time.perf_counter()
        for idx in flights.values():
            candidate_track(test, idx, prior, params, causal=causal)
        times[causal] = (time.perf_counter() - start) / len(test) * 1e3
    return {"frames": len(test), "flights": len(flights), "offline_smoother_ms_per_frame": round(times[False], 3),
            "causal_tracker_ms_per_frame": round(times[True], 3),
            "tracker_over_smoother": round(times[True] / times[False], 2)}


def bench_multi_target(shards: Path) -> dict:
    test, train = load_split(shards, "test"), load_split(shards, "train")
    prior = truth_mean(train.gt_position_m.numpy(), train.gt_valid.numpy())
    smoother, multi = SmootherParams(), MultiTargetParams()
    flights = sequences_of(test)
    first = next(iter(flights.values()))
    candidate_track(test, first, prior, smoother, causal=True)  # first calls out of the timing
    warm = [candidate_evidence(test, int(i), smoother) for i in first]
    track_drone(test.stamp_ns[first], warm, prior, multi, smoother)
    start = time.perf_counter()
    for idx in flights.values():
        candidate_track(test, idx, prior, smoother, causal=True)
    one_track = (time.perf_counter() - start) / len(test) * 1e3
    start = time.perf_counter()
    candidates = {name: [candidate_evidence(test, int(i), smoother) for i in idx] for name, idx in flights.items()}
    building = (time.perf_counter() - start) / len(test) * 1e3
    start = time.perf_counter()
    for name, idx in flights.items():
        track_drone(test.stamp_ns[idx], candidates[name], prior, multi, smoother)
    multi_ms = (time.perf_counter() - start) / len(test) * 1e3
    # both with building the frame's candidates (`candidate_evidence`), as a live system would
    return {"frames": len(test), "candidates_ms_per_frame": round(building, 3),
            "one_track_causal_tracker_ms_per_frame": round(one_track, 3),
            "multi_target_causal_and_offline_ms_per_frame": round(building + multi_ms, 3),
            "multi_over_one_track": round((building + multi_ms) / one_track, 2)}


def bench_association(shards: Path, models: Path) -> dict:
    from pipeline.learning.association import drone_probability, variance_scale
    from stages.formats.models import load_model

    model, record = load_model(models / "association")
    params = association_params(record)
    test, train = load_split(shards, "test"), load_split(shards, "train")
    prior = truth_mean(train.gt_position_m.numpy(), train.gt_valid.numpy())
    flights = sequences_of(test)
    drone_probability(model, test.select(np.arange(10)), chunk=1)  # first calls out of the timing
    start = time.perf_counter()
    probability = drone_probability(model, test, chunk=1)  # as live: one frame per call
    scoring = (time.perf_counter() - start) / len(test) * 1e3
    scale = variance_scale(probability, params)
    times = {}
    for weighted in (False, True):
        start = time.perf_counter()
        for idx in flights.values():
            candidate_track(test, idx, prior, SmootherParams(), causal=True, var_scale=scale if weighted else None)
        times[weighted] = (time.perf_counter() - start) / len(test) * 1e3
    return {"frames": len(test), "scoring_ms_per_frame_batch_1": round(scoring, 3),
            "classical_tracker_ms_per_frame": round(times[False], 3),
            "weighted_tracker_ms_per_frame": round(times[True], 3),
            "association_total_ms_per_frame": round(scoring + times[True], 3)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--shards", type=Path, default=Path("data/shards"))
    parser.add_argument("--models", type=Path, default=Path("data/models"))
    parser.add_argument("--parts", default="a,b,d")
    args = parser.parse_args()
    torch.set_num_threads(1)
    parts = args.parts.split(",")
    results = {}
    if "a" in parts:
        results["clustering_one_core"] = bench_clustering(args.frames)
    if "b" in parts:
        results["tracker_one_core"] = bench_tracker(args.shards)
    if "c" in parts:
        results["association_one_core"] = bench_association(args.shards, args.models)
    if "d" in parts:
        results["multi_target_one_core"] = bench_multi_target(args.shards)
    report(results, OUT / "bench_causal.json")


if __name__ == "__main__":
    main()
