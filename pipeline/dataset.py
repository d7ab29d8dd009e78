"""The samples of the shards: padded numpy inputs (what cluster writes) and writable torch
tensors with padding masks (what train and score read); `stages.formats.shards` is their codec."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from pipeline import mapping


@dataclass(frozen=True)
class ModelInputs:
    """Zero-padded per-frame inputs of one sequence (N frames)."""

    lidar_points: np.ndarray  # (N, lidar_pad, 3) float32: Avia points first, then kept Mid-360 points
    lidar_count: np.ndarray  # (N,) int16
    lidar_avia_count: np.ndarray  # (N,) int16
    radar_points: np.ndarray  # (N, radar_pad, 3) float32
    radar_doppler: np.ndarray  # (N, radar_pad) float32, zeros where unknown
    radar_doppler_known: np.ndarray  # (N,) bool: the frame's radar carries Doppler (challenge folders do not)
    radar_age_s: np.ndarray  # (N, radar_pad) float32: time since the point first appeared (repeats)
    radar_count: np.ndarray  # (N,) int16
    clusters: np.ndarray  # (N, MAX_CLUSTERS, 4) kept centroids + drone probability, most drone-like first
    cluster_count: np.ndarray  # (N,) int8


@dataclass
class SampleBatch:
    """Tensors of N samples. Points are (N, pad, 3); masks True for real points."""

    lidar_points: torch.Tensor  # Avia points first, then the kept Mid-360 cluster points
    lidar_mask: torch.Tensor
    lidar_avia_count: torch.Tensor  # (N,) how many of the real LiDAR points are Avia points
    radar_points: torch.Tensor
    radar_mask: torch.Tensor
    radar_doppler: torch.Tensor  # (N, radar_pad), zeros where `radar_doppler_known` is False
    radar_doppler_known: torch.Tensor  # (N,) bool
    radar_age_s: torch.Tensor  # (N, radar_pad) seconds since the point first appeared (0: fresh)
    gt_position_m: torch.Tensor  # (N, 3) columns gt_x_m..: truth at the frame stamp, zeros where gt_valid is False
    gt_valid: torch.Tensor  # (N,) bool
    gt_velocity_mps: torch.Tensor  # (N, 3) ground-truth velocity (gt_vx_mps ...), NaN where unknown
    clusters: torch.Tensor  # (N, MAX_CLUSTERS, 4) kept Mid-360 cluster centroid + probability
    cluster_count: torch.Tensor  # (N,)
    stamp_ns: np.ndarray  # (N,) int64
    gt_stamp_ns: np.ndarray  # (N,) int64, the nearest ground-truth sample's own stamp (0: none)
    sequence: np.ndarray  # (N,) str
    drone: np.ndarray  # (N,) str or None: the drone type the recording names
    class_id: np.ndarray  # (N,) int16

    def __len__(self) -> int:
        return len(self.stamp_ns)


    def select(self, index: np.ndarray | torch.Tensor) -> SampleBatch:
        idx = torch.as_tensor(index)
        np_idx = idx.numpy()
        picked: dict[str, Any] = {f.name: getattr(self, f.name)[idx if f.name in TENSOR_FIELDS else np_idx]
                                  for f in dataclasses.fields(self)}
        return SampleBatch(**picked)


TENSOR_FIELDS = frozenset(name for name, hint in mapping.hints(SampleBatch).items() if hint is torch.Tensor)


def sequences_of(batch: SampleBatch) -> dict[str, np.ndarray]:
    """Sample indices of each sequence, in time order."""
    out = {}
    for name in sorted(set(batch.sequence.tolist())):
        idx = np.flatnonzero(batch.sequence == name)
        out[name] = idx[np.argsort(batch.stamp_ns[idx], kind="stable")]
    return out



def truth_mean(truth_m: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The mean ground-truth position of the frames with truth (the constant predictor's
    position, and where a temporal model starts)."""
    return np.asarray(truth_m, np.float64)[np.asarray(valid, bool)].mean(axis=0)


def concat(batches: list[SampleBatch]) -> SampleBatch:
    joined: dict[str, Any] = {
        f.name: (torch.cat if f.name in TENSOR_FIELDS else np.concatenate)([getattr(b, f.name) for b in batches])
        for f in dataclasses.fields(SampleBatch)}
    return SampleBatch(**joined)


class ShardDataset(torch.utils.data.Dataset):
    """Map-style dataset over a SampleBatch; items are dicts of tensors (default collate works)."""

    def __init__(self, batch: SampleBatch) -> None:
        self.batch = batch

    def __len__(self) -> int:
        return len(self.batch)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        b = self.batch
        return {"lidar_points": b.lidar_points[i], "lidar_mask": b.lidar_mask[i], "radar_points": b.radar_points[i],
                "radar_mask": b.radar_mask[i], "gt_position_m": b.gt_position_m[i], "gt_valid": b.gt_valid[i]}
