"""Temporal estimation speed on one CPU core: the robust smoother, the causal tracker and the
learned temporal model, in ms per frame over the demo test flights, beside the LiDAR-only
Kalman baseline timed in the same run.

    python -m benchmarks.bench_temporal [--shards data/shards] [--models data/models] [--repeats 3]

Needs the demo pipeline's outputs (`dvc repro`) and the three models it times, which `dvc repro`
trains only on request (`train.on_request`): `mmaud-pipe train data/shards data/models/NAME
--variant NAME` for NAME in fusion_nll, temporal_offline, temporal_causal. Target: each estimator
(network + evidence + smoother, or evidence + reference track + temporal model) <= 2 ms per frame.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from benchmarks.common import OUT, report
from pipeline.config import ScoreParams
from pipeline.dataset import sequences_of
from pipeline.evaluation.builders import training_prior
from pipeline.evaluation.classical import baseline_methods
from pipeline.learning.model import has_evidence
from pipeline.learning.temporal import TemporalNet, flight_inputs, predict_flight
from pipeline.learning.train import predict_distribution
from pipeline.tracking.evidence import candidate_evidence, candidate_track, network_evidence
from pipeline.tracking.smoother import smooth, track_causal
from stages.formats.models import load_model, load_variants
from stages.formats.shards import load_split


def _best_ms_per_frame(fn, frames: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return round(min(times) / frames * 1e3, 3)


TIMED_MODELS = ("fusion_nll", "temporal_offline", "temporal_causal")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--shards", type=Path, default=Path("data/shards"))
    parser.add_argument("--models", type=Path, default=Path("data/models"))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    missing = [name for name in TIMED_MODELS if not (args.models / name).is_dir()]
    if missing:
        commands = "; ".join(f"mmaud-pipe train {args.shards} {args.models / n} --variant {n}" for n in missing)
        raise SystemExit(f"bench_temporal: {args.models} has no {', '.join(missing)} (trained on request); {commands}")
    params = ScoreParams()
    batch = load_split(args.shards, "test")
    sequences = sequences_of(batch)
    frames = len(batch)
    prior = training_prior(load_variants(args.models), params.main)
    net, _ = load_model(args.models / "fusion_nll")
    mean, std = predict_distribution(net, batch)
    known = has_evidence(batch.lidar_mask, batch.radar_mask, net.config.modalities).numpy()
    sp = params.smoother

    def evidence(idx):
        cands = [candidate_evidence(batch, int(i), sp) for i in idx]
        own = [network_evidence(mean, known, std, int(i), sp) for i in idx]
        return own, cands, [o.extended(c) for o, c in zip(own, cands, strict=True)]

    prepared = {s: evidence(idx) for s, idx in sequences.items()}

    def run_smoother():
        for s, idx in sequences.items():
            smooth(batch.stamp_ns[idx], prepared[s][2], prepared[s][2], prior, sp, keep_primary=False)

    def run_filter():
        for s, idx in sequences.items():
            track_causal(batch.stamp_ns[idx], prepared[s][0], prepared[s][1], prior, sp)

    results = {"frames": frames,
               "kalman_baseline_ms_per_frame": _best_ms_per_frame(
                   lambda: baseline_methods(batch, sequences, prior, params), frames, args.repeats),
               "evidence_ms_per_frame": _best_ms_per_frame(
                   lambda: [evidence(idx) for idx in sequences.values()], frames, args.repeats),
               "smoother_ms_per_frame": _best_ms_per_frame(run_smoother, frames, args.repeats),
               "filter_ms_per_frame": _best_ms_per_frame(run_filter, frames, args.repeats)}
    for name in ("temporal_offline", "temporal_causal"):
        model, record = load_model(args.models / name)
        assert isinstance(model, TemporalNet)
        flight_prior = np.asarray(record.prior_m, np.float64)
        flights = {s: flight_inputs(batch, idx, flight_prior, model.temporal) for s, idx in sequences.items()}
        results[f"{name}_reference_track_ms_per_frame"] = _best_ms_per_frame(
            lambda model=model, prior=flight_prior: [candidate_track(batch, idx, prior, model.temporal.reference,
                                                                     causal=not model.temporal.bidirectional)
                                                     for idx in sequences.values()], frames, args.repeats)
        results[f"{name}_network_ms_per_frame"] = _best_ms_per_frame(
            lambda model=model, flights=flights: [predict_flight(model, batch, f) for f in flights.values()], frames,
            args.repeats)
    results["fusion_network_ms_per_frame"] = _best_ms_per_frame(lambda: predict_distribution(net, batch), frames,
                                                                args.repeats)
    # The two offline estimators, end to end after the shards are loaded:
    paths = {"learned_smoother": ("fusion_network", "evidence", "smoother"),
             "temporal_offline": ("evidence", "temporal_offline_reference_track", "temporal_offline_network"),
             "learned_filter": ("fusion_network", "evidence", "filter"),
             "temporal_causal": ("evidence", "temporal_causal_reference_track", "temporal_causal_network")}
    for path, parts in paths.items():
        total = round(sum(results[f"{p}_ms_per_frame"] for p in parts), 3)
        results[f"{path}_total_ms_per_frame"] = total
        results[f"{path}_vs_kalman_baseline"] = round(total / results["kalman_baseline_ms_per_frame"], 1)
    results["target_ms_per_frame"] = 2.0
    report(results, OUT / "bench_temporal.json")


if __name__ == "__main__":
    main()
