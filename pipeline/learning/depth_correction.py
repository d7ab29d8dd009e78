"""Learned depth / bias correction of the LiDAR candidates the trackers associate.

A LiDAR return comes from the drone's sensor-facing surface, 0.1-0.3 m nearer the sensor than
its body, and the truth is the Leica prism 7-14 cm above the body centre (docs/WORLD.md): a
kept Mid-360 cluster centroid or the Avia points' median sits off the truth by an offset that
depends on where the drone is and on how the sensor saw it. The UG2+ 2024 winner learned that
offset with a small network (`train_bias_correction.py`); so does this module.

Each LiDAR candidate of a frame (`candidate_evidence`'s order: the kept Mid-360 cluster
centroids, then the Avia median) becomes a feature row (`candidate_features`): its range and
elevation (no azimuth nor height: nothing to memorise the training flights' paths by), which
sensor it is, and the geometry of the frame's LiDAR points of that
sensor within `geometry_radius_m` of it (their count, their spread, the offset of their mean
from the candidate along the line of sight and vertically). A small MLP (`DepthCorrector`) maps
the row to the offset truth - candidate in the candidate's own frame (`sensor_basis`: along the
line of sight, vertical, lateral) and a log variance per axis, trained by Gaussian negative
log-likelihood on the training flights' candidates within `within_m` of the truth; the epoch
kept has the lowest negative log-likelihood on the validation flights. A correction is never
longer than `max_offset_m` (where a candidate is clutter the network extrapolates). Only the
frame itself is read: the correction is as causal as the clusters it corrects.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from pipeline.config import DepthCorrectionParams, TrainParams
from pipeline.dataset import SampleBatch
from pipeline.errors import InputError
from pipeline.learning.train import BestEpoch, TrainingRun

FEATURES = 7
MIN_LOG_VAR = float(np.log(1e-4))  # (1 cm)^2: no candidate is surer than that
MAX_LOG_VAR = float(np.log(4.0))


@dataclass(frozen=True)
class LidarCandidates:
    """Every LiDAR candidate of a batch, flattened: M rows."""

    frame: np.ndarray  # (M,) int64 the batch row
    slot: np.ndarray  # (M,) int64 0..C-1 a kept cluster, C (the clusters' pad) the Avia median
    position_m: np.ndarray  # (M, 3) float64
    features: torch.Tensor  # (M, FEATURES) float32

    def __len__(self) -> int:
        return len(self.frame)

    def only(self, keep: np.ndarray) -> LidarCandidates:
        return LidarCandidates(self.frame[keep], self.slot[keep], self.position_m[keep],
                               self.features[torch.from_numpy(keep)])


def sensor_basis(position_m: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rows: the unit line of sight from the rig, the vertical direction across it
    (in the vertical plane through it) and the horizontal lateral direction. Orthonormal, so
    `basis @ v` takes a world vector into the candidate's frame and `basis.T @ u` back."""
    los = position_m / np.maximum(np.linalg.norm(position_m, axis=1, keepdims=True), 1e-6)
    lateral = np.cross(np.array([0.0, 0.0, 1.0]), los)
    norm = np.linalg.norm(lateral, axis=1, keepdims=True)
    lateral = np.where(norm > 1e-6, lateral / np.maximum(norm, 1e-12), np.array([0.0, 1.0, 0.0]))
    up = np.cross(los, lateral)
    return np.stack([los, up, lateral], axis=1)


def _geometry(points: np.ndarray, centre: np.ndarray, basis: np.ndarray, radius_m: float) -> list[float]:
    """log1p(count), spread (RMS distance from their mean), the offset of their mean from
    `centre` along the line of sight and vertically, of the points within `radius_m`."""
    near = points[np.linalg.norm(points - centre, axis=1) <= radius_m] if len(points) else points
    if not len(near):
        return [0.0, 0.0, 0.0, 0.0]
    mean = near.mean(axis=0)
    spread = float(np.sqrt(((near - mean) ** 2).sum(axis=1).mean()))
    offset = basis @ (mean - centre)
    return [float(np.log1p(len(near))), spread, float(offset[0]), float(offset[1])]


