"""The evaluation: truth at the frame stamps, metrics and their intervals, the sanity rows,
the Kalman baseline's track management, and the score stage's contract."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from pipeline.config import GtMode, KalmanParams, ScoreParams, train_variant
from pipeline.evaluation.metrics import Resampler, errors
from pipeline.recording.align import truth_at_stamps
from pipeline.tracking.baseline import FrameCandidates, track
from pipeline.tracking.postprocess import fill_gaps, fix_outliers, hold_gaps, moving_average, track_velocity
from stages import score
from stages import train as train_stage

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


def test_metric_with_other_truth_stamps_and_a_moving_drone():
    """Ground truth at 5 Hz on its own clock, frames at 10 Hz with an offset, 3 m/s along x:
    a perfect track scores 0 m and 0 m/s, and a 1 m offset scores exactly 1 m."""
    velocity = np.array([3.0, -1.0, 0.5])
    gt_ns = (np.arange(0, 10_000, 200) + 37) * MS
    gt = (gt_ns / 1e9)[:, None] * velocity
    frames_ns = np.arange(1000, 9000, 100) * MS
    truth = truth_at_stamps(frames_ns, gt_ns, gt, GtMode.interpolate, 250 * MS, 100 * MS)
    assert truth.valid.all()
    perfect = (frames_ns / 1e9)[:, None] * velocity
    np.testing.assert_allclose(errors(perfect, truth.xyz_m), 0, atol=1e-9)
    for causal in (True, False):
        np.testing.assert_allclose(errors(track_velocity(frames_ns, perfect, causal), truth.velocity_mps), 0,
                                   atol=1e-9)
    np.testing.assert_allclose(errors(perfect + [0, 1, 0], truth.xyz_m), 1.0)


def test_block_bootstrap_interval_covers_the_true_rmse_in_most_seeds():
    """AR(1) errors (correlated like a tracker's, 10 Hz) with a known stationary RMSE."""
    phi, sigma = 0.9, 1.0
    true_rmse = sigma / np.sqrt(1 - phi**2)
    covered = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        flights = []
        for _ in range(3):
            e = np.zeros(400)
            e[0] = rng.normal(0, true_rmse)
            for t in range(1, 400):
                e[t] = phi * e[t - 1] + rng.normal(0, sigma)
            flights.append(np.abs(e))
        lo, hi = Resampler([400] * 3, [20] * 3, 500, seed).rmse_interval(flights)
        covered += lo <= true_rmse <= hi
    assert covered >= 32  # nominal 95 %; at least 80 % of 40 seeds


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


def _cluster(xyz, prob=0.9):
    return FrameCandidates(np.atleast_2d(xyz).astype(float), np.full(1, 0.3), np.ones(1, bool), np.full(1, prob))


def _avia(xyz):
    return FrameCandidates(np.atleast_2d(xyz).astype(float), np.full(1, 0.5), np.zeros(1, bool), np.zeros(1))


def test_kalman_tracks_constant_velocity_reports_its_velocity_and_ignores_clutter():
    stamps = (np.arange(60) * 0.1 * 1e9).astype(np.int64)
    truth = np.stack([np.arange(60) * 0.2, np.zeros(60), np.full(60, 5.0)], 1)  # 2 m/s along x
    cands = [_cluster(truth[i]) for i in range(60)]
    cands[30] = _cluster([40.0, 40.0, 40.0])  # clutter instead of the drone
    for i in range(35, 40):
        cands[i] = FrameCandidates.empty()  # missed frames: coast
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
    cands += [FrameCandidates(np.stack([drone[i], bird[i]]), np.array([0.3, 0.5]), np.array([True, False]),
                              np.array([0.9, 0.0])) for i in range(50, 120)]  # both seen from here on
    causal, offline = track(stamps, cands, np.zeros(3), KalmanParams())
    assert causal.seeds >= 3  # the drone, the bird, the drone again
    assert np.linalg.norm(causal.position_m[45:50] - bird[45:50], axis=1).max() < 1.0  # it did lock on
    late = slice(70, 120)  # within 2 s of the drone's return the track is back on it
    assert np.linalg.norm(causal.position_m[late] - drone[late], axis=1).max() < 0.5
    assert np.linalg.norm(offline.position_m[late] - drone[late], axis=1).max() < 0.5


def test_score_stage_writes_the_contract_tables_plots_and_submission(small_shards, tmp_path):
    models = tmp_path / "models"
    base = {"epochs": 2, "width": 32, "head_hidden": 16, "variants": {
        "fusion_paper": {"attention": "paper"}, "fusion_rmse": {"loss": "rmse"}, "radar_only": {"modalities": "radar"},
        "fusion_nll": {"radar_motion": True, "uncertainty": True, "reference_input": "range"},
        "temporal_causal": {"radar_motion": True, "temporal": {"bidirectional": False, "window_frames": 16}}}}
    for name in base["variants"]:
        train_stage.run(train_variant(base, name), small_shards, models / name, quiet=True)
    assert (models / "fusion_paper" / "curve.png").read_bytes()[:4] == b"\x89PNG"
    params = ScoreParams(bootstrap=ScoreParams().bootstrap.__class__(replicates=200))
    summary = score.run(params, small_shards, models, tmp_path / "out", metrics_path=tmp_path / "score.json",
                        report_path=tmp_path / "score.md", plots_dir=tmp_path / "plots")
    contract = json.loads((tmp_path / "score.json").read_text())
    assert contract["test_sequences"] == summary.test_sequences and len(contract["test_sequences"]) >= 1
    kinds = {r["kind"] for r in contract["methods"].values()}
    assert kinds == {"sanity", "baseline", "learned"}
    for name in ("constant", "hold_last_cluster", "hold_last_radar", "reference_only:causal", "kalman:causal",
                 "kalman:rts", "fusion_paper:causal", "fusion_paper:both", "radar_only:both", "fusion_rmse:none",
                 "candidates:smoother", "candidates:filter", "fusion_nll:smoother", "fusion_nll:filter",
                 "temporal_causal:gru"):
        r = contract["methods"][name]
        for key in ("position_rmse_m", "velocity_rmse_mps", "position_median_m", "position_p90_m",
                    "track_loss_share"):
            assert np.isfinite(r[key]), (name, key)
        assert r["position_rmse_ci95_lo_m"] <= r["position_rmse_m"] <= r["position_rmse_ci95_hi_m"], name
        assert r["velocity_rmse_ci95_lo_mps"] <= r["velocity_rmse_mps"] <= r["velocity_rmse_ci95_hi_mps"], name
        assert isinstance(r["causal"], bool)
    methods = contract["methods"]
    # causal end to end: neither the method nor its inputs look ahead; the kept Mid-360 clusters do
    assert all(methods[n]["causal"] for n in ("constant", "hold_last_radar", "radar_only:causal"))
    for name in ("kalman:causal", "fusion_nll:filter", "temporal_causal:gru", "hold_last_cluster"):
        assert methods[name]["estimator_causal"] and not methods[name]["causal"], name
    for name in ("kalman:rts", "fusion_nll:smoother", "radar_only:both"):
        assert not methods[name]["estimator_causal"] and not methods[name]["causal"], name
    assert methods["kalman:rts"]["velocity_source"] == "state"
    assert contract["methods"]["candidates:smoother"]["kind"] == "baseline"
    assert contract["methods"]["constant"]["velocity_source"] == "zero"
    assert set(contract["per_sequence"]["constant"]) == set(contract["test_sequences"])
    report = (tmp_path / "score.md").read_text()
    assert "## Verdict" in report and "Best sanity row" in report and "Table 2" in report
    rows = list(csv.reader((tmp_path / "out" / "mmaud_results.csv").open()))
    assert rows[0] == ["Sequence", "Timestamp", "Position", "Classification"]
    assert len(rows) - 1 == summary.coverage.samples
    assert rows[1][2].startswith("(") and rows[1][2].count(",") == 2 and len(rows[1][1].split(".")[1]) == 6
    assert sorted(p.name for p in (tmp_path / "plots").iterdir())[0].endswith(".png")


def test_radar_only_scores_do_not_move_when_the_lidar_points_do(small_shards, tmp_path):
    """A radar-only estimate sees no LiDAR anywhere: not in the network, its anchor or its gaps."""
    from pipeline.dataset import sequences_of
    from pipeline.evaluation.evaluate import PerFrame, per_frame_forms
    from pipeline.learning.model import has_evidence
    from pipeline.learning.train import predict
    from pipeline.records import MethodKind
    from stages.formats.models import load_model
    from stages.formats.shards import load_split

    base = {"epochs": 1, "width": 32, "head_hidden": 16, "variants": {"radar_only": {"modalities": "radar"}}}
    train_stage.run(train_variant(base, "radar_only"), small_shards, tmp_path / "radar_only", quiet=True)
    model, _ = load_model(tmp_path / "radar_only")
    batch = load_split(small_shards, "test")
    tracks = []
    for shift in (0.0, 25.0):
        moved = batch.select(np.arange(len(batch)))
        moved.lidar[:] = moved.lidar + shift
        moved.lidar_mask[:] = moved.lidar_mask if shift == 0 else ~moved.lidar_mask
        known = has_evidence(moved.lidar_mask, moved.radar_mask, model.config.modalities).numpy()
        est = PerFrame("radar_only", MethodKind.learned, "", predict(model, moved).astype(np.float64), known)
        tracks.append({m.name: m.position_m for m in per_frame_forms(est, moved, sequences_of(moved), np.zeros(3),
                                                                      ScoreParams())})
    for name in tracks[0]:
        np.testing.assert_array_equal(tracks[0][name], tracks[1][name], err_msg=name)


def test_errors_skip_frames_without_truth():
    truth = np.array([[0.0, 0, 0], [np.nan, np.nan, np.nan], [1.0, 0, 0]])
    assert errors(np.zeros((3, 3)), truth).tolist() == [0.0, 1.0]


@pytest.mark.parametrize("causal", [True, False])
def test_track_velocity_of_a_single_frame_is_zero(causal):
    assert track_velocity(np.array([5]), np.ones((1, 3)), causal).tolist() == [[0.0, 0.0, 0.0]]
