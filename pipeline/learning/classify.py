"""Drone-type classification from what the sensors show, per frame and per flight.

Features of a frame, from the points near the estimated track (no ground truth) and the
track itself, pooled over +-`window_frames` frames (so a frame with no hit borrows its
neighbours'):
- per LiDAR (Avia, Mid-360) the rate c of the hit model hits ~ Poisson(c / range^2), c =
  beam density x cross-section (MMAUD.md): a maximum-likelihood estimate over the window's
  frames that saw the drone, truncated below at the fewest hits that reach the shards (one
  Avia point, a Mid-360 cluster) and censored above where the shard's point padding filled.
  Conditioning on detection takes the field of view out (a frame outside it has no hit and
  says nothing) and the truncation takes the range out (far frames that did see the drone saw
  the few points their range allows), so the feature is the type's, not where it flew;
- the shape of those points, per LiDAR (the two sample at different instants and densities):
  their spread across the beam (horizontal), across it vertically and along it (depth), each a
  pooled within-frame std about the frame's mean hit; a uniform face of size a gives
  a / sqrt(12) whatever the number of hits, and returns from the sensor-facing surface give a
  depth spread of the surface's relief plus the range noise;
- radar points near the track per frame, and speed / acceleration of the track (an M300
  tops out near 5 m/s, a Mavic near 10 m/s).
`ClassifierParams.features` names the ones the network reads (of `ALL_FEATURES`), chosen by
leave-one-flight-out cross-validation on the training flights. Windows without the evidence a
feature needs give NaN, which the model reads as the training mean, beside an indicator per
LiDAR of whether it saw the drone in the window at all (a large drone is seen farther out: that
much is the type's).

A small MLP (standardised features -> classes) is trained on the training flights' frames,
every flight of a type weighing alike in the loss however many frames it has (`frame_weights`); a
flight's class is the one with the largest mean log-probability over its frames, its
confidence that class's share of the softmax over those means. Both the frames' and the
flights' softmax are tempered on held-out training flights (each scored by a model trained
without it), and their calibration error there is kept with the model.

A flight whose mean features lie farther from every type's training flights than any held-out
training flight did (a Mahalanobis distance over the pooled within-type spread), or whose
Mid-360 beam spacing is not the training rig's (`rig`), is "unknown": a track on clutter,
another rig's beam density, anything training never showed, is never given a type.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from pipeline.config import ClassifierParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import ConfigError, InputError
from pipeline.learning.rig import NO_SPACING, BeamSpacing, RigReference, beam_spacing, fit_rig, other_rig, spacing_ratio
from pipeline.records import ClassifierCalibration
from pipeline.tracking.evidence import candidate_track

SENSORS = ("avia", "mid360")
SHAPE_AXES = ("across", "vertical", "depth")  # across the beam horizontally, vertically, along it
# every feature `frame_features` can give (no range: not the type's); `ClassifierParams.features` picks
ALL_FEATURES = tuple(f for s in SENSORS for f in (f"log_{s}_rate", *(f"{s}_{a}_m" for a in SHAPE_AXES),
                                                   f"{s}_unseen")) + (
    "radar_hits_per_frame", "speed_mps", "speed_p90_mps", "accel_mps2")
NEAR_M = 1.5  # points within this of the track belong to the drone
UNKNOWN = "unknown"  # the type given a flight unlike every type's training flights
RATE_GRID = np.linspace(np.log(1.0), np.log(1e5), 241)  # log c, steps of 4.9 %


@dataclass(frozen=True)
class SensorHits:
    """One LiDAR's hits near the track, per frame."""

    hits: np.ndarray  # (T,) int
    censored: np.ndarray  # (T,) bool: the padding filled, the true count is at least `hits`
    min_hits: int  # fewer hits than this never reach the shards


