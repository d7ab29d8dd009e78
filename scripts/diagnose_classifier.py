"""How much of the drone-type classifier's error is its track and how much the sensors'.

On the classifier's training flights only (never its test flights), each flight held out in
turn (a model trained on the others, the loop `train` runs for calibration), the flight
accuracy of the same features and model along two tracks:
- `classical`: the classical smoother's track, as `train`, `score` and `predict` use;
- `truth`: the ground truth (interpolated over its gaps): what a perfect tracker would give;
and the flights on which no LiDAR point came within 1.5 m of the truth in any frame, where no
track can show the classifier the drone's shape. A diagnostic from the truth, never an input.

Usage: python scripts/diagnose_classifier.py [SHARDS_DIR (default data/shards)] [--params params.yaml]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import mapping
from pipeline.config import ClassifierParams
from pipeline.dataset import SampleBatch, sequences_of, truth_mean
from pipeline.evaluation.classification import frames_lidar_saw
from pipeline.learning.classify import (
    flight_drones,
    flight_evidence,
    frame_features,
    held_out,
    matching_flights,
)
from pipeline.tracking.postprocess import fill_gaps, track_velocity
from stages.formats.shards import load_all, load_split


def truth_track(batch: SampleBatch, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ground truth at every frame (interpolated in time over frames without it)."""
    stamps = batch.stamp_ns[rows]
    position = fill_gaps(stamps, batch.gt_position_m.numpy()[rows], batch.gt_valid.numpy()[rows])
    return position, track_velocity(stamps, position, causal=False)


def held_out_hits(features: dict[str, np.ndarray], labels: dict[str, int], classes: int,
                  params: ClassifierParams) -> dict[str, bool]:
    """Flight -> whether the model trained without it gives it its type (the novelty check aside)."""
    names = list(features)
    index = np.concatenate([np.full(len(features[n]), k) for k, n in enumerate(names)])
    held = held_out(np.concatenate([features[n] for n in names]),
                    np.concatenate([np.full(len(features[n]), labels[n]) for n in names]), index, classes, params)
    scores = held.flight_scores(1.0)
    return {names[k]: int(np.argmax(scores[k])) == labels[names[k]] for k in scores}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("shards", nargs="?", type=Path, default=Path("data/shards"))
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    section = yaml.safe_load(args.params.read_text())
    params = mapping.build(ClassifierParams, section["train"]["variants"]["drone_type"]["classifier"],
                           "train.variants.drone_type.classifier", ValueError)
    min_cluster = section["cluster"]["hdbscan"]["min_cluster_size"]
    params = replace(params, mid360_min_hits=int(min_cluster))  # as `train` sets it from the shards
    batch = load_all(args.shards)
    train = load_split(args.shards, "train")
    prior = truth_mean(train.gt_position_m.numpy(), train.gt_valid.numpy())
    drones = flight_drones(batch)
    flights = {n: r for n, r in matching_flights(sequences_of(batch), drones, params.train_flights).items()
               if drones[n] in params.classes}
    labels = {n: params.classes.index(str(drones[n])) for n in flights}
    along = {"classical": {n: flight_evidence(batch, r, prior, params).features for n, r in flights.items()},
             "truth": {}}
    for n, r in flights.items():
        position, velocity = truth_track(batch, r)
        along["truth"][n] = frame_features(batch, r, position, velocity, batch.stamp_ns[r], params)
    unseen = sorted(n for n, r in flights.items() if frames_lidar_saw(batch, r) == 0)
    print(f"{len(flights)} training flights of {params.classes}; each held out in turn")
    for track, features in along.items():
        right = held_out_hits(features, labels, len(params.classes), params)
        seen = [n for n in right if n not in unseen]
        on_seen = f"{np.mean([right[n] for n in seen]):.2f}" if seen else "-"
        print(f"  along the {track} track: flight accuracy {np.mean(list(right.values())):.2f} "
              f"({sum(right.values())} of {len(right)} held out); on the {len(seen)} flights the LiDAR saw: {on_seen}")
    print(f"  flights with no LiDAR point within 1.5 m of the drone in any frame: {len(unseen)} "
          f"({', '.join(unseen) or 'none'})")


if __name__ == "__main__":
    main()
