"""The drone-type classifier's features have known answers on drawn hits."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.learning.classify import SensorHits, _spread, fit_temperature, log_rate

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