def _window_sum(x: np.ndarray, w: int) -> np.ndarray:
    """Sums over rows k-w..k+w (clipped at the ends) of a (T, ...) array."""
    c = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x, axis=0)])
    k = np.arange(len(x))
    return c[np.minimum(k + w + 1, len(x))] - c[np.maximum(k - w, 0)]


def _log_at_least(k: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """log P(Poisson(lam) >= k) (k >= 1): the regularised lower incomplete gamma function."""
    p = torch.special.gammainc(torch.as_tensor(k, dtype=torch.float64), torch.as_tensor(lam, dtype=torch.float64))
    return torch.log(p.clamp(min=1e-300)).numpy()


def log_rate(sensor: SensorHits, range_m: np.ndarray, window_frames: int) -> np.ndarray:
    """(T,) maximum-likelihood log c of hits ~ Poisson(c / range^2) over each frame's window,
    given that the frame saw the drone (>= min_hits); NaN where no frame of the window did."""
    seen = sensor.hits >= max(sensor.min_hits, 1)
    lam = np.exp(RATE_GRID)[None, :] / np.maximum(range_m, 1.0)[:, None] ** 2  # (T, G)
    h = np.maximum(sensor.hits, 1)[:, None].astype(np.float64)
    floor = _log_at_least(np.full_like(lam, max(sensor.min_hits, 1)), lam)
    exact = h * np.log(lam) - lam - torch.lgamma(torch.as_tensor(h + 1.0)).numpy()
    at_least = _log_at_least(h + np.zeros_like(lam), lam)
    ll = np.where(sensor.censored[:, None], at_least, exact) - floor
    ll = np.where(seen[:, None], ll, 0.0)
    total = _window_sum(ll, window_frames)
    best = np.argmax(total, axis=1)
    # a parabola through the best grid point and its neighbours: resolution finer than the grid
    inner = np.clip(best, 1, len(RATE_GRID) - 2)
    rows = np.arange(len(total))
    y0, y1, y2 = total[rows, inner - 1], total[rows, inner], total[rows, inner + 1]
    curvature = y0 - 2 * y1 + y2
    shift = np.where((best == inner) & (curvature < 0), 0.5 * (y0 - y2) / np.where(curvature < 0, curvature, -1.0),
                     0.0)
    step = RATE_GRID[1] - RATE_GRID[0]
    estimate = RATE_GRID[best] + np.clip(shift, -0.5, 0.5) * step
    return np.where(_window_sum(seen.astype(np.float64), window_frames) > 0, estimate, np.nan)


def _spread(sum_sq: np.ndarray, dof: np.ndarray, window_frames: int) -> np.ndarray:
    ss, n = _window_sum(sum_sq, window_frames), _window_sum(dof, window_frames)
    return np.where(n > 0, np.sqrt(ss / np.maximum(n, 1)), np.nan)


def beam_axes(centre_m: np.ndarray) -> np.ndarray:
    """(3, 3) rows: across the beam (horizontal), across it vertically, along it, for hits
    around `centre_m` seen from the rig at the origin."""
    along = centre_m / max(float(np.linalg.norm(centre_m)), 1e-9)
    across = np.cross([0.0, 0.0, 1.0], along)
    norm = float(np.linalg.norm(across))
    across = across / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])  # straight above: any horizontal
    return np.stack([across, np.cross(along, across), along])


def shape_sums(points_m: np.ndarray) -> tuple[np.ndarray, int]:
    """(3,) sums of squared deviations from the points' mean across the beam (horizontal),
    across it vertically and along it, and their degrees of freedom (hits - 1; 0 below two)."""
    if len(points_m) < 2:
        return np.zeros(3), 0
    centre = points_m.mean(axis=0)
    dev = (points_m - centre) @ beam_axes(centre).T
    return (dev**2).sum(axis=0), len(points_m) - 1


