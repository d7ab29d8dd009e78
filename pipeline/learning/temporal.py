"""A learned temporal model: per-frame point encoders and a GRU over the frames of a flight.

Each frame's LiDAR and radar points (radar with Doppler and repeat age) are centred on a
classical reference track (`pipeline.tracking.evidence.candidate_track`: the offline smoother for
the bidirectional model, the causal tracker for the causal one) and encoded by the paper's
PointNet encoders; the GRU reads those embeddings with the track's velocity and uncertainty,
the frame's evidence flags and the time step, and predicts per frame a correction of the
track's position and velocity. Everything the model sees is relative to the track, so there
is nothing absolute to memorise a training flight by. The causal form runs forward only
over a causal track: the estimate at frame t never reads frame t+1.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from pipeline.config import FusionConfig, TemporalConfig, TrainParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import InputError
from pipeline.learning.model import RADAR_FEATURES, PointEncoder
from pipeline.learning.train import BestEpoch, TrainingRun, radar_features, yaw_turns
from pipeline.tracking.evidence import candidate_track

FRAME_FEATURES = 3 + 2 + 4  # track velocity, log horizontal / vertical track std, [has lidar, has radar, dt, start]


class TemporalNet(nn.Module):
    def __init__(self, frame: FusionConfig, config: TemporalConfig) -> None:
        super().__init__()
        self.config, self.temporal = frame, config  # config: the per-frame encoders' shape, as in FusionNet
        w = frame.width
        self.lidar = PointEncoder(w, frame.reduction)
        self.radar = PointEncoder(w, frame.reduction, 3 + RADAR_FEATURES if frame.radar_motion else 3)
        self.inp = nn.Linear(2 * w + FRAME_FEATURES, config.hidden_size)
        self.gru = nn.GRU(config.hidden_size, config.hidden_size, num_layers=config.num_layers, batch_first=True,
                          bidirectional=config.bidirectional)
        self.head = nn.Sequential(nn.Dropout(frame.dropout),
                                  nn.Linear(config.hidden_size * (2 if config.bidirectional else 1), 6))

    def forward(self, lidar: torch.Tensor, lidar_mask: torch.Tensor, radar: torch.Tensor, radar_mask: torch.Tensor,
                radar_features: torch.Tensor, track: torch.Tensor, frame_features: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        # lidar (B, T, NL, 3), radar (B, T, NR, 3), masks (B, T, N), radar_features (B, T, NR, RADAR_FEATURES),
        # track (B, T, 6) reference position and velocity, frame_features (B, T, FRAME_FEATURES)
        b, t = track.shape[:2]
        s = self.config.scale_m
        centre = track[..., :3].unsqueeze(2)  # (B, T, 1, 3)
        lm, rm = lidar_mask.reshape(b * t, -1), radar_mask.reshape(b * t, -1)
        lidar_in = ((lidar - centre) / s).reshape(b * t, -1, 3) * lm.unsqueeze(-1)
        radar_in = (radar - centre) / s
        if self.config.radar_motion:
            motion = radar_features * radar_features.new_tensor([1.0 / self.config.doppler_scale_mps, 1.0, 1.0])
            radar_in = torch.cat([radar_in, motion], dim=-1)
        radar_in = radar_in.reshape(b * t, radar.shape[2], -1) * rm.unsqueeze(-1)
        f_l, _ = self.lidar(lidar_in, lm)  # (B*T, W)
        f_r, _ = self.radar(radar_in, rm)
        x = torch.cat([f_l.reshape(b, t, -1), f_r.reshape(b, t, -1), frame_features], dim=-1)
        h, _ = self.gru(F.relu(self.inp(x)))  # (B, T, H or 2H)
        out = self.head(h)
        position = track[..., :3] + out[..., :3] * s
        velocity = track[..., 3:] + out[..., 3:] * self.temporal.velocity_scale_mps
        return position, velocity


@dataclass(frozen=True)
class FlightInputs:
    """One flight's inputs to the temporal model (numpy, time order) and its truth."""

    rows: np.ndarray  # (T,) rows of the SampleBatch
    track: np.ndarray  # (T, 6) reference position and velocity
    frame_features: np.ndarray  # (T, FRAME_FEATURES)
    target: np.ndarray  # (T, 3), NaN where no truth
    target_velocity: np.ndarray  # (T, 3), NaN where unknown


