"""train stage: one model variant from the cached shards -> weights + config + curves."""

from __future__ import annotations

from pathlib import Path

from pipeline.config import Variant
from pipeline.records import TrainSummary
from pipeline.schema import SHARD_MANIFEST
from pipeline.train import train
from stages import plots
from stages.formats.atomic import sha256_file
from stages.formats.models import save_model
from stages.formats.shards import load_split, read_manifest
from stages.progress import make_progress


def run(variant: Variant, shards_dir: Path, model_dir: Path, *, quiet: bool = False) -> TrainSummary:
    read_manifest(shards_dir)
    manifest_sha256 = sha256_file(shards_dir / SHARD_MANIFEST)
    batch = load_split(shards_dir, "train")
    with make_progress(disable=quiet) as progress:
        task = progress.add_task(f"train {variant.name}", total=variant.train.epochs, unit="epoch")

        def on_epoch(epoch: int, loss: float, val_rmse: float) -> None:
            progress.update(task, completed=epoch, description=f"train {variant.name} val {val_rmse:.2f} m")

        model, curve = train(batch, variant.model, variant.train, on_epoch=on_epoch)
    png = plots.training_curve(curve, f"{variant.name}: training")
    files = save_model(model, variant, manifest_sha256, curve, png, model_dir)
    return TrainSummary(variant=variant.name, samples=len(batch), final=curve[-1] if curve else None, files=files)
