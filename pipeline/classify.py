"""Drone-type classification from what the sensors show, per frame and per flight.

Features of a frame, from its points near the estimated track and the track itself, over a
window of +-`window_frames` (so a frame with no hit borrows its neighbours'):
- LiDAR hits near the track times range^2, Avia and Mid-360 apart: hits ~ beam density x
  cross-section / range^2, so this is a cross-section proxy (an M300 is ~0.45 m^2, a Mavic
  ~0.1 m^2);
- the extent of those hits (the body is 0.2-0.8 m across);
- radar points near the track (radar cross-section);
- speed and acceleration of the track (an M300 tops out near 5 m/s, a Mavic near 10 m/s).
A small MLP (standardised features -> classes) is trained on the training flights' frames;
a flight's class is the one with the largest mean log-probability over its frames, its
confidence that class's share of the softmax over those means.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from pipeline.config import BootstrapParams, ClassifierParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import InputError
from pipeline.evidence import candidate_track
from pipeline.metrics import wilson_interval
from pipeline.records import ClassificationScores

FEATURE_NAMES = ("log_avia_hits_r2", "log_mid360_hits_r2", "lidar_extent_m", "log_radar_hits_r2", "speed_mps",
                 "speed_p90_mps", "accel_mps2")  # no range: the type is not where it flies
NEAR_M = 1.5  # points within this of the track belong to the drone


def frame_features(batch: SampleBatch, rows: np.ndarray, position_m: np.ndarray, velocity_mps: np.ndarray,
                   stamps_ns: np.ndarray, window_frames: int) -> np.ndarray:
    """(T, len(FEATURE_NAMES)) features of one flight's frames (rows in time order)."""
    n = len(rows)
    avia, mid, extent, radar = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    rng = np.linalg.norm(position_m, axis=1)
    for k, i in enumerate(rows):
        count = int(batch.lidar_mask[i].sum())
        n_avia = int(batch.lidar_avia_count[i])
        pts = batch.lidar[i, :count].numpy().astype(np.float64)
        near = np.linalg.norm(pts - position_m[k], axis=1) <= NEAR_M
        avia[k], mid[k] = near[:n_avia].sum(), near[n_avia:].sum()
        if near.sum() >= 2:
            extent[k] = float(np.linalg.norm(pts[near].max(0) - pts[near].min(0)))
        r_count = int(batch.radar_mask[i].sum())
        rp = batch.radar[i, :r_count].numpy().astype(np.float64)
        radar[k] = (np.linalg.norm(rp - position_m[k], axis=1) <= NEAR_M).sum()
    speed = np.linalg.norm(velocity_mps, axis=1)
    dt = np.maximum(np.diff(stamps_ns) / 1e9, 1e-3)
    accel = np.concatenate([[0.0], np.linalg.norm(np.diff(velocity_mps, axis=0), axis=1) / dt])
    r2 = np.maximum(rng, 1.0) ** 2

    def windowed(x: np.ndarray, fn) -> np.ndarray:
        return np.array([fn(x[max(0, k - window_frames): k + window_frames + 1]) for k in range(n)])

    return np.stack([
        np.log1p(windowed(avia * r2, np.mean)), np.log1p(windowed(mid * r2, np.mean)), windowed(extent, np.max),
        np.log1p(windowed(radar * r2, np.mean)), windowed(speed, np.median),
        windowed(speed, lambda x: np.percentile(x, 90)), windowed(accel, np.median),
    ], axis=1)