def frame_features(batch: SampleBatch, rows: np.ndarray, position_m: np.ndarray, velocity_mps: np.ndarray,
                   stamps_ns: np.ndarray, params: ClassifierParams) -> np.ndarray:
    """(T, len(params.features)) features of one flight's frames (rows in time order), the
    columns of `ALL_FEATURES` that `params.features` names, in that order."""
    unknown = [f for f in params.features if f not in ALL_FEATURES]
    if unknown:
        raise ConfigError(f"params train.variants.<name>.classifier.features: {unknown} are no classifier features; "
                          f"choose from {list(ALL_FEATURES)}")
    n, w = len(rows), params.window_frames
    pad = batch.lidar_points.shape[1]
    hits = {s: np.zeros(n, np.int64) for s in SENSORS}
    sums = {s: np.zeros((n, 3)) for s in SENSORS}
    dof = {s: np.zeros(n) for s in SENSORS}
    censored = np.zeros(n, bool)
    radar = np.zeros(n)
    for k, i in enumerate(rows):
        count = int(batch.lidar_mask[i].sum())
        n_avia = int(batch.lidar_avia_count[i])
        censored[k] = count >= pad
        pts = batch.lidar_points[i, :count].numpy().astype(np.float64)
        near = np.linalg.norm(pts - position_m[k], axis=1) <= NEAR_M
        for name, own in (("avia", pts[:n_avia][near[:n_avia]]), ("mid360", pts[n_avia:][near[n_avia:]])):
            hits[name][k] = len(own)
            sums[name][k], dof[name][k] = shape_sums(own)
        r_count = int(batch.radar_mask[i].sum())
        rp = batch.radar_points[i, :r_count].numpy().astype(np.float64)
        radar[k] = (np.linalg.norm(rp - position_m[k], axis=1) <= NEAR_M).sum()
    range_m = np.linalg.norm(position_m, axis=1)
    columns: dict[str, np.ndarray] = {}
    for name, min_hits in (("avia", 1), ("mid360", params.mid360_min_hits)):
        rate = log_rate(SensorHits(hits[name], censored, min_hits), range_m, w)
        columns[f"log_{name}_rate"] = rate
        columns[f"{name}_unseen"] = np.isnan(rate).astype(np.float64)
        for axis, label in enumerate(SHAPE_AXES):
            columns[f"{name}_{label}_m"] = _spread(sums[name][:, axis], dof[name], w)
    speed = np.linalg.norm(velocity_mps, axis=1)
    dt = np.maximum(np.diff(stamps_ns) / 1e9, 1e-3)
    accel = np.concatenate([[0.0], np.linalg.norm(np.diff(velocity_mps, axis=0), axis=1) / dt])

    def windowed(x: np.ndarray, fn) -> np.ndarray:
        return np.array([fn(x[max(0, k - w): k + w + 1]) for k in range(n)])

    columns["radar_hits_per_frame"] = _window_sum(radar, w) / _window_sum(np.ones(n), w)
    columns["speed_mps"] = windowed(speed, np.median)
    columns["speed_p90_mps"] = windowed(speed, lambda x: np.percentile(x, 90))
    columns["accel_mps2"] = windowed(accel, np.median)
    return np.stack([columns[f] for f in params.features], axis=1)


