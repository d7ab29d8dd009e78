"""The drone-type classifier's features have known answers on drawn hits."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.config import ClassifierParams
from pipeline.learning.classify import (
    SensorHits,
    _spread,
    beam_axes,
    calibration_error,
    fit_temperature,
    flight_class,
    frame_features,
    frame_weights,
    log_rate,
    train_classifier,
)

FEATURE_NAMES = ClassifierParams().features
WIDTH = 10  # features of the synthetic flights below: any width serves the classifier

WINDOW = 100_000  # every frame's window is the whole draw


@pytest.mark.parametrize("rate", [150.0, 450.0, 2000.0])
@pytest.mark.parametrize("band_m", [(3.0, 8.0), (8.0, 20.0), (14.0, 30.0)])
def test_hit_rate_is_recovered_at_every_range_despite_truncation_and_padding(rate, band_m):
    """hits ~ Poisson(rate / r^2); only frames with >= 3 hits reach the shards, counts above
    the padding (64) are cut: the estimate is the rate, not where the flight was."""
    rng = np.random.default_rng(7)
    range_m = rng.uniform(*band_m, 10_000)
    hits = rng.poisson(rate / range_m**2)
    censored = hits >= 64
    seen = np.where(hits >= 3, np.minimum(hits, 64), 0)
    if (seen > 0).sum() < 30:
        pytest.skip("too few frames see the drone at this rate and range to estimate it")
    estimate = np.exp(log_rate(SensorHits(seen, censored, 3), range_m, WINDOW))
    assert np.allclose(estimate, estimate[0])
    assert estimate[0] == pytest.approx(rate, rel=0.1)
    # what the truncation and the cap do to the naive estimate (mean of hits x r^2 over the
    # frames that saw it), where they matter
    naive = float((seen * range_m**2)[seen > 0].mean())
    if band_m[0] >= 8.0 and rate <= 450.0:
        assert naive > 1.3 * rate


def test_a_window_without_a_sighting_has_no_rate():
    hits = np.zeros(50, np.int64)
    hits[:5] = 4
    estimate = log_rate(SensorHits(hits, np.zeros(50, bool), 1), np.full(50, 5.0), window_frames=10)
    assert np.isfinite(estimate[:15]).all() and np.isnan(estimate[16:]).all()


def test_spread_of_a_uniform_body_is_its_size_over_sqrt12_whatever_the_hit_count():
    rng = np.random.default_rng(3)
    size_m = np.array([0.35, 0.35, 0.20])
    sum_sq, dof = [], []
    for n in rng.integers(2, 8, 400):  # few hits per frame: a per-frame max-min extent would shrink
        pts = rng.uniform(-0.5, 0.5, (n, 3)) * size_m
        sum_sq.append(((pts - pts.mean(axis=0))[:, 2] ** 2).sum())
        dof.append(n - 1)
    spread = _spread(np.array(sum_sq), np.array(dof, float), WINDOW)
    assert spread[0] == pytest.approx(0.20 / np.sqrt(12), rel=0.06)


def test_temperature_undoes_overconfident_logits():
    """Labels drawn from softmax(z); the model reports 4 z: the fitted temperature is ~4."""
    rng = np.random.default_rng(0)
    z = rng.normal(0, 1.5, (20_000, 4))
    p = np.exp(z) / np.exp(z).sum(axis=1, keepdims=True)
    labels = np.array([rng.choice(4, p=row) for row in p])
    assert fit_temperature(4 * z, labels) == pytest.approx(4.0, rel=0.1)
    assert fit_temperature(z, labels) == pytest.approx(1.0, rel=0.1)


def test_calibration_error_is_zero_when_confidence_is_the_hit_rate_and_the_gap_otherwise():
    rng = np.random.default_rng(1)
    confidence = rng.uniform(0.25, 1.0, 200_000)
    assert calibration_error(confidence, rng.random(len(confidence)) < confidence) < 0.01
    sure = np.full(1000, 0.9)
    assert calibration_error(sure, np.arange(1000) % 2 == 0) == pytest.approx(0.4)


def _flights(rng: np.random.Generator, per_class: int, frames: int = 40):
    """Frames of flights of four types: features around a type's centre, a flight's own offset."""
    centres = rng.normal(0.0, 3.0, (4, WIDTH))
    features, labels, index = [], [], []
    for f in range(4 * per_class):
        c = f % 4
        look = centres[c] + rng.normal(0, 0.3, WIDTH)
        features.append(look + rng.normal(0, 0.5, (frames, WIDTH)))
        labels.append(np.full(frames, c))
        index.append(np.full(frames, f))
    return np.concatenate(features), np.concatenate(labels), np.concatenate(index), centres


def test_a_flight_unlike_every_type_is_unknown_and_one_like_a_type_is_that_type():
    """Held out, each training flight lies near its type: the threshold is the largest of those
    distances; a new flight of a type is classified, one 10 spreads off every type is unknown,
    and one missing a feature in every frame (NaN: read as the training mean) is not."""
    rng = np.random.default_rng(5)
    features, labels, index, centres = _flights(rng, per_class=4)
    model, _, calibration = train_classifier(features, labels, 4, ClassifierParams(epochs=15, hidden_size=16), index)
    assert calibration is not None and calibration.flights == 16 and calibration.novelty_flights == 16
    assert calibration.flight_accuracy == 1.0
    assert calibration.novelty_threshold is not None and 0 < calibration.novelty_threshold < 10
    for c in range(4):
        new = centres[c] + rng.normal(0, 0.5, (40, WIDTH))
        _, flight = flight_class(model, new)
        assert (flight.index, flight.unknown, flight.confidence > 0.9) == (c, False, True)
        new[:, 0] = np.nan
        assert not flight_class(model, new)[1].unknown
    far = centres[1] + 10 * 3.0 + rng.normal(0, 0.5, (40, WIDTH))
    _, flight = flight_class(model, far)
    assert flight.unknown and flight.novelty > 10


def test_with_too_few_flights_of_a_type_nothing_is_measured_for_novelty_and_nothing_is_unknown():
    """Two flights of one type and one of another: no held-out flight keeps two more of its type,
    so no distance is measured and no threshold set (one measured against another type's centroid
    would set a meaningless one)."""
    rng = np.random.default_rng(6)
    features, labels, index, centres = _flights(rng, per_class=2)
    keep = np.isin(index, [0, 4, 1])  # type 0 twice, type 1 once
    model, _, calibration = train_classifier(features[keep], labels[keep], 4, ClassifierParams(epochs=5), index[keep])
    assert calibration is not None and calibration.novelty_flights == 0 and calibration.novelty_threshold is None
    assert not flight_class(model, centres[1] + 10 * 3.0 + np.zeros((40, WIDTH)))[1].unknown


def test_held_out_flights_temper_a_flight_confidence_that_frames_alone_overstate():
    """Two types whose flights overlap: the frames of one flight agree with each other, so the
    untempered flight share is near 1 for flights that are often wrong; held out, about one
    flight in four is wrong, and tempering brings the flights' calibration error down (the
    temperature minimises the held-out cross-entropy, so a lower calibration error is a check)."""
    rng = np.random.default_rng(2)
    centres = np.zeros((2, WIDTH))
    centres[1, 0] = 1.0
    features, labels, index = [], [], []
    for f in range(20):
        look = centres[f % 2] + rng.normal(0, 0.6, WIDTH) * (np.arange(WIDTH) == 0)
        features.append(look + rng.normal(0, 0.1, (30, WIDTH)))
        labels.append(np.full(30, f % 2))
        index.append(np.full(30, f))
    _, _, calibration = train_classifier(np.concatenate(features), np.concatenate(labels), 2,
                                         ClassifierParams(epochs=15, hidden_size=16), np.concatenate(index))
    assert calibration is not None and 0.5 < calibration.flight_accuracy < 1.0
    assert calibration.flight_ece < calibration.flight_ece_untempered - 0.05


def test_frames_the_lidar_saw_count_only_points_on_the_drone_where_the_truth_is():
    from pipeline.evaluation.classification import frames_lidar_saw
    from tests.test_association import clutter_world

    batch = clutter_world(12, 0)
    rows = np.arange(12)
    assert frames_lidar_saw(batch, rows) == 0  # radar and cluster centroids are not LiDAR points
    for i, offset_m in ((3, 0.5), (7, 1.4), (9, 2.0), (10, 0.0)):
        batch.lidar_points[i, 0] = batch.gt_position_m[i] + torch.tensor([offset_m, 0.0, 0.0])
        batch.lidar_mask[i, 0] = True
    batch.gt_valid[10] = False  # on the drone, but no truth to say so
    assert frames_lidar_saw(batch, rows) == 2
    assert frames_lidar_saw(batch, rows, within_m=2.5) == 3


def _grid_hits(batch, i: int, centre_m: np.ndarray, pitch_rad: float, n: int = 5) -> None:
    """n x n Mid-360 hits on the drone, `pitch_rad` apart as seen from the rig."""
    r = float(np.linalg.norm(centre_m))
    u = centre_m / r
    e1 = np.cross(u, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    steps = (np.arange(n) - (n - 1) / 2) * pitch_rad
    a, b = np.meshgrid(steps, steps)
    directions = u + a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2  # a square grid on the tangent plane
    points = r * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    batch.lidar_points[i, : len(points)] = torch.as_tensor(points, dtype=torch.float32)
    batch.lidar_mask[i] = False
    batch.lidar_mask[i, : len(points)] = True


def test_the_beam_spacing_is_the_pitch_of_the_hits_and_sparse_frames_say_nothing():
    from pipeline.learning.rig import MIN_FRAMES, beam_spacing
    from tests.test_association import clutter_world

    n = MIN_FRAMES + 2
    batch = clutter_world(n, 0)
    batch.lidar_points, batch.lidar_mask = torch.zeros(n, 32, 3), torch.zeros(n, 32, dtype=torch.bool)
    position = batch.gt_position_m.numpy().astype(np.float64)
    for i in range(MIN_FRAMES):
        _grid_hits(batch, i, position[i], 0.012, n=5)
    _grid_hits(batch, MIN_FRAMES, position[MIN_FRAMES], 0.05, n=2)  # 4 hits: too few to read the beams from
    rows = np.arange(n)
    spacing = beam_spacing(batch, rows, position, min_hits=8, near_m=1.5)
    assert spacing.frames == MIN_FRAMES and np.exp(spacing.log_rad) == pytest.approx(0.012, rel=0.02)
    assert spacing.standard_error < 0.01  # every frame reads the same pitch
    short = beam_spacing(batch, rows[1:], position[1:], min_hits=8, near_m=1.5)  # one measuring frame too few
    assert short.frames == MIN_FRAMES - 1 and np.isnan(short.log_rad)


def test_a_flight_from_a_rig_with_twice_the_beams_is_unknown_and_one_from_the_same_rig_is_not():
    """Training flights' spacing scatters 5 % around 13.7 mrad, each read to 3 %; twice the rows
    give 1/sqrt(2) of it."""
    from pipeline.learning.rig import NO_SPACING, BeamSpacing, fit_rig, other_rig

    rng = np.random.default_rng(4)
    spacings = [BeamSpacing(float(np.log(0.0137) + rng.normal(0, 0.05)), 0.03, 40) for _ in range(12)]
    spacings[3] = NO_SPACING  # a flight with no near frame measures nothing
    rig = fit_rig(spacings)
    assert rig.flights == 11 and 0.0 <= rig.between_sd < 0.1

    def flight(ratio: float, error: float = 0.03) -> BeamSpacing:
        return BeamSpacing(float(np.log(0.0137 * ratio)), error, 40)

    assert not other_rig(flight(1.08), rig) and not other_rig(flight(0.93), rig)
    assert other_rig(flight(1 / np.sqrt(2)), rig)
    assert not other_rig(flight(1 / np.sqrt(2), error=0.2), rig)  # a flight read too loosely to say
    assert not other_rig(NO_SPACING, rig)
    assert np.isnan(fit_rig(spacings[:2]).log_spacing)  # two flights: no check
    features, labels, index, centres = _flights(rng, per_class=3)
    model, _, calibration = train_classifier(features, labels, 4, ClassifierParams(epochs=5), index, spacings)
    assert calibration is not None and calibration.rig_flights == 11
    same = centres[2] + rng.normal(0, 0.5, (40, WIDTH))
    assert not flight_class(model, same, flight(1.02))[1].unknown
    _, result = flight_class(model, same, flight(0.70))
    assert result.unknown and result.other_rig and result.beam_spacing_ratio == pytest.approx(0.70, rel=0.1)


def _planted_flight(rng: np.random.Generator, face_m: tuple[float, float], frames: int = 60, range_m: float = 6.0):
    """A drone hovering `range_m` from the rig (azimuth and height drawn per flight) whose Mid-360
    hits lie uniformly on its sensor-facing face, `face_m` = (across the beam, vertical) metres,
    2 cm range noise, Poisson(12) hits a frame; the track is the body centre."""
    from tests.test_association import clutter_world

    batch = clutter_world(frames, int(rng.integers(1 << 30)))
    pad = 64
    batch.lidar_points, batch.lidar_mask = torch.zeros(frames, pad, 3), torch.zeros(frames, pad, dtype=torch.bool)
    batch.lidar_avia_count = torch.zeros(frames, dtype=torch.int64)
    azimuth, elevation = rng.uniform(-np.pi, np.pi), rng.uniform(0.1, 0.6)
    centre = range_m * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                 np.sin(elevation)])
    axes = beam_axes(centre)
    for i in range(frames):
        n = min(int(rng.poisson(12)), pad - 1)
        face = rng.uniform(-0.5, 0.5, (n, 2)) * np.asarray(face_m)
        points = centre + face[:, :1] * axes[0] + face[:, 1:] * axes[1] + rng.normal(0, 0.02, (n, 1)) * axes[2]
        batch.lidar_points[i, :n] = torch.as_tensor(points, dtype=torch.float32)
        batch.lidar_mask[i, :n] = True
    position = np.repeat(centre[None], frames, axis=0)
    return batch, position


def test_two_planted_shapes_of_equal_area_at_equal_range_are_told_apart_by_their_hits():
    """A wide flat body (0.40 x 0.10 m) and a narrow tall one (0.10 x 0.40 m), the same area at the
    same range: the same hit rate, so only the hits' extent across the beam and vertically tells
    them. Trained on four flights of each, every held-out training flight and every new flight
    gets its shape."""
    rng = np.random.default_rng(11)
    params = ClassifierParams(hidden_size=16)

    def flight(shape: int) -> np.ndarray:
        batch, position = _planted_flight(rng, ((0.40, 0.10), (0.10, 0.40))[shape])
        rows = np.arange(len(batch))
        return frame_features(batch, rows, position, np.zeros_like(position), batch.stamp_ns, params)

    features, labels, index = [], [], []
    for f in range(8):
        features.append(flight(f % 2))
        labels.append(np.full(len(features[-1]), f % 2))
        index.append(np.full(len(features[-1]), f))
    x = np.concatenate(features)
    rate = list(FEATURE_NAMES).index("log_mid360_rate")
    wide, tall = x[np.concatenate(labels) == 0, rate], x[np.concatenate(labels) == 1, rate]
    assert abs(float(wide.mean() - tall.mean())) < 0.15  # equal area, equal range: the count says nothing
    across = list(FEATURE_NAMES).index("mid360_across_m")
    assert float(x[np.concatenate(labels) == 0, across].mean()) == pytest.approx(0.40 / np.sqrt(12), rel=0.1)
    model, _, calibration = train_classifier(x, np.concatenate(labels), 2, params, np.concatenate(index))
    assert calibration is not None and calibration.flights == 8 and calibration.flight_accuracy == 1.0
    for shape in (0, 1, 0, 1):
        _, result = flight_class(model, flight(shape))
        assert result.index == shape and result.confidence > 0.9


def test_every_flight_of_a_type_weighs_the_same_and_every_type_the_same_whatever_their_frames():
    labels = np.array([0] * 400 + [0] * 100 + [1] * 50 + [2] * 30 + [2] * 30 + [2] * 60)
    index = np.array([0] * 400 + [1] * 100 + [2] * 50 + [3] * 30 + [4] * 30 + [5] * 60)
    w = frame_weights(labels, index, classes=4)  # type 3 has no flight: three types share the weight
    per_flight = np.array([w[index == f].sum() for f in range(6)])
    assert per_flight == pytest.approx(np.array([1 / 2, 1 / 2, 1, 1 / 3, 1 / 3, 1 / 3]) * len(w) / 3)
    assert w.mean() == pytest.approx(1.0)