def candidate_features(batch: SampleBatch, params: DepthCorrectionParams) -> LidarCandidates:
    """The LiDAR candidates of every frame (kept clusters, the Avia median) and their features."""
    pad_c = batch.clusters.shape[1]
    clusters = batch.clusters[..., :3].numpy().astype(np.float64)
    counts = batch.cluster_count.numpy().astype(np.int64)
    lidar = batch.lidar_points.numpy().astype(np.float64)
    n_lidar = batch.lidar_mask.sum(1).numpy().astype(np.int64)
    n_avia = batch.lidar_avia_count.numpy().astype(np.int64)
    frame, slot, position, rows = [], [], [], []
    for i in np.flatnonzero((counts > 0) | (n_avia > 0)).tolist():
        avia, mid = lidar[i, : n_avia[i]], lidar[i, n_avia[i] : n_lidar[i]]
        own = [(c, clusters[i, c], mid, 0.0) for c in range(counts[i])]
        if n_avia[i]:
            own.append((pad_c, np.median(avia, axis=0), avia, 1.0))
        for s, centre, points, is_avia in own:
            basis = sensor_basis(centre[None])[0]
            rng = float(np.linalg.norm(centre))
            horizontal = float(np.hypot(centre[0], centre[1]))
            frame.append(i)
            slot.append(s)
            position.append(centre)
            rows.append([np.log(max(rng, 0.1)), float(np.arctan2(centre[2], horizontal)), is_avia,
                         *_geometry(points, centre, basis, params.geometry_radius_m)])
    return LidarCandidates(np.asarray(frame, np.int64), np.asarray(slot, np.int64),
                           np.asarray(position, np.float64).reshape(-1, 3),
                           torch.tensor(np.asarray(rows, np.float32).reshape(-1, FEATURES)))


