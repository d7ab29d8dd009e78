"""Training loop for the fusion network on a SampleBatch (CPU by default, seeded), in one
process or as one rank of a data-parallel process group (`pipeline.learning.distributed`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np
import torch
from torch.nn import functional as F

from pipeline.config import FusionConfig, Loss, Modalities, Selection, TrainParams
from pipeline.dataset import SampleBatch
from pipeline.errors import InputError
from pipeline.learning import distributed
from pipeline.learning.distributed import ONE_PROCESS, ProcessRank
from pipeline.learning.model import FusionNet, has_evidence
from pipeline.records import EpochRecord


def nearest_point_m(batch: SampleBatch, modalities: Modalities) -> np.ndarray:
    """(N,) distance from the truth to the nearest point the network of `modalities` reads (inf
    without one)."""
    clouds = [(batch.lidar_points, batch.lidar_mask)] if modalities != Modalities.radar else []
    clouds += [(batch.radar_points, batch.radar_mask)] if modalities != Modalities.lidar else []
    nearest = torch.full((len(batch),), float("inf"), dtype=torch.float64)
    for points, mask in clouds:
        dist = torch.linalg.vector_norm(points.double() - batch.gt_position_m.double()[:, None, :], dim=-1)
        nearest = torch.minimum(nearest, torch.where(mask, dist, float("inf")).amin(1))
    return nearest.numpy()


def trainable(batch: SampleBatch, modalities: Modalities, within_m: float | None = None) -> np.ndarray:
    """Samples with ground truth and at least one point the network of `modalities` reads; with
    `within_m`, only those where one of those points lies that close to the truth (a candidate
    holds the drone: elsewhere no network can know where it is)."""
    keep = (batch.gt_valid & has_evidence(batch.lidar_mask, batch.radar_mask, modalities)).numpy()
    if within_m is not None:
        keep &= nearest_point_m(batch, modalities) <= within_m
    return np.flatnonzero(keep)


def trim(lidar: torch.Tensor, lidar_mask: torch.Tensor, radar: torch.Tensor, radar_mask: torch.Tensor,
         radar_features: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
    """Cut padding to the batch's own longest cloud (the biggest CPU saving; masks keep it exact)."""
    nl = max(int(lidar_mask.sum(1).max()), 1)
    nr = max(int(radar_mask.sum(1).max()), 1)
    out = (lidar[:, :nl], lidar_mask[:, :nl], radar[:, :nr], radar_mask[:, :nr])
    return out if radar_features is None else (*out, radar_features[:, :nr])


def radar_features(batch: SampleBatch, rows: slice | torch.Tensor) -> torch.Tensor:
    """(..., NR, RADAR_FEATURES) of `rows`: [Doppler m/s, 1 if the source carries Doppler else 0,
    age s]. A frame without Doppler says so; its zeros are never read as "stationary"."""
    doppler = batch.radar_doppler[rows]
    known = batch.radar_doppler_known[rows].to(doppler.dtype).unsqueeze(-1).expand_as(doppler)
    return torch.stack([doppler * known, known, batch.radar_age_s[rows]], dim=-1)


