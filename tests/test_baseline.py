"""The LiDAR-only Kalman baseline and its track management (pipeline/tracking/baseline.py)."""

from __future__ import annotations

import numpy as np

from pipeline.config import KalmanParams
from pipeline.tracking.baseline import track
from pipeline.tracking.detections import Detections


def _cluster(xyz, prob=0.9):
    return Detections(np.atleast_2d(xyz).astype(float), np.full((1, 3), 0.3**2), from_cluster=np.ones(1, bool),
                      drone_probability=np.full(1, prob))


def _avia(xyz):
    return Detections(np.atleast_2d(xyz).astype(float), np.full((1, 3), 0.5**2))


def test_kalman_tracks_constant_velocity_reports_its_velocity_and_ignores_clutter():
    stamps = (np.arange(60) * 0.1 * 1e9).astype(np.int64)
    truth = np.stack([np.arange(60) * 0.2, np.zeros(60), np.full(60, 5.0)], 1)  # 2 m/s along x
    cands = [_cluster(truth[i]) for i in range(60)]
    cands[30] = _cluster([40.0, 40.0, 40.0])  # clutter instead of the drone
    for i in range(35, 40):
        cands[i] = Detections()  # missed frames: coast
    causal, offline = track(stamps, cands, np.zeros(3), KalmanParams())
    assert causal.confirmed[3:].all() and not causal.confirmed[:2].any()  # 3 of 5 confirms
    assert np.abs(causal.position_m[10:] - truth[10:]).max() < 0.3
    np.testing.assert_allclose(causal.velocity_mps[15:, 0], 2.0, atol=0.3)  # its own velocity state
    assert np.abs(offline.position_m - truth).max() < 0.2  # RTS over the whole track, start included


def test_kalman_reseeds_after_locking_onto_a_bird():
    """The drone is missed for 3 s while a bird shows in the Avia; the tracker locks onto the
    bird. When the LSTM's kept clusters return on the drone, it must leave the bird."""
    stamps = (np.arange(120) * 0.1 * 1e9).astype(np.int64)
    drone = np.stack([np.full(120, 10.0), np.arange(120) * 0.05, np.full(120, 4.0)], 1)
    bird = np.stack([np.full(120, -6.0), np.full(120, 3.0), 12.0 + np.arange(120) * 0.02], 1)
    cands = [_cluster(drone[i]) for i in range(20)]
    cands += [_avia(bird[i]) for i in range(20, 50)]  # drone missed; only the bird overhead
    cands += [Detections(np.stack([drone[i], bird[i]]), np.array([[0.3**2] * 3, [0.5**2] * 3]),
                         from_cluster=np.array([True, False]), drone_probability=np.array([0.9, 0.0]))
              for i in range(50, 120)]  # both seen from here on
    causal, offline = track(stamps, cands, np.zeros(3), KalmanParams())
    assert causal.seeds >= 3  # the drone, the bird, the drone again
    assert np.linalg.norm(causal.position_m[45:50] - bird[45:50], axis=1).max() < 1.0  # it did lock on
    late = slice(70, 120)  # within 2 s of the drone's return the track is back on it
    assert np.linalg.norm(causal.position_m[late] - drone[late], axis=1).max() < 0.5
    assert np.linalg.norm(offline.position_m[late] - drone[late], axis=1).max() < 0.5