def offset_targets(batch: SampleBatch, cands: LidarCandidates) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) truth - candidate in the candidate's frame (line of sight, vertical, lateral), and
    (M,) the world distance between them (inf where the frame has no truth)."""
    truth = batch.gt_position_m.numpy().astype(np.float64)[cands.frame]
    valid = batch.gt_valid.numpy()[cands.frame]
    world = truth - cands.position_m
    distance = np.where(valid, np.linalg.norm(world, axis=1), np.inf)
    return np.einsum("mij,mj->mi", sensor_basis(cands.position_m), world), distance


class DepthCorrector(nn.Module):
    """Features (M, FEATURES) -> offset (M, 3) and log variance (M, 3), in the candidate's frame.
    The features' standardisation is part of the weights (fitted on the training candidates)."""

    feature_mean: torch.Tensor
    feature_std: torch.Tensor

    def __init__(self, params: DepthCorrectionParams) -> None:
        super().__init__()
        self.register_buffer("feature_mean", torch.zeros(FEATURES))
        self.register_buffer("feature_std", torch.ones(FEATURES))
        width = params.hidden_size
        self.net = nn.Sequential(nn.Linear(FEATURES, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                 nn.Linear(width, 6))

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net((features - self.feature_mean) / self.feature_std)  # (M, 6)
        return out[:, :3], out[:, 3:].clamp(MIN_LOG_VAR, MAX_LOG_VAR)


@torch.no_grad()
def predict_offsets(model: DepthCorrector, cands: LidarCandidates, params: DepthCorrectionParams
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) world-frame corrections (at most `max_offset_m` long) and (M, 3) the predicted
    per-axis standard deviations in the candidate's frame."""
    model.eval()
    if not len(cands):
        return np.zeros((0, 3)), np.zeros((0, 3))
    local, log_var = model(cands.features)
    world = np.einsum("mji,mj->mi", sensor_basis(cands.position_m), local.double().numpy())
    length = np.linalg.norm(world, axis=1, keepdims=True)
    world = world * np.minimum(1.0, params.max_offset_m / np.maximum(length, 1e-12))
    return world, np.exp(0.5 * log_var.double().numpy())


def lidar_offsets(model: DepthCorrector, batch: SampleBatch, params: DepthCorrectionParams) -> np.ndarray:
    """(N, clusters pad + 1, 3) the correction of each frame's kept clusters and its Avia median
    (the last slot), zero where a frame has no such candidate: what `candidate_evidence` adds."""
    cands = candidate_features(batch, params)
    out = np.zeros((len(batch), batch.clusters.shape[1] + 1, 3))
    out[cands.frame, cands.slot] = predict_offsets(model, cands, params)[0]
    return out


def _nll(model: DepthCorrector, features: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    mean, log_var = model(features)
    return F.gaussian_nll_loss(mean, target, log_var.exp(), full=True)


def train_depth_correction(batch: SampleBatch, validation: SampleBatch | None, params: DepthCorrectionParams,
                           train: TrainParams, on_epoch: Callable[[int, float, float], None] | None = None
                           ) -> TrainingRun[DepthCorrector]:
    """Adam on the training candidates within `within_m` of the truth, Gaussian negative
    log-likelihood of the offset per axis; the epoch kept has the lowest NLL on the validation
    flights' such candidates. The curve's RMSE and median are the corrected candidates' distance
    from the truth there (the raw candidates': `raw_residual_m`)."""
    torch.manual_seed(train.seed)
    torch.set_num_threads(train.threads)
    torch.use_deterministic_algorithms(True)
    cands = candidate_features(batch, params)
    target, distance = offset_targets(batch, cands)
    keep = distance <= params.within_m
    if not keep.any():
        raise InputError(f"no training frame has a LiDAR candidate within {params.within_m} m of the truth; raise "
                         "params train.variants.<name>.depth_correction.within_m")
    cands, y = cands.only(keep), torch.tensor(target[keep], dtype=torch.float32)
    model = DepthCorrector(params)
    model.feature_mean.copy_(cands.features.mean(0))
    model.feature_std.copy_(cands.features.std(0, unbiased=False).clamp_min(1e-3))
    val = _held_out(validation, params) if validation is not None else None
    optimiser = torch.optim.Adam(model.parameters(), lr=train.learning_rate)
    generator = torch.Generator().manual_seed(train.seed)
    keeper = BestEpoch(model, val is not None, on_epoch)
    for _ in range(train.epochs):
        model.train()
        order = torch.randperm(len(y), generator=generator)
        total = 0.0
        for start in range(0, len(order), train.batch_size):
            rows = order[start : start + train.batch_size]
            loss = _nll(model, cands.features[rows], y[rows])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(rows)
        if val is None:
            keeper.end_epoch(total / len(y), float("nan"))
            continue
        val_cands, val_y, val_world = val
        with torch.no_grad():
            val_loss = float(_nll(model, val_cands.features, val_y))
        residual = np.linalg.norm(val_world - predict_offsets(model, val_cands, params)[0], axis=1)
        keeper.end_epoch(total / len(y), float(np.sqrt((residual**2).mean())), float(np.median(residual)),
                         val_loss=val_loss)
    return TrainingRun(model, keeper.curve, keeper.finish())


def _held_out(validation: SampleBatch, params: DepthCorrectionParams
              ) -> tuple[LidarCandidates, torch.Tensor, np.ndarray] | None:
    """The validation candidates within `within_m`, their targets, and their world offsets."""
    cands = candidate_features(validation, params)
    target, distance = offset_targets(validation, cands)
    keep = distance <= params.within_m
    if not keep.any():
        return None
    cands = cands.only(keep)
    truth = validation.gt_position_m.numpy().astype(np.float64)[cands.frame]
    return cands, torch.tensor(target[keep], dtype=torch.float32), truth - cands.position_m


def raw_residual_m(batch: SampleBatch, params: DepthCorrectionParams) -> tuple[float, float]:
    """RMSE and median distance from the truth of the uncorrected candidates within `within_m`
    (what the curve's corrected figures are to be read against)."""
    _, distance = offset_targets(batch, candidate_features(batch, params))
    near = distance[distance <= params.within_m]
    if not len(near):
        return float("nan"), float("nan")
    return float(np.sqrt((near**2).mean())), float(np.median(near))
