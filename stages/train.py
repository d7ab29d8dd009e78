"""train stage: one model variant from the cached shards -> weights + config + curves."""

from __future__ import annotations

from pathlib import Path

from pipeline.config import Variant
from pipeline.dataset import truth_mean
from pipeline.records import TrainSummary
from pipeline.schema import SHARD_MANIFEST
from pipeline.temporal import TrainedTemporal, train_temporal
from pipeline.train import Trained, train
from stages import plots
from stages.formats.atomic import sha256_file
from stages.formats.models import save_model
from stages.formats.shards import load_split, read_manifest
from stages.progress import make_progress


def run(variant: Variant, shards_dir: Path, model_dir: Path, *, quiet: bool = False) -> TrainSummary:
    manifest = read_manifest(shards_dir)
    manifest_sha256 = sha256_file(shards_dir / SHARD_MANIFEST)
    batch = load_split(shards_dir, "train")
    held_out = variant.train.validation_split
    validation = load_split(shards_dir, held_out) if held_out in manifest.splits.values() else None
    with make_progress(disable=quiet) as progress:
        task = progress.add_task(f"train {variant.name}", total=variant.train.epochs, unit="epoch")

        def on_epoch(epoch: int, loss: float, val_rmse: float) -> None:
            progress.update(task, completed=epoch, description=f"train {variant.name} val {val_rmse:.2f} m")

        prior = None
        if variant.temporal is not None:
            prior = truth_mean(batch.target.numpy(), batch.gt_valid.numpy())
            trained: Trained | TrainedTemporal = train_temporal(batch, validation, variant.model, variant.temporal,
                                                                variant.train, prior, on_epoch=on_epoch)
        else:
            trained = train(batch, validation, variant.model, variant.train, on_epoch=on_epoch)
    png = plots.training_curve(trained.curve, f"{variant.name}: training (kept epoch {trained.best_epoch})")
    files = save_model(trained.model, variant, manifest_sha256, trained.curve, trained.best_epoch, png, model_dir,
                       prior_m=[float(v) for v in prior] if prior is not None else None)
    return TrainSummary(variant=variant.name, samples=len(batch),
                        validation_samples=len(validation) if validation is not None else 0,
                        best_epoch=trained.best_epoch, final=trained.curve[-1] if trained.curve else None, files=files)
