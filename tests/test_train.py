"""Training of the fusion network (pipeline/learning/train.py): it can overfit, it is deterministic,
the best validation epoch is kept."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from pipeline.config import FusionConfig, Modalities, Selection, TrainParams
from pipeline.errors import ConfigError
from pipeline.learning.train import predict, train, trainable
from stages.formats.shards import load_split


@pytest.mark.slow  # 200 epochs
def test_tiny_model_overfits_a_tiny_shard_set(small_shards):
    batch = load_split(small_shards, "train")
    index = trainable(batch, Modalities.fusion)
    tiny = batch.select(index[batch.lidar_mask[index].sum(1).numpy() >= 3][:48])  # frames that show the drone
    config = FusionConfig(width=64, head_hidden=32, dropout=0.0)
    trained = train(tiny, None, config, TrainParams(epochs=200, learning_rate=3e-3, batch_size=16))
    err = np.linalg.norm(predict(trained.model, tiny) - tiny.gt_position_m.numpy(), axis=1)
    assert trained.curve[-1].train_loss < 0.25 * trained.curve[0].train_loss
    assert np.median(err) < 0.6


def test_training_is_deterministic(small_shards):
    batch = load_split(small_shards, "train")
    sub = batch.select(trainable(batch, Modalities.fusion)[:64])
    params = TrainParams(epochs=2)
    a = train(sub, None, FusionConfig(width=32, head_hidden=16), params).model
    b = train(sub, None, FusionConfig(width=32, head_hidden=16), params).model
    for (ka, va), (_kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(va, vb), ka


def test_the_best_validation_epoch_is_kept(small_shards):
    batch = load_split(small_shards, "train")
    index = trainable(batch, Modalities.fusion)
    train_part, held_out = batch.select(index[:96]), batch.select(index[96:160])
    trained = train(train_part, held_out, FusionConfig(width=32, head_hidden=16), TrainParams(epochs=6))
    rmses = [c.val_rmse_m for c in trained.curve]
    assert trained.best_epoch == 1 + int(np.argmin(rmses))
    err = np.sqrt(((predict(trained.model, held_out) - held_out.gt_position_m.numpy()) ** 2).sum(1).mean())
    assert err == pytest.approx(min(rmses), abs=1e-5)  # the kept weights are that epoch's


def test_targets_within_a_radius_are_the_frames_whose_points_hold_the_drone(small_shards):
    batch = load_split(small_shards, "train")
    every = trainable(batch, Modalities.fusion)
    assert len(every) > 40
    # the truth of every other frame moved 30 m up, away from all its points: no candidate holds it
    moved = every[::2]
    target = batch.gt_position_m.clone()
    target[moved] += torch.tensor([0.0, 0.0, 30.0])
    planted = dataclasses.replace(batch, gt_position_m=target)
    held = trainable(planted, Modalities.fusion, within_m=1.5)
    assert set(held).isdisjoint(moved) and set(held) <= set(every)
    assert len(held) >= 0.8 * (len(every) - len(moved))  # the close hover's frames hold the drone
    for i in held:
        points = torch.cat([batch.lidar_points[i][batch.lidar_mask[i]], batch.radar_points[i][batch.radar_mask[i]]])
        assert torch.linalg.vector_norm(points - batch.gt_position_m[i], dim=1).min() <= 1.5
    # the radar-only network reads no LiDAR point, so LiDAR hits alone do not make its frames targets
    for i in trainable(batch, Modalities.radar, within_m=1.5):
        points = batch.radar_points[i][batch.radar_mask[i]]
        assert torch.linalg.vector_norm(points - batch.gt_position_m[i], dim=1).min() <= 1.5


def test_median_selection_keeps_the_epoch_with_the_lowest_median_error(small_shards):
    batch = load_split(small_shards, "train")
    index = trainable(batch, Modalities.fusion)
    train_part, held_out = batch.select(index[:96]), batch.select(index[96:160])
    params = TrainParams(epochs=6, selection=Selection.median, target_within_m=2.0)
    trained = train(train_part, held_out, FusionConfig(width=32, head_hidden=16), params)
    medians = [c.val_median_m for c in trained.curve]
    assert all(m is not None for m in medians)
    assert trained.best_epoch == 1 + int(np.argmin(medians))
    scored = held_out.select(trainable(held_out, Modalities.fusion, 2.0))
    err = np.linalg.norm(predict(trained.model, scored) - scored.gt_position_m.numpy(), axis=1)
    assert np.median(err) == pytest.approx(min(medians), abs=1e-5)  # over the frames that hold the drone


def test_a_target_radius_must_be_positive():
    with pytest.raises(ConfigError, match="target_within_m"):
        TrainParams(target_within_m=0.0)


def test_stages_let_idle_openmp_threads_sleep_unless_told_otherwise():
    # spinning waits on an oversubscribed machine cost 4-6x the training time (stages/kernels.py)
    probe = "import os, stages; print(os.environ['OMP_WAIT_POLICY'])"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    assert subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True,
                          check=True).stdout.strip() == "PASSIVE"
    told = subprocess.run([sys.executable, "-c", probe], env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
                          capture_output=True, text=True, check=True)
    assert told.stdout.strip() == "ACTIVE"
