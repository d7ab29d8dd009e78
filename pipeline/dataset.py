"""The samples of the shards: padded numpy inputs (what cluster writes) and writable torch
tensors with padding masks (what train and score read)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from pipeline import typed
from pipeline.padding import mask
from pipeline.schema import MAX_CLUSTERS


@dataclass(frozen=True)
class ModelInputs:
    """Zero-padded per-frame inputs of one sequence (N frames)."""

    lidar_points: np.ndarray  # (N, lidar_pad, 3) float32: Avia points first, then kept Mid-360 points
    lidar_count: np.ndarray  # (N,) int16
    lidar_avia_count: np.ndarray  # (N,) int16
    radar_points: np.ndarray  # (N, radar_pad, 3) float32
    radar_doppler: np.ndarray  # (N, radar_pad) float32
    radar_age_s: np.ndarray  # (N, radar_pad) float32: time since the point first appeared (repeats)
    radar_count: np.ndarray  # (N,) int16
    clusters: np.ndarray  # (N, MAX_CLUSTERS, 4) kept centroids + drone probability, most drone-like first
    cluster_count: np.ndarray  # (N,) int8


@dataclass
class SampleBatch:
    """Tensors of N samples. Points are (N, pad, 3); masks True for real points."""

    lidar: torch.Tensor  # Avia points first, then the kept Mid-360 cluster points
    lidar_mask: torch.Tensor
    lidar_avia_count: torch.Tensor  # (N,) how many of the real LiDAR points are Avia points
    radar: torch.Tensor
    radar_mask: torch.Tensor
    radar_doppler: torch.Tensor
    radar_age_s: torch.Tensor  # (N, radar_pad) seconds since the point first appeared (0: fresh)
    target: torch.Tensor  # (N, 3) ground-truth xyz at the frame stamp, zeros where gt_valid is False
    gt_valid: torch.Tensor  # (N,) bool
    target_velocity: torch.Tensor  # (N, 3) ground-truth velocity (m/s), NaN where unknown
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


TENSOR_FIELDS = frozenset(name for name, hint in typed.hints(SampleBatch).items() if hint is torch.Tensor)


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


def _fixed_binary(column: pa.ChunkedArray | pa.Array, shape: tuple[int, ...]) -> np.ndarray:
    """fixed_size_binary column -> writable float32 array (copy: Arrow buffers are read-only)."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    width = array.type.byte_width
    data = np.frombuffer(array.buffers()[1], np.uint8)[array.offset * width : (array.offset + len(array)) * width]
    return data.view("<f4").reshape(len(array), *shape).copy()


def batch_from_table(table: pa.Table, lidar_pad: int, radar_pad: int) -> SampleBatch:
    lidar_count = table.column("lidar_count").to_numpy().astype(np.int64)
    radar_count = table.column("radar_count").to_numpy().astype(np.int64)
    gt = np.stack([table.column(f"gt_{a}_m").to_numpy() for a in "xyz"], axis=1).astype(np.float32)
    return SampleBatch(
        lidar=torch.from_numpy(_fixed_binary(table.column("lidar_points"), (lidar_pad, 3))),
        lidar_mask=torch.from_numpy(mask(lidar_count, lidar_pad)),
        lidar_avia_count=torch.from_numpy(table.column("lidar_avia_count").to_numpy().astype(np.int64)),
        radar=torch.from_numpy(_fixed_binary(table.column("radar_points"), (radar_pad, 3))),
        radar_mask=torch.from_numpy(mask(radar_count, radar_pad)),
        radar_doppler=torch.from_numpy(_fixed_binary(table.column("radar_doppler"), (radar_pad,))),
        radar_age_s=torch.from_numpy(_fixed_binary(table.column("radar_age_s"), (radar_pad,))),
        target=torch.from_numpy(gt),
        gt_valid=torch.from_numpy(table.column("gt_valid").to_numpy(zero_copy_only=False).copy()),
        target_velocity=torch.from_numpy(np.stack([table.column(f"gt_v{a}_mps").to_numpy() for a in "xyz"], axis=1)
                                         .astype(np.float32)),
        clusters=torch.from_numpy(_fixed_binary(table.column("clusters"), (MAX_CLUSTERS, 4))),
        cluster_count=torch.from_numpy(table.column("cluster_count").to_numpy().astype(np.int64)),
        stamp_ns=table.column("stamp_ns").to_numpy().copy(),
        gt_stamp_ns=table.column("gt_stamp_ns").to_numpy().copy(),
        sequence=np.asarray(table.column("sequence").to_pylist(), dtype=object),
        drone=np.asarray(table.column("drone").to_pylist(), dtype=object),
        class_id=table.column("class_id").to_numpy().copy(),
    )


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
        return {"lidar": b.lidar[i], "lidar_mask": b.lidar_mask[i], "radar": b.radar[i],
                "radar_mask": b.radar_mask[i], "target": b.target[i], "gt_valid": b.gt_valid[i]}
