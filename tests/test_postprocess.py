"""Gap filling, the paper's post-processing and track velocity (pipeline/tracking/postprocess.py)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.tracking.postprocess import fill_gaps, fix_outliers, hold_gaps, moving_average, track_velocity


def test_outlier_fix_smoothing_and_gap_filling():
    t = np.linspace(0, 1, 11)[:, None]
    line = np.hstack([t, 2 * t, 0 * t])
    spiky = line.copy()
    spiky[5] += [0, 0, 10]
    fixed, count = fix_outliers(spiky, jump_m=2.0)
    assert count == 1
    np.testing.assert_allclose(fixed, line, atol=1e-12)
    np.testing.assert_allclose(moving_average(line, 5), line, atol=1e-12)  # a line is its own average
    stamps = np.array([0, 1, 2, 4]) * 10**9
    pos = np.array([[0, 0, 0], [9, 9, 9], [2, 0, 0], [4, 0, 0]], float)
    known = np.array([True, False, True, True])
    np.testing.assert_allclose(fill_gaps(stamps, pos, known)[1], [1, 0, 0])  # offline: interpolated
    np.testing.assert_allclose(hold_gaps(pos, known, np.zeros(3))[1], [0, 0, 0])  # causal: held
    assert hold_gaps(pos, ~known, np.array([7.0, 7, 7]))[0].tolist() == [7, 7, 7]  # the prior before any


@pytest.mark.parametrize("causal", [True, False])
def test_track_velocity_of_a_single_frame_is_zero(causal):
    assert track_velocity(np.array([5]), np.ones((1, 3)), causal).tolist() == [[0.0, 0.0, 0.0]]
