"""Learned association: which of a frame's candidates is the drone.

The candidates are the smoother's (`pipeline.tracking.evidence.candidate_evidence`): the radar
points (with repeat age, and Doppler where the recording carries it), the kept Mid-360 cluster
centroids (with the LSTM filter's probability) and the Avia points' median. Each becomes a
token of its kind, range, elevation, radar age and Doppler, cluster probability, the distance
to the nearest candidate of another kind and how many radar points crowd around it; one
self-attention layer lets every candidate see the others of its frame, and a linear head
scores it as the drone or not. Trained on the training flights' truth (a candidate within
`within_m` of the prism is the drone), the epoch kept is the one whose top-scored candidate is
nearest the truth on the validation flights. The smoother and the causal tracker then take the
scores as weights: a candidate's variance divided by its probability, candidates below
`min_probability` dropped (chosen on the validation flights: where no candidate is the drone,
the clutter's scores must fall below it for a track to coast instead of following it). Only
the frame itself is read: it runs live.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from pipeline.config import AssociationParams, SmootherParams, TrainParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import InputError
from pipeline.learning.train import BestEpoch, TrainingRun
from pipeline.tracking.evidence import candidate_track

KINDS = ("radar", "cluster", "avia")
TOKEN_FEATURES = 11
CROWD_RADIUS_M = 1.0  # radar points this close to a candidate count as its crowd


def candidate_positions(batch: SampleBatch, rows: torch.Tensor | slice = slice(None)
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, T, 3) candidate positions, (B, T) validity, (B, T) kind index, in the order
    `candidate_evidence` lists them: radar points, cluster centroids, the Avia median (T = radar
    pad + clusters + 1)."""
    radar, radar_mask = batch.radar_points[rows].double(), batch.radar_mask[rows]
    clusters = batch.clusters[rows][..., :3].double()
    cluster_mask = torch.arange(clusters.shape[1])[None] < batch.cluster_count[rows][:, None]
    avia_count = batch.lidar_avia_count[rows]
    lidar = batch.lidar_points[rows].double()
    avia = torch.zeros(len(lidar), 1, 3, dtype=torch.float64)
    for b in torch.nonzero(avia_count > 0).flatten().tolist():
        avia[b, 0] = torch.from_numpy(np.median(lidar[b, : int(avia_count[b])].numpy(), axis=0))
    positions = torch.cat([radar, clusters, avia], 1)
    valid = torch.cat([radar_mask, cluster_mask, (avia_count > 0)[:, None]], 1)
    kind = torch.cat([torch.zeros(radar.shape[1]), torch.ones(clusters.shape[1]), torch.full((1,), 2.0)]).long()
    return positions, valid, kind.expand(len(positions), -1)