class TypeClassifier(nn.Module):
    """Standardised frame features -> drone-type logits, divided by a temperature fitted on
    held-out flights (dividing never changes a frame's argmax, and a flight's only where a
    probability reaches the 1e-6 floor of `flight_scores`); with the flights' temperature and the
    novelty reference (type centroids of flight-mean features, the pooled covariance, the largest
    held-out distance)."""

    feature_mean: torch.Tensor
    feature_std: torch.Tensor
    temperature: torch.Tensor
    flight_temperature: torch.Tensor
    novelty_centroids: torch.Tensor
    novelty_covariance: torch.Tensor
    novelty_threshold: torch.Tensor
    rig_reference: torch.Tensor  # log spacing, between-flight sd, standard error

    def __init__(self, classes: int, hidden: int, features: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, classes))
        self.register_buffer("feature_mean", torch.zeros(features))
        self.register_buffer("feature_std", torch.ones(features))
        self.register_buffer("temperature", torch.ones(()))
        self.register_buffer("flight_temperature", torch.ones((), dtype=torch.float64))
        # a type without training flights has NaN centroids (never the nearest); inf: nothing is unknown
        self.register_buffer("novelty_centroids", torch.full((classes, features), float("nan"), dtype=torch.float64))
        self.register_buffer("novelty_covariance", torch.eye(features, dtype=torch.float64))
        self.register_buffer("novelty_threshold", torch.full((), float("inf"), dtype=torch.float64))
        # the training rig's Mid-360 beam spacing (`rig.RigReference`): NaN, no check
        self.register_buffer("rig_reference", torch.full((3,), float("nan"), dtype=torch.float64))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        standard = (features - self.feature_mean) / self.feature_std
        return self.net(torch.nan_to_num(standard, nan=0.0)) / self.temperature  # NaN: the training mean

    def standardised(self, features: np.ndarray) -> np.ndarray:
        """The features as `forward` standardises them (NaN kept), in float64."""
        return (features - self.feature_mean.numpy().astype(np.float64)) / self.feature_std.numpy().astype(np.float64)


TEMPERATURES = np.exp(np.linspace(np.log(0.5), np.log(200.0), 121))
FLIGHT_TEMPERATURES = np.exp(np.linspace(np.log(0.02), np.log(50.0), 121))  # of mean log-probabilities
ECE_BINS = 10


def fit_temperature(logits: np.ndarray, labels: np.ndarray, grid: np.ndarray = TEMPERATURES) -> float:
    """The temperature (of `grid`) with the lowest cross-entropy of held-out logits."""
    z = torch.as_tensor(logits, dtype=torch.float64)
    y = torch.as_tensor(labels, dtype=torch.int64)
    losses = [float(F.cross_entropy(z / t, y)) for t in grid]
    return float(grid[int(np.argmin(losses))])


def calibration_error(confidence: np.ndarray, correct: np.ndarray, bins: int = ECE_BINS) -> float:
    """Expected calibration error: |accuracy - mean confidence| per equal-width confidence bin,
    weighted by the bin's share of the predictions (0: the confidences are the hit rates)."""
    confidence, correct = np.asarray(confidence, np.float64), np.asarray(correct, np.float64)
    which = np.minimum((confidence * bins).astype(np.int64), bins - 1)
    total = 0.0
    for b in np.unique(which):
        inside = which == b
        total += inside.sum() * abs(correct[inside].mean() - confidence[inside].mean())
    return float(total / max(len(confidence), 1))


def flight_summary(model: TypeClassifier, features: np.ndarray) -> np.ndarray:
    """(F,) a flight's mean standardised features; NaN for a feature no frame of it has."""
    z = model.standardised(features)
    known = ~np.isnan(z)
    return np.where(known.any(axis=0), np.where(known, z, 0.0).sum(axis=0) / np.maximum(known.sum(axis=0), 1),
                    np.nan)


@dataclass(frozen=True)
class NoveltyReference:
    centroids: np.ndarray  # (classes, F) mean flight summary per type (NaN: no flight of it)
    covariance: np.ndarray  # (F, F) pooled within-type covariance (Ledoit-Wolf shrunk)


def fit_novelty(summaries: np.ndarray, labels: np.ndarray, classes: int) -> NoveltyReference:
    """Type centroids and the pooled spread of training flights' summaries; a feature a training
    flight never had counts as the training mean, as the network reads it."""
    from sklearn.covariance import LedoitWolf  # type: ignore[import-untyped]

    filled = np.nan_to_num(summaries, nan=0.0)
    centroids = np.full((classes, summaries.shape[1]), np.nan)
    for c in np.unique(labels):
        centroids[c] = filled[labels == c].mean(axis=0)
    residuals = filled - centroids[labels]
    return NoveltyReference(centroids, LedoitWolf(assume_centered=True).fit(residuals).covariance_)


