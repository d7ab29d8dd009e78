"""Training of the fusion network (pipeline/learning/train.py): it can overfit, it is deterministic,
the best validation epoch is kept."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.config import FusionConfig, Modalities, TrainParams
from pipeline.learning.train import predict, train, trainable
from stages.formats.shards import load_split


@pytest.mark.slow  # 200 epochs
def test_tiny_model_overfits_a_tiny_shard_set(small_shards):
    batch = load_split(small_shards, "train")
    index = trainable(batch, Modalities.fusion)
    tiny = batch.select(index[batch.lidar_mask[index].sum(1).numpy() >= 3][:48])  # frames that show the drone
    config = FusionConfig(width=64, head_hidden=32, dropout=0.0)
    trained = train(tiny, None, config, TrainParams(epochs=200, learning_rate=3e-3, batch_size=16))
    err = np.linalg.norm(predict(trained.model, tiny) - tiny.target.numpy(), axis=1)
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
    err = np.sqrt(((predict(trained.model, held_out) - held_out.target.numpy()) ** 2).sum(1).mean())
    assert err == pytest.approx(min(rmses), abs=1e-5)  # the kept weights are that epoch's