def candidate_tokens(batch: SampleBatch, rows: torch.Tensor | slice = slice(None)
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, T, TOKEN_FEATURES) float32 tokens, (B, T) validity, (B, T, 3) float64 positions."""
    positions, valid, kind = candidate_positions(batch, rows)
    n_radar = batch.radar_points.shape[1]
    n_clusters = batch.clusters.shape[1]
    b = len(positions)
    rng = torch.linalg.vector_norm(positions, dim=-1).clamp_min(1e-3)
    elevation = positions[..., 2] / rng
    age = torch.zeros(b, positions.shape[1], dtype=torch.float64)
    age[:, :n_radar] = batch.radar_age_s[rows].double()
    known = batch.radar_doppler_known[rows].double()[:, None]
    doppler = torch.zeros_like(age)
    doppler[:, :n_radar] = batch.radar_doppler[rows].double() * known
    doppler_known = torch.zeros_like(age)
    doppler_known[:, :n_radar] = known.expand(-1, n_radar)
    probability = torch.zeros_like(age)
    probability[:, n_radar:n_radar + n_clusters] = batch.clusters[rows][..., 3].double()
    pair = torch.cdist(positions, positions)
    pair_valid = valid[:, :, None] & valid[:, None, :]
    other = pair_valid & (kind[:, :, None] != kind[:, None, :])
    nearest_other = torch.where(other, pair, torch.inf).amin(-1)
    nearest_other = torch.where(torch.isfinite(nearest_other), nearest_other, torch.full_like(nearest_other, 100.0))
    is_radar = (kind == 0)[:, None, :] & pair_valid & (pair <= CROWD_RADIUS_M)
    crowd = is_radar.sum(-1).double() - (kind == 0).double()
    onehot = F.one_hot(kind, len(KINDS)).double()
    tokens = torch.cat([onehot, torch.stack([rng / 10.0, elevation, age, doppler / 5.0, doppler_known, probability,
                                             torch.log1p(nearest_other), crowd / 10.0], -1)], -1)
    return torch.where(valid[..., None], tokens, 0.0).float(), valid, positions


class CandidateScorer(nn.Module):
    """Per-candidate drone logits from the frame's candidate tokens (self-attention among them)."""

    def __init__(self, params: AssociationParams) -> None:
        super().__init__()
        width = params.width
        self.embed = nn.Sequential(nn.Linear(TOKEN_FEATURES, width), nn.ReLU(), nn.Linear(width, width))
        layer = nn.TransformerEncoderLayer(width, params.heads, 2 * width, params.dropout, batch_first=True)
        self.attend = nn.TransformerEncoder(layer, params.layers, enable_nested_tensor=False)
        self.head = nn.Linear(width, 1)

    def forward(self, tokens: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        padding = ~valid.clone()
        padding[:, 0] &= valid.any(1)  # a frame without candidates attends to one (ignored) token
        hidden = self.attend(self.embed(tokens), src_key_padding_mask=padding)
        return self.head(hidden).squeeze(-1)


def drone_labels(batch: SampleBatch, positions: torch.Tensor, valid: torch.Tensor, within_m: float) -> torch.Tensor:
    """(B, T) True where a candidate lies within `within_m` of the frame's truth."""
    dist = torch.linalg.vector_norm(positions - batch.gt_position_m.double()[:, None, :], dim=-1)
    return valid & batch.gt_valid[:, None] & (dist <= within_m)


def drone_probability(model: CandidateScorer, batch: SampleBatch, chunk: int = 1024) -> np.ndarray:
    """(N, T) float64: each candidate's probability of being the drone (0 where none)."""
    out = []
    with torch.no_grad():
        for start in range(0, len(batch), chunk):
            rows = torch.arange(start, min(start + chunk, len(batch)))
            tokens, valid, _ = candidate_tokens(batch, rows)
            out.append(torch.where(valid, torch.sigmoid(model(tokens, valid)), 0.0).double().numpy())
    return np.concatenate(out) if out else np.zeros((0, 0))


def _validation_figures(model: CandidateScorer, batch: SampleBatch, params: AssociationParams
                        ) -> tuple[float, float, float]:
    """RMSE and median distance from the truth to the top-scored candidate over the frames where
    some candidate holds the drone (elsewhere no choice is right), and the cross-entropy over
    every candidate of the frames with truth."""
    model.eval()
    probability = torch.from_numpy(drone_probability(model, batch))
    _, valid, positions = candidate_tokens(batch)
    labels = drone_labels(batch, positions, valid, params.within_m)
    scored = valid & batch.gt_valid[:, None]
    loss = float(F.binary_cross_entropy(probability[scored].clamp(1e-7, 1 - 1e-7), labels[scored].double()))
    frames = labels.any(1)
    if not bool(frames.any()):
        return float("nan"), float("nan"), loss
    top = torch.where(valid, probability, -1.0).argmax(1)
    picked = positions[torch.arange(len(positions)), top]
    error = torch.linalg.vector_norm(picked - batch.gt_position_m.double(), dim=-1)[frames]
    return float(error.square().mean().sqrt()), float(error.median()), loss


def train_association(batch: SampleBatch, validation: SampleBatch | None, params: AssociationParams,
                      train: TrainParams, on_epoch: Callable[[int, float, float], None] | None = None
                      ) -> TrainingRun[CandidateScorer]:
    """Adam on the training frames with truth and candidates, binary cross-entropy per candidate,
    unweighted: the probabilities become the smoother's weights, so they should be calibrated.
    The epoch kept has the lowest cross-entropy on the validation flights (a proper score:
    ranking and calibration); the curve also records where its top-scored candidate lies."""
    torch.manual_seed(train.seed)
    torch.set_num_threads(train.threads)
    torch.use_deterministic_algorithms(True)
    tokens, valid, positions = candidate_tokens(batch)
    labels = drone_labels(batch, positions, valid, params.within_m)
    frames = torch.nonzero(batch.gt_valid & valid.any(1)).flatten()
    if not bool(labels.any()):
        raise InputError(f"no training frame has a candidate within {params.within_m} m of the truth; raise "
                         "params train.variants.<name>.association.within_m")
    model = CandidateScorer(params)
    optimiser = torch.optim.Adam(model.parameters(), lr=train.learning_rate)
    generator = torch.Generator().manual_seed(train.seed)
    keeper = BestEpoch(model, validation is not None, on_epoch)
    for _ in range(train.epochs):
        model.train()
        order = frames[torch.randperm(len(frames), generator=generator)]
        total, count = 0.0, 0
        for start in range(0, len(order), params.frames_per_batch):
            rows = order[start : start + params.frames_per_batch]
            logits = model(tokens[rows], valid[rows])
            mask = valid[rows]
            loss = F.binary_cross_entropy_with_logits(logits[mask], labels[rows][mask].float())
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(rows)
            count += len(rows)
        if validation is None:
            keeper.end_epoch(total / count, float("nan"))
            continue
        rmse, median, val_loss = _validation_figures(model, validation, params)
        keeper.end_epoch(total / count, rmse, median, val_loss=val_loss)
    best_epoch = keeper.finish()
    return TrainingRun(model, keeper.curve, best_epoch)


def choose_min_probability(model: CandidateScorer, validation: SampleBatch, params: AssociationParams,
                           prior_m: np.ndarray, tracker: SmootherParams) -> tuple[float, dict[float, float]]:
    """The grid's `min_probability` whose weighted causal tracker has the lowest position RMSE
    over the validation flights' frames with truth (ties: the first listed), and every value's
    RMSE. The tracker, not the smoother: frames where no candidate is the drone are where a
    live track is lost, and the threshold decides whether it coasts through them."""
    probability = drone_probability(model, validation)
    truth, known = validation.gt_position_m.numpy().astype(np.float64), validation.gt_valid.numpy()
    figures: dict[float, float] = {}
    for value in params.min_probability_grid:
        scale = variance_scale(probability, replace(params, min_probability=value))
        squared = []
        for idx in sequences_of(validation).values():
            track = candidate_track(validation, idx, prior_m, tracker, causal=True, var_scale=scale)
            squared.append(np.sum((track.position_m[known[idx]] - truth[idx][known[idx]]) ** 2, axis=1))
        errors = np.concatenate(squared)
        figures[float(value)] = round(float(np.sqrt(errors.mean())), 4) if len(errors) else float("nan")
    best = min(figures, key=lambda v: (not np.isfinite(figures[v]), figures[v]))
    return best, figures


def variance_scale(probability: np.ndarray, params: AssociationParams) -> np.ndarray:
    """(N, T) what each candidate's variance is multiplied by: 1 / probability, inf (dropped)
    below `min_probability`."""
    return np.where(probability >= params.min_probability, 1.0 / np.maximum(probability, params.min_probability),
                    np.inf)