def flight_inputs(batch: SampleBatch, rows: np.ndarray, prior_m: np.ndarray, config: TemporalConfig) -> FlightInputs:
    """The reference track of one flight and the per-frame features around it."""
    ref = candidate_track(batch, rows, prior_m, config.reference, causal=not config.bidirectional)
    stamps = batch.stamp_ns[rows]
    dt = np.concatenate([[0.1], np.diff(stamps) / 1e9])
    has_lidar = batch.lidar_mask[rows].any(1).numpy()
    has_radar = batch.radar_mask[rows].any(1).numpy()
    std = np.maximum(ref.position_std_m, 1e-3)
    horizontal = np.sqrt((std[:, 0] ** 2 + std[:, 1] ** 2) / 2)  # invariant to a turn about the vertical
    features = np.concatenate([ref.velocity_mps / config.velocity_scale_mps,
                               np.log(np.stack([horizontal, std[:, 2]], axis=1)),
                               np.stack([has_lidar, has_radar, dt, np.zeros(len(rows))], axis=1)], axis=1)
    features[0, -1] = 1.0  # the flight starts here
    target = batch.gt_position_m[rows].numpy().astype(np.float64)
    target[~batch.gt_valid[rows].numpy()] = np.nan
    return FlightInputs(rows, np.concatenate([ref.position_m, ref.velocity_mps], axis=1), features, target,
                        batch.gt_velocity_mps[rows].numpy().astype(np.float64))


def _tensors(batch: SampleBatch, flights: list[FlightInputs], spans: list[tuple[int, int, int]]
             ) -> tuple[torch.Tensor, ...]:
    """Stacked windows (flight, start, stop) of equal length: model inputs and targets."""
    rows = torch.as_tensor(np.stack([flights[f].rows[a:b] for f, a, b in spans]))  # (B, T)
    features = radar_features(batch, rows)
    nl = max(int(batch.lidar_mask[rows].sum(-1).max()), 1)
    nr = max(int(batch.radar_mask[rows].sum(-1).max()), 1)

    def pick(name: str) -> torch.Tensor:
        return torch.as_tensor(np.stack([getattr(flights[f], name)[a:b] for f, a, b in spans]), dtype=torch.float32)

    return (batch.lidar_points[rows][:, :, :nl], batch.lidar_mask[rows][:, :, :nl], batch.radar_points[rows][:, :, :nr],
            batch.radar_mask[rows][:, :, :nr], features[:, :, :nr], pick("track"), pick("frame_features"),
            pick("target"), pick("target_velocity"))


def _turned(inputs: list[torch.Tensor], target: torch.Tensor, target_velocity: torch.Tensor,
            generator: torch.Generator) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
    """Each window turned about the vertical axis through the rig by one random angle: points,
    track, velocities and truth together."""
    turn = yaw_turns(len(target), generator)
    lidar, lidar_mask, radar, radar_mask, radar_features, track, frame_features = inputs
    track = torch.cat([turn(track[..., :3]), turn(track[..., 3:])], dim=-1)
    frame_features = torch.cat([turn(frame_features[..., :3]), frame_features[..., 3:]], dim=-1)
    turned = [turn(lidar), lidar_mask, turn(radar), radar_mask, radar_features, track, frame_features]
    return turned, turn(target), turn(target_velocity)


