"""The LSTM cluster filter: a tracklet's 9-D feature sequence -> drone or not (two classes).

The centroid enters as the paper's x, y, z, or (`FilterPosition.range_height`) as horizontal
range and height only: the training flights' drones flew at a few azimuths, and a filter that
sees x and y can learn those and drop a drone elsewhere."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import torch
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence

from pipeline.cluster.clusters import FEATURE_DIM
from pipeline.config import ClusterFilterParams, FilterPosition
from pipeline.records import FilterMetrics


def input_size(position: FilterPosition) -> int:
    return FEATURE_DIM if position is FilterPosition.xyz else FEATURE_DIM - 1


def filter_inputs(features: torch.Tensor, position: FilterPosition) -> torch.Tensor:
    """(..., 9) cluster features -> (..., input_size) the LSTM's inputs: as they are, or with the
    centroid's x, y replaced by its horizontal range."""
    if position is FilterPosition.xyz:
        return features
    x, y = features[..., 0:1], features[..., 1:2]
    # separate multiplies, add and sqrt, each correctly rounded: the same bits on every CPU
    # (a fused or vectorised hypot need not be)
    return torch.cat([torch.sqrt(x * x + y * y), features[..., 2:]], dim=-1)


class ClusterLSTM(nn.Module):
    """LSTM(inputs -> hidden, layers) over a tracklet, last hidden state -> 2 logits."""

    feature_mean: torch.Tensor  # (input_size,) buffers: the training tracklets' input statistics
    feature_std: torch.Tensor

    def __init__(self, hidden_size: int, num_layers: int, position: FilterPosition = FilterPosition.xyz) -> None:
        super().__init__()
        self.position = FilterPosition(position)
        size = input_size(self.position)
        self.lstm = nn.LSTM(size, hidden_size, num_layers=num_layers, batch_first=True)
        self.head = nn.Linear(hidden_size, 2)
        self.register_buffer("feature_mean", torch.zeros(size))
        self.register_buffer("feature_std", torch.ones(size))

    def forward(self, features: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        # features (B, T, 9), lengths (B,) -> logits (B, 2)
        x = (filter_inputs(features, self.position) - self.feature_mean) / self.feature_std
        packed = pack_padded_sequence(x, lengths.cpu(), batch_first=True, enforce_sorted=False)
        _, (h, _) = self.lstm(packed)
        return self.head(h[-1])

    def step(self, features: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]
             ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """One frame of B tracklets: features (B, 9), state (h, c) each (layers, B, hidden), zeros
        for a tracklet's first frame -> logits (B, 2) of the prefix ending here, the next state."""
        x = ((filter_inputs(features, self.position) - self.feature_mean) / self.feature_std)[:, None, :]
        _, (h, c) = self.lstm(x, state)
        return self.head(h[-1]), (h, c)


def pad_sequences(sequences: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    lengths = torch.tensor([len(s) for s in sequences], dtype=torch.int64)
    out = torch.zeros(len(sequences), int(lengths.max()) if len(sequences) else 1, FEATURE_DIM)
    for i, s in enumerate(sequences):
        out[i, : len(s)] = torch.from_numpy(np.array(s, np.float32))
    return out, lengths


def train_filter(sequences: list[np.ndarray], labels: np.ndarray, params: ClusterFilterParams) -> ClusterLSTM:
    """Class-weighted cross-entropy, Adam; deterministic on CPU for a given seed."""
    torch.manual_seed(params.seed)
    model = ClusterLSTM(params.hidden_size, params.num_layers, params.position)
    stacked = filter_inputs(torch.from_numpy(np.concatenate(sequences)), params.position).numpy()
    model.feature_mean.copy_(torch.from_numpy(stacked.mean(axis=0).astype(np.float32)))
    model.feature_std.copy_(torch.from_numpy(stacked.std(axis=0).astype(np.float32) + 1e-3))
    y = torch.from_numpy(np.asarray(labels, np.int64))
    counts = torch.bincount(y, minlength=2).float().clamp(min=1)
    loss_fn = nn.CrossEntropyLoss(weight=counts.sum() / (2 * counts))
    optimiser = torch.optim.Adam(model.parameters(), lr=params.learning_rate)
    x_all, len_all = pad_sequences(sequences)
    generator = torch.Generator().manual_seed(params.seed)
    model.train()
    for _ in range(params.epochs):
        order = torch.randperm(len(sequences), generator=generator)
        for start in range(0, len(order), params.batch_size):
            idx = order[start : start + params.batch_size]
            optimiser.zero_grad()
            loss = loss_fn(model(x_all[idx], len_all[idx]), y[idx])
            loss.backward()
            optimiser.step()
    model.eval()
    return model


@torch.no_grad()
def drone_probability(model: ClusterLSTM, sequences: list[np.ndarray], batch: int = 1024) -> np.ndarray:
    if not sequences:
        return np.zeros(0, np.float32)
    out = []
    for start in range(0, len(sequences), batch):
        x, lengths = pad_sequences(sequences[start : start + batch])
        out.append(torch.softmax(model(x, lengths), dim=1)[:, 1].numpy())
    return np.concatenate(out).astype(np.float32)


class PrefixProbabilities:
    """The drone probability of each open tracklet's prefix, stepped once per frame: each
    tracklet's LSTM state (h, c) is kept between its frames, so a frame costs one LSTM step per
    tracklet seen in it, not a rerun of every prefix from its first frame."""

    def __init__(self, model: ClusterLSTM) -> None:
        self.model = model
        self.layers, self.hidden = model.lstm.num_layers, model.lstm.hidden_size
        self.state: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # tracklet -> (h, c), (layers, hidden)

    @torch.no_grad()
    def step(self, tracklets: list[int], features: np.ndarray, last: list[bool]) -> np.ndarray:
        """One frame: the tracklets seen in it (each once), their (B, 9) features, and whether
        this is each one's last frame (its state is then dropped) -> (B,) probabilities."""
        if not tracklets:
            return np.zeros(0, np.float32)
        zero = torch.zeros(self.layers, self.hidden)
        h0 = torch.stack([self.state.get(t, (zero, zero))[0] for t in tracklets], dim=1)
        c0 = torch.stack([self.state.get(t, (zero, zero))[1] for t in tracklets], dim=1)
        logits, (h, c) = self.model.step(torch.from_numpy(np.asarray(features, np.float32)), (h0, c0))
        for i, (t, done) in enumerate(zip(tracklets, last, strict=True)):
            if done:
                self.state.pop(t, None)
            else:
                self.state[t] = (h[:, i], c[:, i])
        return torch.softmax(logits, dim=1)[:, 1].numpy().astype(np.float32)


def classification_metrics(labels: np.ndarray, predicted: np.ndarray) -> FilterMetrics:
    labels, predicted = np.asarray(labels, bool), np.asarray(predicted, bool)
    tp = int((labels & predicted).sum())
    fp = int((~labels & predicted).sum())
    fn = int((labels & ~predicted).sum())
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return FilterMetrics(tracks=len(labels), positives=int(labels.sum()), tp=tp, fp=fp, fn=fn,
                         precision=round(precision, 4), recall=round(recall, 4), f1=round(f1, 4))


def config_dict(params: ClusterFilterParams) -> dict[str, object]:
    return {"model": "ClusterLSTM", "input_size": input_size(params.position), **asdict(params)}
