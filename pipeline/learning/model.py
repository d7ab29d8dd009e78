"""The fusion network of the paper (section 2.2), in one file.

Two PointNet encoders with channel attention (same structure, separate weights), a
bidirectional cross-attention between the modalities, the element-wise sum of the four
vectors, and a two-layer head -> xyz.

Cross-attention comes in two forms (`attention`):
- "paper": Q = W_Q f_L, K = W_K f_R, V = W_V f_R on the pooled 256-d vectors. With one key the
  softmax is exactly 1, so A_{L->R} = W_V f_R (and symmetrically); built as written anyway.
- "token": the pooled query of one modality attends over the other modality's per-point
  tokens, padding masked, so the attention weights are not degenerate.

Inputs are centred on a reference point (`reference_point`: the median of the real points of
the network's own modalities) and divided by `scale_m`; the head predicts the offset from that reference. Centring
removes where the cloud is, so an embedding of the reference (divided by `reference_scale_m`)
is added to the fused vector: without it two one-point clouds at different places look the
same to the network.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from pipeline.config import Attention, FusionConfig, Modalities, ReferenceInput

RADAR_FEATURES = 3  # per radar point beside xyz: Doppler (0 where unknown), whether it is known, repeat age


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    # x (B, N, C), mask (B, N) -> (B, C); zeros where a cloud is empty
    m = mask.unsqueeze(-1).to(x.dtype)
    return (x * m).sum(1) / m.sum(1).clamp(min=1.0)


def masked_median(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    # per-axis median of the real points (B, N, C) -> (B, C); zeros where a cloud is empty
    med = x.masked_fill(~mask.unsqueeze(-1), float("nan")).nanmedian(dim=1).values
    return med.nan_to_num(0.0)


def masked_max(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    # padding never wins the max; an empty cloud pools to zeros
    filled = x.masked_fill(~mask.unsqueeze(-1), float("-inf")).amax(1)
    return torch.where(mask.any(1, keepdim=True), filled, torch.zeros_like(filled))


def reference_point(lidar: torch.Tensor, lidar_mask: torch.Tensor, radar: torch.Tensor, radar_mask: torch.Tensor,
                    modalities: Modalities) -> torch.Tensor:
    """(B, 3) anchor the network predicts an offset from, from its own modalities only: the
    median of the real LiDAR points (fusion: else of the radar points), or of the radar
    points; the origin for an empty frame. The median, not the mean: one clutter return must
    not drag the frame of reference. A radar-only network never sees a LiDAR point here."""
    if modalities == Modalities.radar:
        return masked_median(radar, radar_mask)
    if modalities == Modalities.lidar:
        return masked_median(lidar, lidar_mask)
    has_lidar = lidar_mask.any(1, keepdim=True)
    return torch.where(has_lidar, masked_median(lidar, lidar_mask), masked_median(radar, radar_mask))


def has_evidence(lidar_mask: torch.Tensor, radar_mask: torch.Tensor, modalities: Modalities) -> torch.Tensor:
    """(B,) frames with at least one point the network of `modalities` reads."""
    if modalities == Modalities.radar:
        return radar_mask.any(1)
    if modalities == Modalities.lidar:
        return lidar_mask.any(1)
    return lidar_mask.any(1) | radar_mask.any(1)


class PointEncoder(nn.Module):
    """Per-point MLP 3->64->128->256, channel attention, masked global max pool."""

    def __init__(self, width: int, reduction: int, in_features: int = 3) -> None:
        super().__init__()
        self.fc1, self.fc2, self.fc3 = nn.Linear(in_features, 64), nn.Linear(64, 128), nn.Linear(128, width)
        self.att_down = nn.Linear(2 * width, width // reduction)  # W4 on z = [z_avg, z_max]
        self.att_up = nn.Linear(width // reduction, width)  # W5

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.fc3(F.relu(self.fc2(F.relu(self.fc1(points)))))  # (B, N, W)
        z = torch.cat([masked_mean(h, mask), masked_max(h, mask)], dim=1)  # (B, 2W)
        a = torch.sigmoid(self.att_up(F.relu(self.att_down(z))))  # (B, W)
        tokens = h * a.unsqueeze(1)  # (B, N, W)
        return masked_max(tokens, mask), tokens  # f_m (B, W), per-point tokens


class CrossAttention(nn.Module):
    """softmax(Q K^T / sqrt(d)) V with Q from one modality, K and V from the other."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.q, self.k, self.v = nn.Linear(width, width), nn.Linear(width, width), nn.Linear(width, width)
        self.scale = 1.0 / math.sqrt(width)

    def forward(self, query: torch.Tensor, keys: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        # query (B, W); keys (B, T, W); key_mask (B, T) -> (B, W)
        q = self.q(query).unsqueeze(1)  # (B, 1, W)
        k, v = self.k(keys), self.v(keys)  # (B, T, W)
        scores = (q @ k.transpose(1, 2)) * self.scale  # (B, 1, T)
        scores = scores.masked_fill(~key_mask.unsqueeze(1), float("-inf"))
        weights = torch.softmax(scores, dim=-1).nan_to_num(0.0)  # no keys -> no attention
        return (weights @ v).squeeze(1)


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # predicted std within 0.03-37 m (times scale_m = 5)


class FusionNet(nn.Module):
    def __init__(self, config: FusionConfig) -> None:
        super().__init__()
        self.config = config
        w = config.width
        self.lidar = PointEncoder(w, config.reduction) if config.modalities != Modalities.radar else None
        radar_in = 3 + RADAR_FEATURES if config.radar_motion else 3  # xyz (+ Doppler, Doppler known, repeat age)
        self.radar = PointEncoder(w, config.reduction, radar_in) if config.modalities != Modalities.lidar else None
        if config.modalities == Modalities.fusion:
            self.lidar_to_radar = CrossAttention(w)
            self.radar_to_lidar = CrossAttention(w)
        self.reference_embedding = nn.Linear(3 if config.reference_input == ReferenceInput.absolute else 2, w)
        outputs = 6 if config.uncertainty else 3  # xyz offset (+ per-axis log std)
        self.head = nn.Sequential(nn.Linear(w, config.head_hidden), nn.ReLU(), nn.Dropout(config.dropout),
                                  nn.Linear(config.head_hidden, outputs))

    def reference(self, lidar: torch.Tensor, lidar_mask: torch.Tensor, radar: torch.Tensor,
                  radar_mask: torch.Tensor) -> torch.Tensor:
        return reference_point(lidar, lidar_mask, radar, radar_mask, self.config.modalities)

    def _reference_features(self, ref: torch.Tensor) -> torch.Tensor:
        if self.config.reference_input == ReferenceInput.absolute:
            return ref / self.config.reference_scale_m
        rng = ref.norm(dim=1, keepdim=True)
        return torch.cat([rng / self.config.reference_scale_m, ref[:, 2:] / rng.clamp(min=1e-3)], dim=1)

    def forward(self, lidar: torch.Tensor, lidar_mask: torch.Tensor, radar: torch.Tensor, radar_mask: torch.Tensor,
                radar_features: torch.Tensor | None = None) -> torch.Tensor:
        # lidar (B, NL, 3), radar (B, NR, 3), masks True for real points, radar_features (B, NR, 3)
        # [Doppler m/s, Doppler known, age s] -> xyz (B, 3) metres
        return self.distribution(lidar, lidar_mask, radar, radar_mask, radar_features)[0]

    def distribution(self, lidar: torch.Tensor, lidar_mask: torch.Tensor, radar: torch.Tensor,
                     radar_mask: torch.Tensor, radar_features: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(mean (B, 3), per-axis std (B, 3) or None without the uncertainty head), metres."""
        ref = self.reference(lidar, lidar_mask, radar, radar_mask)  # (B, 3)
        s = self.config.scale_m
        parts = []
        if self.lidar is not None:
            f_l, tok_l = self.lidar((lidar - ref.unsqueeze(1)) / s * lidar_mask.unsqueeze(-1), lidar_mask)
            parts.append(f_l)
        if self.radar is not None:
            radar_in = (radar - ref.unsqueeze(1)) / s
            if self.config.radar_motion:
                assert radar_features is not None, "this network reads radar Doppler and age: pass radar_features"
                # [Doppler, known, age]: Doppler scaled, the rest as they are
                motion = radar_features * radar_features.new_tensor([1.0 / self.config.doppler_scale_mps, 1.0, 1.0])
                radar_in = torch.cat([radar_in, motion], dim=-1)  # (B, NR, 6)
            f_r, tok_r = self.radar(radar_in * radar_mask.unsqueeze(-1), radar_mask)
            parts.append(f_r)
        if self.config.modalities == Modalities.fusion:
            if self.config.attention == Attention.paper:
                one = torch.ones(len(f_l), 1, dtype=torch.bool, device=f_l.device)
                a_lr = self.lidar_to_radar(f_l, f_r.unsqueeze(1), one)
                a_rl = self.radar_to_lidar(f_r, f_l.unsqueeze(1), one)
            else:
                a_lr = self.lidar_to_radar(f_l, tok_r, radar_mask)
                a_rl = self.radar_to_lidar(f_r, tok_l, lidar_mask)
            parts += [a_lr, a_rl]
        fused = torch.stack(parts).sum(0)  # f = f_L + f_R + A_{L->R} + A_{R->L}
        fused = fused + self.reference_embedding(self._reference_features(ref))
        out = self.head(fused)  # (B, 3) or (B, 6)
        mean = ref + out[:, :3] * s
        if not self.config.uncertainty:
            return mean, None
        return mean, torch.exp(out[:, 3:].clamp(LOG_STD_MIN, LOG_STD_MAX)) * s