def novelty(summary: np.ndarray, centroids: np.ndarray, covariance: np.ndarray) -> float:
    """The Mahalanobis distance of a flight summary to the nearest type's centroid, over the
    features the flight has (a sensor that never saw the drone makes no flight novel: the
    marginal of the others is used); 0 without a reference (a model trained on too few flights,
    or on one per type, so no spread) or without a feature. A shrunk covariance that is not zero
    is positive definite."""
    types = ~np.isnan(centroids).any(axis=1)
    known = ~np.isnan(summary)
    if not types.any() or not known.any() or not np.any(covariance):
        return 0.0
    d = (summary[None, known] - centroids[types][:, known]).T  # (known, types)
    d2 = (d * np.linalg.solve(covariance[np.ix_(known, known)], d)).sum(axis=0)
    return float(np.sqrt(max(float(d2.min()), 0.0)))


@dataclass(frozen=True)
class HeldOut:
    """Each training flight scored by a model trained without it, against a novelty reference
    of the others (both in the fold model's standardisation)."""

    frame_logits: np.ndarray  # (N, classes)
    scored: np.ndarray  # (N,) bool: the frame's flight could be held out
    novelty: dict[int, float]  # flight (index into `flights`) -> distance to the others' reference
    flights: np.ndarray  # the flight indices, in order
    flight_labels: np.ndarray  # (flights,) each flight's type
    frame_flight: np.ndarray  # (N,) each frame's flight index

    def flight_scores(self, temperature: float) -> dict[int, np.ndarray]:
        """Held-out flight (index into `flights`) -> its mean log-probabilities, its frames'
        softmax tempered by `temperature`."""
        p = torch.softmax(torch.as_tensor(self.frame_logits) / temperature, dim=1).numpy()
        rows = {k: self.frame_flight == f for k, f in enumerate(self.flights)}
        return {k: flight_scores(p[r]) for k, r in rows.items() if self.scored[r].all()}


def held_out(features: np.ndarray, labels: np.ndarray, flight_index: np.ndarray, classes: int,
             params: ClassifierParams) -> HeldOut:
    """Every flight's frames scored by a model trained on the other flights (skipped where the
    others hold one type only). Its novelty is measured only where at least two other flights
    of its type remain, so the reference has the type's centroid and some spread of it; a
    held-out flight of a type seen once would be measured against another type."""
    flights = np.unique(flight_index)
    flight_labels = np.array([labels[flight_index == f][0] for f in flights])
    logits, scored = np.zeros((len(labels), classes)), np.zeros(len(labels), bool)
    distances = {}
    for k, f in enumerate(flights):
        out = flight_index == f
        if len(set(labels[~out].tolist())) < 2:
            continue  # the others hold one type only: nothing to score this flight with
        fold, _ = _fit(features[~out], labels[~out], classes, params, flight_index[~out])
        with torch.no_grad():
            logits[out] = fold(torch.as_tensor(features[out], dtype=torch.float32)).numpy()
        scored |= out
        others = np.arange(len(flights)) != k
        if (flight_labels[others] == flight_labels[k]).sum() < 2:
            continue
        summaries = np.stack([flight_summary(fold, features[flight_index == g]) for g in flights])
        reference = fit_novelty(summaries[others], flight_labels[others], classes)
        if not np.any(reference.covariance):
            continue  # no spread among the others: no distance means anything
        distances[k] = novelty(summaries[k], reference.centroids, reference.covariance)
    return HeldOut(logits, scored, distances, flights, flight_labels, flight_index)


