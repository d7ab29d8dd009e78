"""Drone-type classification scored on held-out flights: flight and frame accuracy with
their intervals, chance and majority shares, confusion matrices (docs/EVALUATION.md)."""

from __future__ import annotations

import numpy as np

from pipeline.config import BootstrapParams, ClassifierParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import InputError
from pipeline.evaluation.metrics import wilson_interval
from pipeline.learning.classify import FlightTypes, flight_drones, matching_flights
from pipeline.records import ClassificationScores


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


def score_classification(results: dict[str, FlightTypes], drones: dict[str, str | None], params: ClassifierParams,
                         bootstrap: BootstrapParams) -> ClassificationScores:
    """Accuracy per flight and per frame of the classified test flights (`results`, each with its
    drone type in `drones`), intervals, chance and confusion."""
    k = len(params.classes)
    confusion_flights, confusion_frames = np.zeros((k, k), np.int64), np.zeros((k, k), np.int64)
    correct_frames = []
    for name, result in results.items():
        truth = params.classes.index(str(drones[name]))
        confusion_flights[truth, result.flight.index] += 1
        frame_pred = result.frame_probabilities.argmax(axis=1)
        np.add.at(confusion_frames[truth], frame_pred, 1)
        correct_frames.append((frame_pred == truth).astype(np.float64))
    lengths = [len(c) for c in correct_frames]
    frames_total = int(sum(lengths))
    flight_hits = int(np.trace(confusion_flights))
    true_counts = confusion_frames.sum(axis=1)
    return ClassificationScores(
        classes=list(params.classes), train_flights=list(params.train_flights),
        test_flights={n: str(drones[n]) for n in results},
        predicted={n: params.classes[r.flight.index] for n, r in results.items()},
        confidence={n: r.flight.confidence for n, r in results.items()},
        flight_accuracy=round(flight_hits / len(results), 4),
        flight_accuracy_ci95=[round(v, 4) for v in wilson_interval(flight_hits, len(results))],
        frame_accuracy=round(float(np.concatenate(correct_frames).mean()), 4),
        frame_accuracy_ci95=[round(v, 4) for v in _flight_bootstrap(correct_frames, bootstrap)],
        frames=frames_total, chance_accuracy=round(1.0 / k, 4),
        majority_frame_share=round(float(true_counts.max() / max(frames_total, 1)), 4),
        confusion_flights=confusion_flights.tolist(), confusion_frames=confusion_frames.tolist())
