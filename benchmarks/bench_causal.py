"""Live budget: ms per frame on one core for what a live system runs each frame.

(a) causal clustering (`cluster.causal`: the background map from past windows, refreshed once
per window from running window counts, its share counted per frame; HDBSCAN on the frame's
foreground; each open tracklet's LSTM state stepped once per frame) against the same causal
clustering as first built (each window's map from every past window, every tracklet prefix rerun
from its first frame: `benchmarks/quadratic_causal.py`) and the paper's offline path (one map of
the whole sequence, whole-block tracklet probabilities), on the same full-density Mid-360 frames,
same run, in CPU time; then the live end to end: the incremental causal clustering + the
multi-target tracker's causal pass over every cluster of each frame;
(b) the causal tracker over the candidates of the demo's test shards against the offline
smoother over the same frames (needs `dvc repro` first for data/shards);
(c) the learned association live: scoring each test frame's candidates one frame at a time
(batch 1) and the causal tracker weighted by the scores, against the classical causal tracker
over the same frames (needs data/models/association, trained on request);
(d) the multi-target tracker (`pipeline.tracking.multi_target.track_drone`: the causal pass, the
global association and the smoother over the chosen detections, an upper bound of the live pass
alone) against the one-track causal tracker over the same candidates, same run (needs data/shards).

    python -m benchmarks.bench_causal [--frames 200] [--repeats 2] [--shards data/shards] [--models data/models]
                                      [--parts a,b,d]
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
from benchmarks.quadratic_causal import causal_static_voxels_recomputed, prefix_probabilities_rerun
from pipeline.cluster.lstm_filter import ClusterLSTM
from pipeline.cluster.sequence import apply_cluster_filter, foreground_clusters, label_tracklets, static_background
from pipeline.config import ClusterParams, MultiTargetParams, SmootherParams
from pipeline.dataset import sequences_of, truth_mean
from pipeline.learning.variant import association_params
from pipeline.tracking.detections import Detections
from pipeline.tracking.evidence import candidate_evidence, candidate_track
from pipeline.tracking.multi_target import track_drone, track_drone_causal
from stages.formats.shards import load_split


def _clustering(frames: list[np.ndarray], params: ClusterParams, quadratic: bool = False
                ) -> tuple[float, list[np.ndarray], list[np.ndarray]]:
    """CPU seconds of map + HDBSCAN + tracklets + LSTM filter over `frames`, the keep probabilities
    per frame and the cluster centroids per frame; `quadratic`: the causal clustering as first
    built (benchmarks/quadratic_causal.py)."""
    stamps = np.arange(len(frames), dtype=np.int64) * 100_000_000
    torch.manual_seed(0)
    # the filter's shape; weights untrained
    model = ClusterLSTM(params.filter.hidden_size, params.filter.num_layers, params.filter.position)
    start = time.process_time()
    static = causal_static_voxels_recomputed(frames, params.background) if quadratic else \
        static_background(frames, params)
    clusters = [c for _fg, c in foreground_clusters(frames, static, params)]
    seq = label_tracklets("s", None, stamps, clusters, np.zeros((len(frames), 3)), np.zeros(len(frames), bool), 0, 0,
                          0, params)
    if quadratic:
        keep = [np.zeros(len(c), np.float32) for c in seq.centroids]
        for t, prob in zip(seq.tracklets, prefix_probabilities_rerun(model, seq), strict=True):
            for f, c, p in zip(t.frames, t.clusters, prob, strict=True):
                keep[f][c] = p
    else:
        keep = apply_cluster_filter(model, [seq], {"s": "test"}, params).keep_probability["s"]
    return time.process_time() - start, keep, seq.centroids


def _tracker_s(centroids: list[np.ndarray], keep: list[np.ndarray]) -> float:
    """CPU seconds of the multi-target tracker's causal pass (`track_drone_causal`, what runs live)
    over every cluster of each frame as a detection (the untrained filter's choice would be
    arbitrary: all of them is the most the tracker is offered), the frames' detections built
    inside the timing."""
    stamps = np.arange(len(centroids), dtype=np.int64) * 100_000_000
    smoother = SmootherParams()
    start = time.process_time()
    detections = [Detections(c.astype(np.float64), np.full((len(c), 3), smoother.cluster_noise_m**2),
                             from_cluster=np.ones(len(c), bool), drone_probability=p.astype(np.float64))
                  for c, p in zip(centroids, keep, strict=True)]
    track_drone_causal(stamps, detections, np.zeros(3), MultiTargetParams())
    return time.process_time() - start


def _seconds(frames: list[np.ndarray]) -> dict[str, float]:
    """Every path over the same frames, one after another in this run."""
    offline, _, _ = _clustering(frames, ClusterParams())
    quadratic, keep_quadratic, _ = _clustering(frames, ClusterParams(causal=True), quadratic=True)
    incremental, keep, centroids = _clustering(frames, ClusterParams(causal=True))
    worst = max(float(np.abs(a - b).max(initial=0.0)) for a, b in zip(keep, keep_quadratic, strict=True))
    return {"offline": offline, "quadratic": quadratic, "incremental": incremental,
            "tracker": _tracker_s(centroids, keep), "worst": worst,
            "clusters": float(sum(len(c) for c in centroids))}


def bench_clustering(n_frames: int, repeats: int) -> dict:
    """Offline, the quadratic causal clustering (the baseline) and the incremental one, then the
    live end to end (incremental causal clustering + the tracker): per frame over the first
    `n_frames` frames (the first `static_min_windows` windows have no map yet: their frames are
    clustered whole, the warm-up), and per frame of the next `n_frames` (the recording's cost
    over 2 n_frames less its cost over n_frames: the steady state, where the quadratic paths grow);
    each the best of `repeats` runs, in CPU time of this process (one thread: the machine's other
    load does not count)."""
    frames, _ = frames_full_density(2 * n_frames)
    _clustering(frames[:20], ClusterParams())  # imports and first calls out of the timing
    _tracker_s([np.zeros((2, 3))] * 20, [np.zeros(2, np.float32)] * 20)
    runs = [(_seconds(frames[:n_frames]), _seconds(frames)) for _ in range(repeats)]  # best of: the core is shared
    first = {key: min(r[0][key] for r in runs) for key in runs[0][0]}
    both = {key: min(r[1][key] for r in runs) for key in runs[0][1]}

    def ms(key: str, marginal: bool) -> float:
        return round(((both[key] - first[key]) if marginal else first[key]) / n_frames * 1e3, 2)

    out: dict[str, object] = {"frames": n_frames, "repeats": repeats,
                              "points_per_frame": int(np.mean([len(f) for f in frames]))}
    for name, marginal in ((f"first_{n_frames}_frames", False), (f"next_{n_frames}_frames", True)):
        quadratic, incremental = ms("quadratic", marginal), ms("incremental", marginal)
        tracker = ms("tracker", marginal)
        out[name] = {"offline_ms_per_frame": ms("offline", marginal), "causal_quadratic_ms_per_frame": quadratic,
                     "causal_incremental_ms_per_frame": incremental,
                     "multi_target_tracker_ms_per_frame": tracker,
                     "live_end_to_end_ms_per_frame": round(incremental + tracker, 2),
                     "live_end_to_end_before_ms_per_frame": round(quadratic + tracker, 2)}
    out["clusters_per_frame_first"] = round(first["clusters"] / n_frames, 2)
    out["clusters_per_frame_next"] = round((both["clusters"] - first["clusters"]) / n_frames, 2)
    out["max_keep_probability_difference"] = float(f"{max(first['worst'], both['worst']):.2g}")
    return out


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
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--shards", type=Path, default=Path("data/shards"))
    parser.add_argument("--models", type=Path, default=Path("data/models"))
    parser.add_argument("--parts", default="a,b,d")
    args = parser.parse_args()
    torch.set_num_threads(1)
    parts = args.parts.split(",")
    results = {}
    if "a" in parts:
        results["clustering_one_core"] = bench_clustering(args.frames, args.repeats)
    if "b" in parts:
        results["tracker_one_core"] = bench_tracker(args.shards)
    if "c" in parts:
        results["association_one_core"] = bench_association(args.shards, args.models)
    if "d" in parts:
        results["multi_target_one_core"] = bench_multi_target(args.shards)
    report(results, OUT / "bench_causal.json")


if __name__ == "__main__":
    main()