def train_classifier(features: np.ndarray, labels: np.ndarray, classes: int, params: ClassifierParams,
                     flight_index: np.ndarray | None = None, beam_spacings: list[BeamSpacing] | None = None
                     ) -> tuple[TypeClassifier, list[float], ClassifierCalibration | None]:
    """Class-weighted cross-entropy on frame features, Adam, seeded (deterministic on CPU).

    With `flight_index` (each frame's flight) and three flights or more, each flight's frames are
    scored by a model trained without it (one more fit per flight), and from those held-out
    scores: the frames' temperature that makes their probabilities honest (frames of one flight
    share its range and look, so a model fitted on them is sure of itself far beyond what it
    knows about a new flight), then the flights' temperature, the novelty threshold (the largest
    held-out distance; none, so nothing is unknown, where no flight could be measured) and the
    calibration errors that remain. `beam_spacings` (the training flights'): the training rig's
    beam spacing (`rig.fit_rig`) that a flight from another rig is told by."""
    model, losses = _fit(features, labels, classes, params, flight_index)
    rig = fit_rig(beam_spacings or [])
    model.rig_reference.copy_(torch.tensor([rig.log_spacing, rig.between_sd, rig.standard_error],
                                           dtype=torch.float64))
    flights = np.unique(flight_index) if flight_index is not None else np.empty(0)
    if flight_index is None or len(flights) < 3:
        return model, losses, None
    summaries = np.stack([flight_summary(model, features[flight_index == f]) for f in flights])
    flight_labels = np.array([labels[flight_index == f][0] for f in flights])
    reference = fit_novelty(summaries, flight_labels, classes)
    model.novelty_centroids.copy_(torch.as_tensor(reference.centroids))
    model.novelty_covariance.copy_(torch.as_tensor(reference.covariance))
    held = held_out(features, labels, flight_index, classes, params)
    if not held.scored.any():
        return model, losses, None
    model.temperature.fill_(fit_temperature(held.frame_logits[held.scored], labels[held.scored]))
    raw = held.flight_scores(1.0)
    tempered = held.flight_scores(float(model.temperature))
    kept = sorted(tempered)
    truth = flight_labels[kept]
    model.flight_temperature.fill_(fit_temperature(np.stack([tempered[k] for k in kept]), truth,
                                                   FLIGHT_TEMPERATURES))
    if held.novelty:
        model.novelty_threshold.fill_(max(held.novelty.values()))

    def flight_ece(scores: dict[int, np.ndarray], temperature: float) -> float:
        shares = [flight_shares(scores[k], temperature) for k in kept]
        hit = np.array([int(np.argmax(s)) == t for s, t in zip(shares, truth, strict=True)])
        return round(calibration_error(np.array([s.max() for s in shares]), hit), 4)

    def frame_ece(temperature: float) -> float:
        p = torch.softmax(torch.as_tensor(held.frame_logits[held.scored]) / temperature, dim=1).numpy()
        return round(calibration_error(p.max(axis=1), p.argmax(axis=1) == labels[held.scored]), 4)

    hits = [int(np.argmax(tempered[k])) == t for k, t in zip(kept, truth, strict=True)]
    calibration = ClassifierCalibration(
        flights=len(kept), frame_temperature=round(float(model.temperature), 4),
        flight_temperature=round(float(model.flight_temperature), 4),
        frame_ece=frame_ece(float(model.temperature)), frame_ece_untempered=frame_ece(1.0),
        flight_ece=flight_ece(tempered, float(model.flight_temperature)), flight_ece_untempered=flight_ece(raw, 1.0),
        flight_accuracy=round(float(np.mean(hits)), 4), novelty_flights=len(held.novelty),
        novelty_threshold=round(float(model.novelty_threshold), 4) if held.novelty else None,
        rig_flights=rig.flights,
        rig_spacing_rad=round(float(np.exp(rig.log_spacing)), 6) if np.isfinite(rig.log_spacing) else None,
        rig_between_sd=round(rig.between_sd, 4) if np.isfinite(rig.between_sd) else None)
    return model, losses, calibration


