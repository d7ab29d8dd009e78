"""Ground truth at the reference stamps (pipeline/recording/align.py)."""

from __future__ import annotations

import numpy as np

from pipeline.config import GtMode
from pipeline.recording.align import truth_at_stamps

MS = 1_000_000


def test_labels_interpolate_between_two_ground_truth_samples():
    gt_ns = np.array([0, 200, 400, 1000]) * MS  # 5 Hz, then a 600 ms gap
    gt = np.array([[0.0, 0, 0], [2.0, 0, 0], [4.0, 2, 0], [10.0, 2, 0]])
    ref = np.array([-50, 0, 50, 300, 700, 1100]) * MS
    truth = truth_at_stamps(ref, gt_ns, gt, GtMode.interpolate, max_gap_ns=250 * MS, tolerance_ns=100 * MS)
    assert truth.valid.tolist() == [False, True, True, True, False, False]  # not before, across the gap, after
    np.testing.assert_allclose(truth.xyz_m[2], [0.5, 0, 0])
    np.testing.assert_allclose(truth.xyz_m[3], [3.0, 1, 0])
    assert truth.interpolated_rows == 2
    nearest = truth_at_stamps(ref, gt_ns, gt, GtMode.nearest, max_gap_ns=250 * MS, tolerance_ns=100 * MS)
    np.testing.assert_allclose(nearest.xyz_m[2], [0, 0, 0])  # the sample 50 ms earlier, not 0.5 m on
