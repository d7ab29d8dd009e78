"""train stage: one model variant from the cached shards -> weights + config + curves."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from pipeline.errors import ConfigError
from pipeline.model import FusionConfig, FusionNet
from pipeline.train import TrainParams, train
from stages.io.atomic import atomic_path, sha256_file
from stages.io.shards import load_split, read_manifest
from stages.plots import training_curve
from stages.progress import make_progress

WEIGHTS = "weights.safetensors"
CONFIG = "config.json"
CURVE = "curve.json"


@dataclass(frozen=True)
class Variant:
    name: str
    model: FusionConfig = field(default_factory=FusionConfig)
    train: TrainParams = field(default_factory=TrainParams)


def variant_from_params(values: dict[str, Any], name: str) -> Variant:
    """`train:` of params.yaml: shared values, plus `variants.<name>` overriding them."""
    variants = values.get("variants", {})
    if name not in variants:
        raise ConfigError(f"train variant {name!r} is not in params train.variants ({sorted(variants)})")
    merged = {k: v for k, v in values.items() if k not in ("variants", "main")} | (variants[name] or {})
    model_keys = {f.name for f in fields(FusionConfig)}
    train_keys = {f.name for f in fields(TrainParams)}
    unknown = set(merged) - model_keys - train_keys
    if unknown:
        raise ConfigError(f"params train / variant {name}: unknown keys {sorted(unknown)}")
    try:
        model = FusionConfig(**{k: v for k, v in merged.items() if k in model_keys})
    except ValueError as err:
        raise ConfigError(f"params train variant {name}: {err}") from err
    params = TrainParams(**{k: v for k, v in merged.items() if k in train_keys})
    if params.loss not in ("smooth_l1", "rmse"):
        raise ConfigError(f"params train variant {name}: loss must be smooth_l1 or rmse")
    return Variant(name, model, params)


def save_model(model: FusionNet, variant: Variant, manifest_hash: str, curve: list[dict[str, float]],
               model_dir: Path) -> dict[str, str]:
    """Weights, config, curve and plot written into a temporary directory that then replaces
    `model_dir` whole: a killed run never pairs new weights with an old config."""
    from safetensors.torch import save_file

    config = {"variant": variant.name, "model": variant.model.to_dict(), "train": variant.train.to_dict(),
              "shard_manifest_sha256": manifest_hash}
    with atomic_path(model_dir) as tmp:
        tmp.mkdir()
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp / WEIGHTS),
                  metadata={"config": json.dumps(config, sort_keys=True)})
        (tmp / CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        (tmp / CURVE).write_text(json.dumps(curve, indent=1) + "\n")
        training_curve(curve, f"{variant.name}: training", tmp / "curve.png")
    return {n: sha256_file(model_dir / n) for n in (WEIGHTS, CONFIG)}


def load_model(model_dir: Path) -> tuple[FusionNet, dict[str, Any]]:
    """Weights + the config that built them (safetensors: no pickle from data)."""
    from safetensors.torch import load_file

    from pipeline.errors import FormatError

    try:
        config = json.loads((model_dir / CONFIG).read_text())
        state = load_file(str(model_dir / WEIGHTS))
        model = FusionNet(FusionConfig(**config["model"]))
        model.load_state_dict(state)
    except (OSError, KeyError, ValueError, RuntimeError, json.JSONDecodeError) as err:
        raise FormatError(f"{model_dir}: cannot load the model ({type(err).__name__}: {err}); retrain it with "
                          "`mmaud-pipe train`") from err
    model.eval()
    return model, config


def run(shards_dir: Path, model_dir: Path, variant: Variant, *, quiet: bool = False) -> dict[str, Any]:
    read_manifest(shards_dir)
    manifest_hash = sha256_file(shards_dir / "manifest.json")
    batch = load_split(shards_dir, "train")
    with make_progress(disable=quiet) as progress:
        task = progress.add_task(f"train {variant.name}", total=variant.train.epochs, unit="epoch")

        def on_epoch(epoch: int, loss: float, val_rmse: float) -> None:
            progress.update(task, completed=epoch, description=f"train {variant.name} val {val_rmse:.2f} m")

        model, curve = train(batch, variant.model, variant.train, on_epoch=on_epoch)
    files = save_model(model, variant, manifest_hash, curve, model_dir)
    return {"variant": variant.name, "samples": len(batch), "final": curve[-1] if curve else {}, "files": files}