def network_inputs(batch: SampleBatch, rows: slice | torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The trimmed input tensors of `rows`: lidar, its mask, radar, its mask, radar features."""
    return trim(batch.lidar_points[rows], batch.lidar_mask[rows], batch.radar_points[rows], batch.radar_mask[rows],
                radar_features(batch, rows))


def loss_fn(pred: torch.Tensor, target: torch.Tensor, params: TrainParams) -> torch.Tensor:
    if params.loss == Loss.smooth_l1:
        return F.smooth_l1_loss(pred, target, beta=params.smooth_l1_beta)
    return torch.sqrt(F.mse_loss(pred, target) + 1e-12)  # Loss.rmse, the paper's ablation


@torch.no_grad()
def predict_distribution(model: FusionNet, batch: SampleBatch, batch_size: int = 256
                         ) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) means and, with an uncertainty head, (N, 3) standard deviations for every sample
    (frames without evidence get the network's output at the origin: callers treat them as
    gaps, see `has_evidence`)."""
    model.eval()
    means, stds = [], []
    device = next(model.parameters()).device
    for start in range(0, len(batch), batch_size):
        args = network_inputs(batch, slice(start, start + batch_size))
        mean, std = model.distribution(*(a.to(device) for a in args))
        means.append(mean.cpu().numpy())
        if std is not None:
            stds.append(std.cpu().numpy())
    mean_all = np.concatenate(means) if means else np.zeros((0, 3), np.float32)
    return mean_all, (np.concatenate(stds) if stds else None)


def predict(model: FusionNet, batch: SampleBatch, batch_size: int = 256) -> np.ndarray:
    """(N, 3) predicted positions for every sample."""
    return predict_distribution(model, batch, batch_size)[0]


def yaw_turns(count: int, generator: torch.Generator, process: ProcessRank = ONE_PROCESS
              ) -> Callable[[torch.Tensor], torch.Tensor]:
    """A function turning (B, ..., 3) vectors about the vertical axis through the rig, each
    of the B samples by its own random angle (zero padding stays zero; Doppler and repeat
    ages do not change under such a turn). In a process group every rank draws the angles of
    the whole step (its generator stays in step with the others') and takes its own samples'
    (dealt round-robin, as `distributed.rank_slice` deals samples): a sample gets the angle one
    process would give it at the same place of a process.size times larger batch."""
    theta = torch.rand(count * process.size, generator=generator)[process.rank :: process.size] * (2 * np.pi)
    c, s = torch.cos(theta), torch.sin(theta)
    rot = torch.zeros(count, 3, 3)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0

    def turn(x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bij,bnj->bni", rot, x.reshape(count, -1, 3)).reshape(x.shape)

    return turn


class BestEpoch:
    """The training curve and the weights of the epoch with the lowest validation figure (RMSE,
    or the median error with `Selection.median`; the last epoch's when there is no validation):
    early stopping without stopping."""

    def __init__(self, model: torch.nn.Module, validated: bool,
                 on_epoch: Callable[[int, float, float], None] | None,
                 selection: Selection = Selection.rmse) -> None:
        self.model, self.validated, self.on_epoch, self.selection = model, validated, on_epoch, selection
        self.curve: list[EpochRecord] = []
        self.best_epoch, self.best_figure = 0, float("inf")
        self.best_state: dict[str, torch.Tensor] | None = None

    def end_epoch(self, train_loss: float, val_rmse: float, val_median: float | None = None,
                  val_loss: float | None = None) -> None:
        """`val_loss`, where given, is the figure the epoch is chosen by (the learned association)."""
        epoch = len(self.curve) + 1
        median = None if val_median is None else round(val_median, 6)
        self.curve.append(EpochRecord(epoch=epoch, train_loss=round(train_loss, 6), val_rmse_m=round(val_rmse, 6),
                                      val_median_m=median,
                                      val_loss=None if val_loss is None else round(val_loss, 6)))
        if self.on_epoch:
            self.on_epoch(epoch, train_loss, val_rmse)
        figure = val_median if self.selection == Selection.median and val_median is not None else val_rmse
        figure = figure if val_loss is None else val_loss
        if not self.validated or figure < self.best_figure:
            self.best_epoch, self.best_figure = epoch, figure
            self.best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}

    def finish(self) -> int:
        """Load the kept weights (eval mode); the kept epoch."""
        if self.best_state is not None:
            self.model.load_state_dict(self.best_state)
        self.model.eval()
        return self.best_epoch


M = TypeVar("M", bound=torch.nn.Module)


@dataclass(frozen=True)
class TrainingRun(Generic[M]):
    """A finished training of any of the models: the kept weights, the curve, the kept epoch."""

    model: M  # with the weights of `best_epoch`
    curve: list[EpochRecord]
    best_epoch: int  # lowest validation figure (the last epoch when there is no validation split)


def _validation_figures(model: FusionNet, validation: SampleBatch | None, process: ProcessRank
                        ) -> tuple[float, float]:
    """RMSE and median error over the validation frames, scored by rank 0 and sent to every
    rank, so that all ranks keep the same epoch (NaN without validation)."""
    figures = (float("nan"), float("nan"))
    if validation is not None and len(validation) and process.is_main:
        squared = ((predict(model, validation) - validation.gt_position_m.numpy()) ** 2).sum(1)
        figures = (float(np.sqrt(squared.mean())), float(np.median(np.sqrt(squared))))
    return distributed.broadcast_object(figures, process)


class _Distribution(torch.nn.Module):
    """`FusionNet.distribution` as `forward`: DistributedDataParallel syncs gradients only for
    what runs through the forward of the module it wraps."""

    def __init__(self, model: FusionNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, *args: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        return self.model.distribution(*args)


def train(batch: SampleBatch, validation: SampleBatch | None, config: FusionConfig, params: TrainParams,
          on_epoch: Callable[[int, float, float], None] | None = None, *, process: ProcessRank = ONE_PROCESS
          ) -> TrainingRun[FusionNet]:
    """Adam on the trainable samples of `batch`; after every epoch the RMSE on the held-out
    validation flights (or their median error: `params.selection`), and the weights of the best
    epoch are kept (early stopping). With `params.target_within_m` only frames whose points hold
    the drone are targets.

    As one rank of a process group (`process`, the group already started: see
    `distributed.process_group`) each rank steps through its share of every epoch's order and
    the gradients are averaged over the ranks: the effective batch is process.size x
    params.batch_size, the learning rate is not scaled. Every rank returns the same weights;
    only rank 0 calls `on_epoch`."""
    torch.manual_seed(params.seed)
    torch.set_num_threads(params.threads)
    torch.use_deterministic_algorithms(True)
    device = distributed.rank_device(params.device, process)
    rng = np.random.default_rng(params.seed)
    train_idx = rng.permutation(trainable(batch, config.modalities, params.target_within_m))
    if len(train_idx) == 0:
        raise InputError("no trainable samples (ground truth and points) in the training split; check params "
                         "cluster.splits, train.target_within_m and that the training sequences have ground truth")
    # the paper's selection scores every validation frame with points; the robust one those that hold the drone
    val_within_m = params.target_within_m if params.selection == Selection.median else None
    val = validation.select(trainable(validation, config.modalities, val_within_m)) if validation is not None else None
    model = FusionNet(config).to(device)  # the same seed: the same initial weights on every rank
    net = distributed.data_parallel(_Distribution(model), process, device)
    if process.distributed:
        torch.manual_seed(params.seed + process.rank)  # each rank its own dropout masks
    optimiser = torch.optim.Adam(model.parameters(), lr=params.learning_rate)
    # shuffles (and turns): seeded alike and drawn alike on every rank, so all see one order
    generator = torch.Generator().manual_seed(params.seed)
    data = batch.select(train_idx)
    keeper = BestEpoch(model, val is not None, on_epoch if process.is_main else None, params.selection)
    for _ in range(params.epochs):
        net.train()
        order = distributed.rank_slice(torch.randperm(len(train_idx), generator=generator), process)
        total, count = 0.0, 0
        for start in range(0, len(order), params.batch_size):
            idx = order[start : start + params.batch_size]
            args = network_inputs(data, idx)
            target = data.gt_position_m[idx]
            if params.augment_yaw:
                turn = yaw_turns(len(target), generator, process)
                lidar, lidar_mask, radar, radar_mask, *rest = args
                args, target = (turn(lidar), lidar_mask, turn(radar), radar_mask, *rest), turn(target)
            pred, std = net(*(a.to(device) for a in args))
            target = target.to(device)
            loss = loss_fn(pred, target, params)
            if std is not None:  # the uncertainty head learns the error the mean makes, not the mean
                loss = loss + F.gaussian_nll_loss(pred.detach(), target, std**2)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(idx)
            count += len(idx)
        loss_sum, samples = distributed.sum_floats((total, float(count)), process)  # over every rank's samples
        val_rmse, val_median = _validation_figures(model, val, process)
        keeper.end_epoch(loss_sum / samples, val_rmse, val_median if params.selection == Selection.median else None)
    best_epoch = keeper.finish()
    return TrainingRun(model, keeper.curve, best_epoch)
