"""The one motion model (pipeline/tracking/motion.py) and the one detections record
(pipeline/tracking/detections.py) that every tracker reads."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.tracking.detections import Detections
from pipeline.tracking.motion import MotionModel, taylor_term

DTS_S = np.random.default_rng(0).uniform(0.0, 0.5, 2000)


def test_constant_velocity_blocks_are_the_closed_forms_bit_for_bit():
    """Order 2 gives exactly the Kalman baseline's former per-axis transition and white-acceleration
    noise (dt^4/4, dt^3/2, dt^2 by multiplication): unifying the models moved no bit."""
    model = MotionModel(order=2, noise=2.0)
    q = 2.0 * 2.0
    for dt in DTS_S.tolist():
        dt2 = dt * dt
        np.testing.assert_array_equal(model.transition(dt), np.array([[1.0, dt], [0.0, 1.0]]))
        np.testing.assert_array_equal(model.process_noise(dt),
                                      q * np.array([[dt2 * dt2 / 4, dt2 * dt / 2], [dt2 * dt / 2, dt2]]))


def test_taylor_term_multiplies_up_and_agrees_on_arrays_and_scalars():
    for k in range(5):
        expected = np.array([np.prod([dt / i for i in range(1, k + 1)]) for dt in DTS_S])
        np.testing.assert_allclose(taylor_term(DTS_S, k), expected, rtol=1e-15)
        np.testing.assert_array_equal(np.broadcast_to(taylor_term(DTS_S, k), DTS_S.shape),
                                      [taylor_term(dt, k) for dt in DTS_S.tolist()])


@pytest.mark.parametrize("order", [2, 3])
def test_the_transition_moves_a_constant_derivative_state_exactly_and_composes(order):
    model = MotionModel(order=order, noise=1.0)
    state = np.array([3.0, -2.0, 0.5][:order])  # p, v (, a)
    t = 0.75
    position = state[0] + state[1] * t + (state[2] * t * t / 2 if order == 3 else 0.0)
    assert model.transition(t)[0] @ state == pytest.approx(position, rel=1e-15)
    np.testing.assert_allclose(model.transition(0.25) @ model.transition(0.5), model.transition(t), rtol=1e-15)
    q = model.process_noise(0.1)
    np.testing.assert_array_equal(q, q.T)
    assert np.linalg.eigvalsh(q).min() >= -1e-18  # rank 1: one white derivative drives it


def test_age_variance_grows_with_age_and_is_zero_for_a_fresh_point():
    for order in (2, 3):
        pos_var, vel_var = MotionModel(order=order, noise=4.0).age_variance(np.array([0.0, 0.1, 0.5]))
        assert pos_var[0] == 0.0 and vel_var[0] == 0.0
        assert np.all(np.diff(pos_var) > 0) and np.all(np.diff(vel_var) > 0)


def test_detections_keep_their_doppler_and_cluster_flags_when_selected_and_extended():
    radar = Detections(np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]]), np.full((3, 3), 0.25),
                       doppler_mps=np.array([-1.0, -3.0]), doppler_dir=np.tile([1.0, 0, 0], (2, 1)),
                       doppler_var=np.full(2, 0.09), doppler_of=np.array([0, 2]))
    cluster = Detections(np.array([[9.0, 0, 0]]), np.full((1, 3), 0.04), from_cluster=np.ones(1, bool),
                         drone_probability=np.array([0.8]))
    assert radar.position_age_s.tolist() == [0.0] * 3 and not radar.from_cluster.any()  # defaults fill
    both = radar.extended(cluster)
    assert both.from_cluster.tolist() == [False, False, False, True]
    assert both.drone_probability.tolist() == [0.0, 0.0, 0.0, 0.8]
    kept = both.only(np.array([False, True, True, True]))  # the first radar point and its Doppler go
    assert kept.positions_m[:, 0].tolist() == [2.0, 3.0, 9.0]
    assert kept.doppler_mps.tolist() == [-3.0] and kept.doppler_of.tolist() == [1]  # still point 3.0
    assert kept.from_cluster.tolist() == [False, False, True]
    assert bool(Detections()) is False and bool(kept)


def test_the_decay_is_exp_by_multiplications_and_the_decaying_velocity_composes():
    import math

    from pipeline.tracking.motion import decay

    for x in [0.0, 1e-9, 0.05, 0.5, 0.51, 1.0, 3.0, 20.0]:
        assert decay(x) == pytest.approx(math.exp(-x), rel=1e-13, abs=1e-300)
    model = MotionModel(order=2, noise=1.0, velocity_decay_s=2.0)
    np.testing.assert_allclose(model.transition(0.25) @ model.transition(0.5), model.transition(0.75), rtol=1e-14)
    state = np.array([1.0, 2.0])  # p, v: it comes to rest velocity x time constant on
    np.testing.assert_allclose(model.transition(1e3) @ state, [1.0 + 2.0 * 2.0, 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="order-2"):
        MotionModel(order=3, noise=1.0, velocity_decay_s=2.0)
