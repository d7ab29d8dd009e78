"""train stage: one model variant from the cached shards -> weights + config + curves."""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import ClassifierParams, SmootherParams, Variant
from pipeline.dataset import SampleBatch, truth_mean
from pipeline.errors import ConfigError
from pipeline.learning import distributed
from pipeline.learning.association import choose_min_probability, train_association
from pipeline.learning.classify import TypeClassifier, train_classifier, training_set
from pipeline.learning.depth_correction import train_depth_correction
from pipeline.learning.distributed import ProcessRank
from pipeline.learning.temporal import train_temporal
from pipeline.learning.train import TrainingRun, train
from pipeline.records import ClassifierCalibration, EpochRecord, ShardManifest, TrainSummary
from pipeline.schema import SHARD_MANIFEST
from stages.formats.atomic import disk_full_as_error, output_lock, sha256_file
from stages.formats.models import save_model
from stages.formats.shards import load_all, load_split, read_manifest
from stages.progress import make_progress
from stages.render import plots


def shard_facts(params: ClassifierParams, manifest: ShardManifest) -> ClassifierParams:
    """The classifier's view of how the shards were cut: no Mid-360 cluster smaller than the
    clustering's HDBSCAN min_cluster_size reaches them (the hit model's truncation)."""
    size = manifest.params.get("hdbscan", {}).get("min_cluster_size")
    return replace(params, mid360_min_hits=int(size)) if size else params


def _train_classifier(everything: SampleBatch, prior_m: np.ndarray, params: ClassifierParams
                      ) -> tuple[TrainingRun[TypeClassifier], ClassifierCalibration | None]:
    """The drone-type classifier on its training flights, from any split, and its held-out calibration."""
    data = training_set(everything, prior_m, params)
    model, losses, calibration = train_classifier(data.features, data.labels, len(params.classes), params,
                                                  data.flight_index, data.beam_spacings)
    curve = [EpochRecord(epoch=k + 1, train_loss=round(loss, 6), val_rmse_m=float("nan"))
             for k, loss in enumerate(losses)]
    return TrainingRun(model, curve, len(curve)), calibration


def run(variant: Variant, shards_dir: Path, model_dir: Path, *, quiet: bool = False, nproc: int = 1) -> TrainSummary:
    """Holds `model_dir` for the whole run: a second run into it is a BusyError.

    `nproc` > 1 trains in that many processes on this machine (`distributed.spawn`); under
    torchrun this process is one rank already. Either way rank 0 alone validates, shows the
    progress and writes the model; every rank returns the same summary."""
    process = distributed.rank_from_env()
    if nproc > 1 and process.distributed:
        raise ConfigError(f"--nproc {nproc} under torchrun (already {process.size} processes): use one or the other")
    processes = max(nproc, process.size)
    if processes > 1 and (variant.temporal is not None or variant.classifier is not None
                          or variant.association is not None or variant.depth_correction is not None):
        kind = ("a temporal model" if variant.temporal is not None else "the drone-type classifier"
                if variant.classifier is not None else "the learned association"
                if variant.association is not None else "the depth correction")
        raise ConfigError(f"params train.variants.{variant.name}: trains {kind}, and only the per-frame fusion "
                          f"network trains in several processes; train it in one (without --nproc or torchrun)")
    # the lock's holder: this process when it spawns the ranks, else rank 0 (torchrun's ranks are peers)
    with output_lock(model_dir, "train") if process.is_main else nullcontext():
        if nproc > 1:
            return distributed.spawn(_run, nproc, variant.train.device, variant, shards_dir, model_dir, quiet)[0]
        with distributed.process_group(process, variant.train.device):
            return _run(variant, shards_dir, model_dir, quiet, process=process)


def _run(variant: Variant, shards_dir: Path, model_dir: Path, quiet: bool, *, process: ProcessRank) -> TrainSummary:
    """One rank's run (the only one in a single process)."""
    manifest = read_manifest(shards_dir)
    manifest_sha256 = sha256_file(shards_dir / SHARD_MANIFEST)
    batch = load_split(shards_dir, "train")
    held_out = variant.train.validation_split
    validation = load_split(shards_dir, held_out) if held_out in manifest.splits.values() else None
    with make_progress(disable=quiet or not process.is_main) as progress:
        task = progress.add_task(f"train {variant.name}", total=variant.train.epochs, unit="epoch")

        def on_epoch(epoch: int, loss: float, val_rmse: float) -> None:
            progress.update(task, completed=epoch, description=f"train {variant.name} val {val_rmse:.2f} m")

        prior = truth_mean(batch.gt_position_m.numpy(), batch.gt_valid.numpy())
        class_ids, calibration = None, None
        if variant.classifier is not None:
            classifier = shard_facts(variant.classifier, manifest)
            variant = replace(variant, classifier=classifier)  # saved with the model
            everything = load_all(shards_dir)
            trained: TrainingRun[Any]
            trained, calibration = _train_classifier(everything, prior, classifier)
            class_ids = {str(d): int(c) for d, c in zip(everything.drone, everything.class_id, strict=True)
                         if d is not None}
        elif variant.association is not None:
            trained = train_association(batch, validation, variant.association, variant.train, on_epoch=on_epoch)
            if validation is not None:
                chosen, _ = choose_min_probability(trained.model, validation, variant.association, prior,
                                                   SmootherParams())
                variant = replace(variant, association=replace(variant.association, min_probability=chosen))
        elif variant.depth_correction is not None:
            trained = train_depth_correction(batch, validation, variant.depth_correction, variant.train,
                                             on_epoch=on_epoch)
        elif variant.temporal is not None:
            trained = train_temporal(batch, validation, variant.model, variant.temporal, variant.train, prior,
                                     on_epoch=on_epoch)
        else:
            trained = train(batch, validation, variant.model, variant.train, on_epoch=on_epoch, process=process)
    files: dict[str, str] = {}
    if process.is_main:  # every rank has the same weights (same seed, averaged gradients): one writes them
        png = plots.training_curve(trained.curve, f"{variant.name}: training (kept epoch {trained.best_epoch})")
        with disk_full_as_error(model_dir):
            files = save_model(trained.model, variant, manifest_sha256, trained.curve, trained.best_epoch, png,
                               model_dir, prior_m=[float(v) for v in prior], class_ids=class_ids,
                               calibration=calibration, world_size=process.size)
    files = distributed.broadcast_object(files, process)  # the other ranks wait here until the files are in place
    return TrainSummary(variant=variant.name, samples=len(batch),
                        validation_samples=len(validation) if validation is not None else 0,
                        best_epoch=trained.best_epoch, final=trained.curve[-1] if trained.curve else None, files=files,
                        world_size=process.size)