def frame_weights(labels: np.ndarray, flight_index: np.ndarray, classes: int) -> np.ndarray:
    """(N,) each frame's weight in the loss when flights, not frames, count: every type the same
    total, shared equally by its flights, and a flight's share equally by its frames (a 400-frame
    flight weighs what a 120-frame one does: its frames are not independent, the flights are).
    Normalised to mean 1."""
    flights, inverse, frames = np.unique(flight_index, return_inverse=True, return_counts=True)
    flight_label = np.zeros(len(flights), np.int64)
    flight_label[inverse] = labels
    per_type = np.bincount(flight_label, minlength=classes)
    w = 1.0 / (frames[inverse] * per_type[labels] * (per_type > 0).sum())
    return w / w.mean()


def _fit(features: np.ndarray, labels: np.ndarray, classes: int, params: ClassifierParams,
         flight_index: np.ndarray | None = None) -> tuple[TypeClassifier, list[float]]:
    if len(set(labels.tolist())) < 2:
        raise InputError("the classifier's training flights hold fewer than two drone types; list flights of "
                         "every type under params train.variants.<name>.classifier.train_flights")
    torch.manual_seed(params.seed)
    model = TypeClassifier(classes, params.hidden_size, features.shape[1])
    x = torch.as_tensor(features, dtype=torch.float32)
    y = torch.as_tensor(labels, dtype=torch.int64)
    mean = x.nanmean(0)
    model.feature_mean.copy_(torch.nan_to_num(mean, nan=0.0))
    std = torch.nan_to_num(torch.sqrt(((x - mean) ** 2).nanmean(0)), nan=0.0)
    model.feature_std.copy_(torch.where(std > 1e-6, std, 1.0))  # constant in training: no scale to learn
    counts = torch.bincount(y, minlength=classes).float().clamp(min=1)
    weight = counts.sum() / (classes * counts)
    per_frame = (torch.as_tensor(frame_weights(labels, flight_index, classes), dtype=torch.float32)
                 if params.weight_flights and flight_index is not None else None)
    optimiser = torch.optim.Adam(model.parameters(), lr=params.learning_rate, weight_decay=params.weight_decay)
    generator = torch.Generator().manual_seed(params.seed)
    model.train()
    losses = []
    for _ in range(params.epochs):
        order = torch.randperm(len(x), generator=generator)
        total = 0.0
        for start in range(0, len(order), params.batch_size):
            idx = order[start : start + params.batch_size]
            if per_frame is None:  # frames count, each type the same in total
                loss = F.cross_entropy(model(x[idx]), y[idx], weight=weight)
            else:
                w = per_frame[idx]
                loss = (F.cross_entropy(model(x[idx]), y[idx], reduction="none") * w).sum() / w.sum()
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
    index: int  # into the class names: the most likely type
    confidence: float  # its tempered share
    novelty: float  # distance to the nearest type's training flights (`novelty`)
    beam_spacing_ratio: float | None  # its Mid-360 beam spacing over the training rig's (`rig`)
    other_rig: bool  # that ratio lies farther out than any training flight's
    unknown: bool  # novel or from another rig: no type is claimed


def flight_scores(probabilities: np.ndarray) -> np.ndarray:
    """(classes,) mean log-probability of each class over a flight's frames."""
    return np.log(np.maximum(probabilities, 1e-6)).mean(axis=0)


def flight_shares(scores: np.ndarray, temperature: float) -> np.ndarray:
    share = np.exp((scores - scores.max()) / temperature)
    return share / share.sum()


