"""Drone-type classification scored on held-out flights: flight and frame accuracy with
their intervals, chance and majority shares, confusion matrices (docs/EVALUATION.md)."""

from __future__ import annotations

import numpy as np

from pipeline.config import BootstrapParams, ClassifierParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import InputError
from pipeline.evaluation.metrics import wilson_interval
from pipeline.learning.classify import NEAR_M, UNKNOWN, FlightTypes, calibration_error, flight_drones, matching_flights
from pipeline.records import ClassificationScores, ClassifierCalibration


def classifier_test_flights(batch: SampleBatch, params: ClassifierParams) -> dict[str, np.ndarray]:
    """The classifier's test flights in `batch` (those of `params.test_flights` of a listed type)."""
    drones = flight_drones(batch)
    flights = {n: r for n, r in matching_flights(sequences_of(batch), drones, params.test_flights).items()
               if drones[n] in params.classes}
    if not flights:
        raise InputError(f"no test flight for the classifier matches {params.test_flights} with a type in "
                         f"{params.classes}; check params train.variants.<name>.classifier.test_flights")
    return flights


def _flight_bootstrap(correct: list[np.ndarray], bootstrap: BootstrapParams) -> tuple[float, float]:
    """95 % interval of the pooled frame accuracy, resampling whole flights (the frames of a
    flight share its range, speed and look: they are not independent, the flights are)."""
    rng = np.random.default_rng(bootstrap.seed)
    hits = np.array([c.sum() for c in correct])
    frames = np.array([len(c) for c in correct])
    draws = rng.integers(0, len(correct), size=(bootstrap.replicates, len(correct)))
    accuracy = hits[draws].sum(axis=1) / np.maximum(frames[draws].sum(axis=1), 1)
    lo, hi = np.percentile(accuracy, [2.5, 97.5])
    return float(lo), float(hi)


def frames_lidar_saw(batch: SampleBatch, rows: np.ndarray, within_m: float = NEAR_M) -> int:
    """How many of the flight's frames hold a LiDAR point within `within_m` of its ground truth:
    a flight without one shows no classifier the drone's shape, whatever its track (a
    diagnostic of what the sensors gave, from the truth; never an input)."""
    seen = 0
    for i in rows:
        count = int(batch.lidar_mask[i].sum())
        if not bool(batch.gt_valid[i]) or not count:
            continue
        points = batch.lidar_points[i, :count].numpy().astype(np.float64)
        truth_m = batch.gt_position_m[i].numpy().astype(np.float64)
        seen += bool(np.linalg.norm(points - truth_m, axis=1).min() <= within_m)
    return seen


def score_classification(results: dict[str, FlightTypes], drones: dict[str, str | None], params: ClassifierParams,
                         bootstrap: BootstrapParams, saw_frames: dict[str, int],
                         calibration: ClassifierCalibration | None, trained_on: list[str]) -> ClassificationScores:
    """Accuracy per flight and per frame of the classified test flights (`results`, each with its
    drone type in `drones`), intervals, chance, confusion (an unknown flight counts as wrong: its
    own column), the flights' calibration error, and accuracy where the LiDAR saw the drone.
    `trained_on`: the classifier's training flight patterns (a scored flight matching one is
    counted: on the same shards it is no held-out flight; on another draw it is a new recording)."""
    k = len(params.classes)
    confusion_flights, confusion_frames = np.zeros((k, k + 1), np.int64), np.zeros((k, k), np.int64)
    correct_frames = []
    for name, result in results.items():
        truth = params.classes.index(str(drones[name]))
        confusion_flights[truth, k if result.flight.unknown else result.flight.index] += 1
        frame_pred = result.frame_probabilities.argmax(axis=1)
        np.add.at(confusion_frames[truth], frame_pred, 1)
        correct_frames.append((frame_pred == truth).astype(np.float64))
    lengths = [len(c) for c in correct_frames]
    frames_total = int(sum(lengths))
    flight_hits = int(np.trace(confusion_flights[:, :k]))
    true_counts = confusion_frames.sum(axis=1)
    right = {n: not r.flight.unknown and params.classes[r.flight.index] == drones[n] for n, r in results.items()}
    best_right = np.array([params.classes[r.flight.index] == drones[n] for n, r in results.items()])
    committed = [n for n, r in results.items() if not r.flight.unknown]
    seen = [n for n in results if saw_frames.get(n, 0) > 0]
    seen_hits = sum(right[n] for n in seen)
    flight_counts = confusion_flights.sum(axis=1)
    return ClassificationScores(
        classes=list(params.classes), train_flights=list(params.train_flights),
        test_flights={n: str(drones[n]) for n in results},
        predicted={n: UNKNOWN if r.flight.unknown else params.classes[r.flight.index] for n, r in results.items()},
        confidence={n: r.flight.confidence for n, r in results.items()},
        novelty={n: r.flight.novelty for n, r in results.items()},
        frames_lidar_saw={n: saw_frames.get(n, 0) for n in results},
        beam_spacing_ratio={n: r.flight.beam_spacing_ratio for n, r in results.items()},
        other_rig=[n for n, r in results.items() if r.flight.other_rig],
        flight_accuracy=round(flight_hits / len(results), 4),
        flight_accuracy_ci95=[round(v, 4) for v in wilson_interval(flight_hits, len(results))],
        majority_flight_share=round(float(flight_counts.max() / len(results)), 4),
        unknown_flights=len(results) - len(committed),
        committed_accuracy=round(sum(right[n] for n in committed) / len(committed), 4) if committed else None,
        flight_ece=round(calibration_error(np.array([r.flight.confidence for r in results.values()]), best_right), 4),
        flights_lidar_saw=len(seen),
        accuracy_where_lidar_saw=round(seen_hits / len(seen), 4) if seen else None,
        accuracy_where_lidar_saw_ci95=[round(v, 4) for v in wilson_interval(seen_hits, len(seen))] if seen else None,
        heldout_calibration=calibration,
        named_as_training=len(matching_flights({n: np.empty(0) for n in results}, drones, trained_on)),
        frame_accuracy=round(float(np.concatenate(correct_frames).mean()), 4),
        frame_accuracy_ci95=[round(v, 4) for v in _flight_bootstrap(correct_frames, bootstrap)],
        frames=frames_total, chance_accuracy=round(1.0 / k, 4),
        majority_frame_share=round(float(true_counts.max() / max(frames_total, 1)), 4),
        confusion_flights=confusion_flights.tolist(), confusion_frames=confusion_frames.tolist())
