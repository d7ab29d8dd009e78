"""How much of the drone-type classifier's error is its track and how much the sensors'.

On the classifier's training flights only (never its test flights), each flight held out in
turn (a model trained on the others, as `train` does for calibration), the flight accuracy of
the same features and model along three tracks:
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
    flight_class,
    flight_drones,
    flight_features,
    frame_features,
    matching_flights,
    train_classifier,
)
from pipeline.tracking.postprocess import track_velocity
from stages.formats.shards import load_all, load_split


def truth_track(batch: SampleBatch, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ground truth at every frame (held / interpolated over frames without it)."""
    valid = batch.gt_valid.numpy()[rows]
    truth = batch.target.numpy()[rows].astype(np.float64)
    k = np.arange(len(rows))
    position = np.stack([np.interp(k, k[valid], truth[valid, a]) for a in range(3)], axis=1)
    return position, track_velocity(batch.stamp_ns[rows], position, causal=False)


def held_out_accuracy(features: dict[str, np.ndarray], labels: dict[str, int], classes: int,
                      params: ClassifierParams) -> tuple[float, dict[str, bool]]:
    right = {}
    for held in features:
        others = [n for n in features if n != held]
        x = np.concatenate([features[n] for n in others])
        y = np.concatenate([np.full(len(features[n]), labels[n]) for n in others])
        model, _, _ = train_classifier(x, y, classes, params)  # no flight index: one fit, no calibration
        right[held] = flight_class(model, features[held])[1].index == labels[held]
    return float(np.mean(list(right.values()))), right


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
    prior = truth_mean(train.target.numpy(), train.gt_valid.numpy())
    drones = flight_drones(batch)
    flights = {n: r for n, r in matching_flights(sequences_of(batch), drones, params.train_flights).items()
               if drones[n] in params.classes}
    labels = {n: params.classes.index(str(drones[n])) for n in flights}
    along = {"classical": {n: flight_features(batch, r, prior, params) for n, r in flights.items()},
             "truth": {}}
    for n, r in flights.items():
        position, velocity = truth_track(batch, r)
        along["truth"][n] = frame_features(batch, r, position, velocity, batch.stamp_ns[r], params)
    unseen = sorted(n for n, r in flights.items() if frames_lidar_saw(batch, r) == 0)
    print(f"{len(flights)} training flights of {params.classes}; each held out in turn")
    results = {}
    for track, features in along.items():
        accuracy, right = held_out_accuracy(features, labels, len(params.classes), params)
        results[track] = right
        seen = [n for n in flights if n not in unseen]
        print(f"  along the {track} track: flight accuracy {accuracy:.2f} "
              f"({sum(right.values())} of {len(right)}); on the {len(seen)} flights the LiDAR saw: "
              f"{np.mean([right[n] for n in seen]):.2f}")
    print(f"  flights with no LiDAR point within 1.5 m of the drone in any frame: {len(unseen)} "
          f"({', '.join(unseen) or 'none'})")


if __name__ == "__main__":
    main()