def flight_class(model: TypeClassifier, features: np.ndarray, spacing: BeamSpacing = NO_SPACING
                 ) -> tuple[np.ndarray, FlightClass]:
    """Per-frame probabilities and the flight's class: the largest mean log-probability over its
    frames, unless the flight is novel or its beam spacing is another rig's."""
    probabilities = frame_probabilities(model, features)
    scores = flight_scores(probabilities)
    share = flight_shares(scores, float(model.flight_temperature))
    best = int(np.argmax(scores))
    distance = novelty(flight_summary(model, features), model.novelty_centroids.numpy(),
                       model.novelty_covariance.numpy())
    log_spacing, between_sd, standard_error = (float(v) for v in model.rig_reference)
    rig = RigReference(log_spacing, between_sd, standard_error, flights=0)
    ratio = spacing_ratio(spacing, rig)
    elsewhere = other_rig(spacing, rig)
    return probabilities, FlightClass(best, round(float(share[best]), 4), round(distance, 4),
                                      None if ratio is None else round(ratio, 4), elsewhere,
                                      bool(distance > float(model.novelty_threshold)) or elsewhere)


@dataclass(frozen=True)
class FlightTypes:
    """A flight's per-frame class probabilities and its class."""

    frame_probabilities: np.ndarray  # (T, classes), rows in time order
    flight: FlightClass


@dataclass(frozen=True)
class FlightEvidence:
    features: np.ndarray  # (T, len(params.features))
    beam_spacing: BeamSpacing


def flight_evidence(batch: SampleBatch, rows: np.ndarray, prior_m: np.ndarray, params: ClassifierParams
                    ) -> FlightEvidence:
    """Features of one flight's frames and its beam spacing, along its classical track (no
    ground truth used)."""
    track = candidate_track(batch, rows, prior_m, params.track, causal=False)
    return FlightEvidence(
        frame_features(batch, rows, track.position_m, track.velocity_mps, batch.stamp_ns[rows], params),
        beam_spacing(batch, rows, track.position_m, params.rig_min_hits, NEAR_M))


def classify_flights(model: TypeClassifier, batch: SampleBatch, flights: dict[str, np.ndarray], prior_m: np.ndarray,
                     params: ClassifierParams) -> dict[str, FlightTypes]:
    out = {}
    for name, rows in flights.items():
        evidence = flight_evidence(batch, rows, prior_m, params)
        probabilities, flight = flight_class(model, evidence.features, evidence.beam_spacing)
        out[name] = FlightTypes(probabilities, flight)
    return out


def matching_flights(sequences: dict[str, np.ndarray], drones: dict[str, str | None], patterns: list[str]
                     ) -> dict[str, np.ndarray]:
    """The flights whose name glob-matches, or whose drone type equals, one of `patterns`."""
    import fnmatch

    return {name: rows for name, rows in sequences.items()
            if any(fnmatch.fnmatch(name, p) or drones.get(name) == p for p in patterns)}


@dataclass(frozen=True)
class TrainingSet:
    features: np.ndarray  # (N, len(params.features))
    labels: np.ndarray  # (N,) index into the classes
    flight_index: np.ndarray  # (N,) index into `flights`
    flights: list[str]
    beam_spacings: list[BeamSpacing]  # per flight


def training_set(batch: SampleBatch, prior_m: np.ndarray, params: ClassifierParams) -> TrainingSet:
    """Frame features and labels of the training flights (those of a listed class)."""
    flights = matching_flights(sequences_of(batch), flight_drones(batch), params.train_flights)
    xs, ys, used, spacing = [], [], [], []
    for name, rows in flights.items():
        drone = batch.drone[rows[0]]
        if drone not in params.classes:
            continue
        evidence = flight_evidence(batch, rows, prior_m, params)
        xs.append(evidence.features)
        spacing.append(evidence.beam_spacing)
        ys.append(np.full(len(rows), params.classes.index(drone)))
        used.append(name)
    if not xs:
        raise InputError(f"no training flight for the classifier matches {params.train_flights}; check params "
                         "train.variants.<name>.classifier.train_flights")
    index = np.concatenate([np.full(len(x), k) for k, x in enumerate(xs)])
    return TrainingSet(np.concatenate(xs), np.concatenate(ys), index, used, spacing)


def flight_drones(batch: SampleBatch) -> dict[str, str | None]:
    return {name: batch.drone[rows[0]] for name, rows in sequences_of(batch).items()}