class TypeClassifier(nn.Module):
    """Standardised frame features -> drone-type logits."""

    feature_mean: torch.Tensor
    feature_std: torch.Tensor

    def __init__(self, classes: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(len(FEATURE_NAMES), hidden), nn.ReLU(), nn.Linear(hidden, classes))
        self.register_buffer("feature_mean", torch.zeros(len(FEATURE_NAMES)))
        self.register_buffer("feature_std", torch.ones(len(FEATURE_NAMES)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net((features - self.feature_mean) / self.feature_std)


def train_classifier(features: np.ndarray, labels: np.ndarray, classes: int, params: ClassifierParams
                     ) -> tuple[TypeClassifier, list[float]]:
    """Class-weighted cross-entropy on frame features, Adam, seeded (deterministic on CPU)."""
    if len(set(labels.tolist())) < 2:
        raise InputError("the classifier's training flights hold fewer than two drone types; list flights of "
                         "every type under params train.variants.<name>.classifier.train_flights")
    torch.manual_seed(params.seed)
    model = TypeClassifier(classes, params.hidden_size)
    x = torch.as_tensor(features, dtype=torch.float32)
    y = torch.as_tensor(labels, dtype=torch.int64)
    model.feature_mean.copy_(x.mean(0))
    model.feature_std.copy_(x.std(0) + 1e-3)
    counts = torch.bincount(y, minlength=classes).float().clamp(min=1)
    weight = counts.sum() / (classes * counts)
    optimiser = torch.optim.Adam(model.parameters(), lr=params.learning_rate, weight_decay=params.weight_decay)
    generator = torch.Generator().manual_seed(params.seed)
    model.train()
    losses = []
    for _ in range(params.epochs):
        order = torch.randperm(len(x), generator=generator)
        total = 0.0
        for start in range(0, len(order), params.batch_size):
            idx = order[start : start + params.batch_size]
            loss = F.cross_entropy(model(x[idx]), y[idx], weight=weight)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(x))
    model.eval()
    return model, losses


@torch.no_grad()
def frame_probabilities(model: TypeClassifier, features: np.ndarray) -> np.ndarray:
    """(T, classes) per-frame class probabilities."""
    return torch.softmax(model(torch.as_tensor(features, dtype=torch.float32)), dim=1).numpy().astype(np.float64)


@dataclass(frozen=True)
class FlightClass:
    index: int  # into the class names
    confidence: float


def flight_class(probabilities: np.ndarray) -> FlightClass:
    """The class with the largest mean log-probability over the flight's frames."""
    score = np.log(np.maximum(probabilities, 1e-6)).mean(axis=0)
    share = np.exp(score - score.max())
    share /= share.sum()
    best = int(np.argmax(score))
    return FlightClass(best, round(float(share[best]), 4))


@dataclass(frozen=True)
class FlightTypes:
    """A flight's per-frame class probabilities and its class."""

    frame_probabilities: np.ndarray  # (T, classes), rows in time order
    flight: FlightClass


def flight_features(batch: SampleBatch, rows: np.ndarray, prior_m: np.ndarray, params: ClassifierParams
                    ) -> np.ndarray:
    """Features of one flight's frames, along its classical track (no ground truth used)."""
    track = candidate_track(batch, rows, prior_m, params.track, causal=False)
    return frame_features(batch, rows, track.position_m, track.velocity_mps, batch.stamp_ns[rows],
                          params.window_frames)


def classify_flights(model: TypeClassifier, batch: SampleBatch, flights: dict[str, np.ndarray], prior_m: np.ndarray,
                     params: ClassifierParams) -> dict[str, FlightTypes]:
    out = {}
    for name, rows in flights.items():
        probabilities = frame_probabilities(model, flight_features(batch, rows, prior_m, params))
        out[name] = FlightTypes(probabilities, flight_class(probabilities))
    return out


def matching_flights(sequences: dict[str, np.ndarray], drones: dict[str, str | None], patterns: list[str]
                     ) -> dict[str, np.ndarray]:
    """The flights whose name glob-matches, or whose drone type equals, one of `patterns`."""
    import fnmatch

    return {name: rows for name, rows in sequences.items()
            if any(fnmatch.fnmatch(name, p) or drones.get(name) == p for p in patterns)}


def training_set(batch: SampleBatch, prior_m: np.ndarray, params: ClassifierParams
                 ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Frame features and labels of the training flights (those of a listed class), and their names."""
    flights = matching_flights(sequences_of(batch), flight_drones(batch), params.train_flights)
    xs, ys, used = [], [], []
    for name, rows in flights.items():
        drone = batch.drone[rows[0]]
        if drone not in params.classes:
            continue
        xs.append(flight_features(batch, rows, prior_m, params))
        ys.append(np.full(len(rows), params.classes.index(drone)))
        used.append(name)
    if not xs:
        raise InputError(f"no training flight for the classifier matches {params.train_flights}; check params "
                         "train.variants.<name>.classifier.train_flights")
    return np.concatenate(xs), np.concatenate(ys), used


def flight_drones(batch: SampleBatch) -> dict[str, str | None]:
    return {name: batch.drone[rows[0]] for name, rows in sequences_of(batch).items()}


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


def score_classification(model: TypeClassifier, batch: SampleBatch, prior_m: np.ndarray, params: ClassifierParams,
                         bootstrap: BootstrapParams) -> ClassificationScores:
    """Accuracy per flight and per frame on the test flights, intervals, chance and confusion."""
    drones = flight_drones(batch)
    flights = {n: r for n, r in matching_flights(sequences_of(batch), drones, params.test_flights).items()
               if drones[n] in params.classes}
    if not flights:
        raise InputError(f"no test flight for the classifier matches {params.test_flights} with a type in "
                         f"{params.classes}; check params train.variants.<name>.classifier.test_flights")
    results = classify_flights(model, batch, flights, prior_m, params)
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
