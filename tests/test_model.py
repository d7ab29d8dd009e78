"""The fusion network (pipeline/learning/model.py): shapes, masking, attention, modalities."""

from __future__ import annotations

import pytest
import torch

from pipeline.config import FusionConfig
from pipeline.learning.model import CrossAttention, FusionNet, masked_max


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








def test_a_radar_only_network_never_reads_lidar_points():
    torch.manual_seed(0)
    model = FusionNet(FusionConfig(modalities="radar")).eval()
    lidar, lm, radar, rm = _inputs()
    before = model(lidar, lm, radar, rm)
    moved = lidar + 50.0  # every LiDAR point elsewhere, and more of them
    torch.testing.assert_close(model(moved, torch.ones_like(lm), radar, rm), before)
    assert model.reference(moved, torch.ones_like(lm), radar, rm).tolist() == \
        model.reference(lidar, lm, radar, rm).tolist()
