"""Fusion model, training, post-processing, Kalman baseline and the score stage."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from pipeline.config import FusionConfig, KalmanParams, ScoreParams, TrainParams, train_variant
from pipeline.metrics import trajectory_metrics
from pipeline.model import CrossAttention, FusionNet, masked_max
from pipeline.tracking import fill_gaps, fix_outliers, kalman_track, moving_average
from pipeline.train import predict, train, trainable
from stages import score
from stages import train as train_stage
from stages.formats.shards import load_split


def _inputs(b=4, nl=16, nr=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    lidar, radar = torch.randn(b, nl, 3, generator=g) * 3 + 10, torch.randn(b, nr, 3, generator=g) * 3 + 10
    lm = torch.arange(nl)[None] < torch.tensor([5, 16, 0, 3])[:, None]
    rm = torch.arange(nr)[None] < torch.tensor([2, 0, 4, 8])[:, None]
    return lidar * lm[..., None], lm, radar * rm[..., None], rm


@pytest.mark.parametrize("attention", ["paper", "token"])
@pytest.mark.parametrize("modalities", ["fusion", "lidar", "radar"])
def test_output_shapes(attention, modalities):
    model = FusionNet(FusionConfig(attention=attention, modalities=modalities)).eval()
    assert model(*_inputs()).shape == (4, 3)


@pytest.mark.parametrize("attention", ["paper", "token"])
def test_padding_values_change_nothing(attention):
    torch.manual_seed(0)
    model = FusionNet(FusionConfig(attention=attention)).eval()
    lidar, lm, radar, rm = _inputs()
    before = model(lidar, lm, radar, rm)
    garbage_l = torch.where(lm[..., None], lidar, torch.full_like(lidar, 1e4))
    garbage_r = torch.where(rm[..., None], radar, torch.full_like(radar, -7e3))
    torch.testing.assert_close(model(garbage_l, lm, garbage_r, rm), before)
    # and trimming the padding away entirely gives the same answer
    torch.testing.assert_close(model(lidar[:, :16], lm[:, :16], radar[:, :8], rm[:, :8]), before)


def test_masked_max_never_picks_padding_and_empty_pools_to_zero():
    x = torch.tensor([[[1.0], [5.0], [9.0]], [[-3.0], [-2.0], [100.0]]])
    mask = torch.tensor([[True, True, False], [False, False, False]])
    assert masked_max(x, mask).tolist() == [[5.0], [0.0]]


def test_paper_form_attention_with_one_key_is_the_value_projection():
    torch.manual_seed(1)
    att = CrossAttention(256)
    f_l, f_r = torch.randn(5, 256), torch.randn(5, 256)
    one = torch.ones(5, 1, dtype=torch.bool)
    torch.testing.assert_close(att(f_l, f_r.unsqueeze(1), one), att.v(f_r))


def test_tiny_model_overfits_a_tiny_shard_set(small_shards):
    batch = load_split(small_shards, "train")
    tiny = batch.select(trainable(batch)[:48])
    config = FusionConfig(width=64, head_hidden=32, dropout=0.0)
    model, curve = train(tiny, config, TrainParams(epochs=200, learning_rate=3e-3, batch_size=16,
                                                   validation_fraction=0.0))
    err = np.linalg.norm(predict(model, tiny) - tiny.target.numpy(), axis=1)
    assert curve[-1].train_loss < 0.25 * curve[0].train_loss
    assert np.median(err) < 0.6


def test_training_is_deterministic(small_shards):
    batch = load_split(small_shards, "train")
    sub = batch.select(trainable(batch)[:64])
    params = TrainParams(epochs=2, validation_fraction=0.0)
    a, _ = train(sub, FusionConfig(width=32, head_hidden=16), params)
    b, _ = train(sub, FusionConfig(width=32, head_hidden=16), params)
    for (ka, va), (_kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(va, vb), ka


def test_outlier_fix_and_smoothing():
    t = np.linspace(0, 1, 11)[:, None]
    line = np.hstack([t, 2 * t, 0 * t])
    spiky = line.copy()
    spiky[5] += [0, 0, 10]
    fixed, count = fix_outliers(spiky, jump_m=2.0)
    assert count == 1
    np.testing.assert_allclose(fixed, line, atol=1e-12)
    np.testing.assert_allclose(moving_average(line, 5), line, atol=1e-12)  # a line is its own average
    noisy = line + np.random.default_rng(0).normal(0, 0.1, line.shape)
    assert np.abs(moving_average(noisy, 5) - line).mean() < np.abs(noisy - line).mean()


def test_fill_gaps_interpolates_in_time():
    stamps = np.array([0, 1, 2, 4]) * 10**9
    pos = np.array([[0, 0, 0], [9, 9, 9], [2, 0, 0], [4, 0, 0]], float)
    filled = fill_gaps(stamps, pos, np.array([True, False, True, True]))
    np.testing.assert_allclose(filled[1], [1, 0, 0])


def test_kalman_tracks_constant_velocity_and_rejects_a_far_candidate():
    stamps = (np.arange(50) * 0.1 * 1e9).astype(np.int64)
    truth = np.stack([np.arange(50) * 0.2, np.zeros(50), np.full(50, 5.0)], 1)
    cands = [truth[i][None] for i in range(50)]
    cands[30] = np.array([[40.0, 40.0, 40.0]])  # clutter instead of the drone
    for i in range(35, 40):
        cands[i] = np.zeros((0, 3))  # missed frames: coast
    pos, ready = kalman_track(stamps, cands, KalmanParams())
    assert ready.all()
    assert np.abs(pos[10:] - truth[10:]).max() < 0.3


def test_metrics_on_a_known_offset():
    stamps = (np.arange(10) * 1e8).astype(np.int64)
    truth = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], 1)
    m = trajectory_metrics(stamps, truth + [0, 1, 0], stamps, truth, np.ones(10, bool))
    assert m.position_rmse_m == 1.0 and m.velocity_rmse_mps == 0.0 and m.pose_mse_m2 == 1.0


def test_score_stage_writes_tables_plots_and_submission(small_shards, tmp_path):
    models = tmp_path / "models"
    base = {"epochs": 2, "width": 32, "head_hidden": 16, "variants": {
        "fusion_paper": {"attention": "paper"}, "fusion_rmse": {"loss": "rmse"}, "lidar_only": {"modalities": "lidar"}}}
    for name in base["variants"]:
        train_stage.run(train_variant(base, name), small_shards, models / name, quiet=True)
    assert (models / "fusion_paper" / "curve.png").read_bytes()[:4] == b"\x89PNG"
    summary = score.run(ScoreParams(), small_shards, models, tmp_path / "out",
                        metrics_path=tmp_path / "score.json", report_path=tmp_path / "score.md")
    assert set(summary.results) == {"fusion_paper", "fusion_rmse", "lidar_only", "kalman_baseline"}
    for post in ("none", "smoothing", "outlier_fix", "both"):
        assert np.isfinite(summary.results["fusion_paper"][post].position_rmse_m)
    assert summary.coverage.samples == summary.coverage.with_points + summary.coverage.positions_from_track_fill
    report = (tmp_path / "score.md").read_text()
    assert "Table 2" in report and "RMSE loss" in report and "lidar_only" in report
    assert json.loads((tmp_path / "score.json").read_text())["main"] == "fusion_paper"
    rows = list(csv.reader((tmp_path / "out" / "mmaud_results.csv").open()))
    assert rows[0] == ["Sequence", "Timestamp", "Position", "Classification"]
    assert len(rows) - 1 == summary.coverage.samples
    assert rows[1][2].startswith("(") and rows[1][2].count(",") == 2 and len(rows[1][1].split(".")[1]) == 6
    assert sorted(p.name for p in (tmp_path / "out" / "plots").iterdir())[0].endswith(".png")