def _loss(position: torch.Tensor, velocity: torch.Tensor, target: torch.Tensor, target_velocity: torch.Tensor,
          config: TemporalConfig) -> torch.Tensor:
    known = torch.isfinite(target).all(-1)
    known_v = torch.isfinite(target_velocity).all(-1)
    loss = F.smooth_l1_loss(position[known], target[known]) if known.any() else position.sum() * 0
    if known_v.any():
        loss = loss + config.velocity_loss_weight * F.smooth_l1_loss(velocity[known_v], target_velocity[known_v])
    return loss


@torch.no_grad()
def predict_flight(model: TemporalNet, batch: SampleBatch, flight: FlightInputs) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) positions and velocities of one whole flight."""
    model.eval()
    args = _tensors(batch, [flight], [(0, 0, len(flight.rows))])
    position, velocity = model(*args[:7])
    return position[0].numpy().astype(np.float64), velocity[0].numpy().astype(np.float64)


def _windows(flights: list[FlightInputs], config: TemporalConfig) -> list[tuple[int, int, int]]:
    spans = []
    for f, flight in enumerate(flights):
        n, w = len(flight.rows), config.window_frames
        if n < w:
            continue
        starts = list(range(0, n - w + 1, config.window_stride_frames))
        if starts[-1] != n - w:
            starts.append(n - w)  # the flight's end is trained on too
        spans += [(f, a, a + w) for a in starts]
    return spans


def _rmse(model: TemporalNet, batch: SampleBatch, flights: list[FlightInputs]) -> float:
    errors = []
    for flight in flights:
        position, _ = predict_flight(model, batch, flight)
        known = np.isfinite(flight.target).all(1)
        errors.append(np.linalg.norm(position[known] - flight.target[known], axis=1))
    all_errors = np.concatenate(errors) if errors else np.zeros(0)
    return float(np.sqrt(np.mean(all_errors**2))) if len(all_errors) else float("nan")


def train_temporal(batch: SampleBatch, validation: SampleBatch | None, frame: FusionConfig, config: TemporalConfig,
                   params: TrainParams, prior_m: np.ndarray,
                   on_epoch: Callable[[int, float, float], None] | None = None) -> TrainingRun[TemporalNet]:
    """Adam on windows of the training flights; the epoch with the lowest RMSE on the whole
    validation flights is kept."""
    torch.manual_seed(params.seed)
    torch.set_num_threads(params.threads)
    torch.use_deterministic_algorithms(True)
    flights = [flight_inputs(batch, rows, prior_m, config) for rows in sequences_of(batch).values()]
    val_flights = ([flight_inputs(validation, rows, prior_m, config) for rows in sequences_of(validation).values()]
                   if validation is not None else [])
    spans = _windows(flights, config)
    if not spans:
        raise InputError(f"no training flight is {config.window_frames} frames long; shorten "
                         "params train.variants.<name>.temporal.window_frames")
    model = TemporalNet(frame, config)
    optimiser = torch.optim.Adam(model.parameters(), lr=params.learning_rate)
    generator = torch.Generator().manual_seed(params.seed)
    keeper = BestEpoch(model, validation is not None, on_epoch)
    for _ in range(params.epochs):
        model.train()
        order = torch.randperm(len(spans), generator=generator).tolist()
        total, count = 0.0, 0
        for start in range(0, len(order), config.windows_per_batch):
            chosen = [spans[k] for k in order[start : start + config.windows_per_batch]]
            *inputs, target, target_velocity = _tensors(batch, flights, chosen)
            if params.augment_yaw:
                inputs, target, target_velocity = _turned(inputs, target, target_velocity, generator)
            position, velocity = model(*inputs)
            loss = _loss(position, velocity, target, target_velocity, config)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(chosen)
            count += len(chosen)
        keeper.end_epoch(total / count, _rmse(model, validation, val_flights) if validation is not None
                         else float("nan"))
    best_epoch = keeper.finish()
    return TrainingRun(model, keeper.curve, best_epoch)


