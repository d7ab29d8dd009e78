"""Fusion model and its training: shapes, masking, attention, overfitting, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.config import FusionConfig, Modalities, TrainParams
from pipeline.learning.model import CrossAttention, FusionNet, masked_max
from pipeline.learning.train import predict, train, trainable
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


def test_a_radar_only_network_never_reads_lidar_points():
    torch.manual_seed(0)
    model = FusionNet(FusionConfig(modalities="radar")).eval()
    lidar, lm, radar, rm = _inputs()
    before = model(lidar, lm, radar, rm)
    moved = lidar + 50.0  # every LiDAR point elsewhere, and more of them
    torch.testing.assert_close(model(moved, torch.ones_like(lm), radar, rm), before)
    assert model.reference(moved, torch.ones_like(lm), radar, rm).tolist() == \
        model.reference(lidar, lm, radar, rm).tolist()
