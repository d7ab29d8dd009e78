"""A trained variant on disk (fusion network, temporal model, drone-type classifier, learned
association or depth correction):
`data/models/<variant>/`.

Weights are safetensors (no pickle from data) with their config in the metadata as well as
beside them in JSON, so a directory is never a set of weights without the shape that built
them. The directory is written whole (temporary directory, then rename).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from pipeline import mapping
from pipeline.config import (
    AssociationParams,
    ClassifierParams,
    DepthCorrectionParams,
    FusionConfig,
    TemporalConfig,
    Variant,
)
from pipeline.errors import FormatError, InputError
from pipeline.learning.association import CandidateScorer
from pipeline.learning.classify import TypeClassifier
from pipeline.learning.depth_correction import DepthCorrector
from pipeline.learning.model import FusionNet
from pipeline.learning.temporal import TemporalNet
from pipeline.learning.variant import TrainedVariant
from pipeline.records import ClassifierCalibration, EpochRecord, ModelRecord
from pipeline.schema import MODEL_CONFIG, MODEL_CURVE, MODEL_CURVE_PLOT, MODEL_WEIGHTS
from stages.formats.atomic import TMP_PREFIX, atomic_path, sha256_file

RETRAIN = "retrain it with `mmaud-pipe train`"
Model = FusionNet | TemporalNet | TypeClassifier | CandidateScorer | DepthCorrector


def state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Contiguous tensors, as safetensors wants them."""
    return {k: v.contiguous() for k, v in model.state_dict().items()}


def save_model(model: Model, variant: Variant,
               manifest_sha256: str, curve: list[EpochRecord], best_epoch: int, curve_png: bytes, model_dir: Path,
               prior_m: list[float] | None = None, class_ids: dict[str, int] | None = None,
               calibration: ClassifierCalibration | None = None, world_size: int = 1) -> dict[str, str]:
    """Weights, config, curve and its plot, replacing `model_dir` whole: a killed run never
    pairs new weights with an old config. Returns the sha256 of weights and config."""
    from safetensors.torch import save_file

    record = ModelRecord(variant=variant.name, model=mapping.plain(variant.model), train=mapping.plain(variant.train),
                         shard_manifest_sha256=manifest_sha256, best_epoch=best_epoch,
                         temporal=mapping.plain(variant.temporal) if variant.temporal else None, prior_m=prior_m,
                         classifier=mapping.plain(variant.classifier) if variant.classifier else None,
                         association=mapping.plain(variant.association) if variant.association else None,
                         depth_correction=(mapping.plain(variant.depth_correction) if variant.depth_correction
                                           else None),
                         class_ids=class_ids, calibration=calibration,
                         world_size=world_size)
    text = record.to_json()
    with atomic_path(model_dir) as tmp:
        tmp.mkdir()
        save_file(state(model), str(tmp / MODEL_WEIGHTS),
                  metadata={"config": json.dumps(mapping.plain(record), sort_keys=True)})
        (tmp / MODEL_CONFIG).write_text(text)
        (tmp / MODEL_CURVE).write_text(json.dumps([mapping.plain(c) for c in curve], indent=1) + "\n")
        (tmp / MODEL_CURVE_PLOT).write_bytes(curve_png)
    return {n: sha256_file(model_dir / n) for n in (MODEL_WEIGHTS, MODEL_CONFIG)}


def is_model_dir(path: Path) -> bool:
    """A finished model directory; never a killed run's temporary (`.tmp-<variant>.<pid>`)."""
    return not path.name.startswith(TMP_PREFIX) and (path / MODEL_CONFIG).exists()


def load_model(model_dir: Path) -> tuple[Model, ModelRecord]:
    """Weights + the config that built them, in eval mode: a per-frame FusionNet, a
    TemporalNet when the record carries a temporal config, a TypeClassifier for a classifier,
    a CandidateScorer for a learned association, a DepthCorrector for a depth correction."""
    from safetensors.torch import load_file

    where = str(model_dir / MODEL_CONFIG)
    try:
        record = ModelRecord.from_json((model_dir / MODEL_CONFIG).read_text(), where)
        config = mapping.build(FusionConfig, record.model, f"{where}: model", FormatError)
        model: Model = FusionNet(config)
        if record.temporal is not None:
            temporal = mapping.build(TemporalConfig, record.temporal, f"{where}: temporal", FormatError)
            model = TemporalNet(config, temporal)
        if record.classifier is not None:
            classifier = mapping.build(ClassifierParams, record.classifier, f"{where}: classifier", FormatError)
            model = TypeClassifier(len(classifier.classes), classifier.hidden_size, len(classifier.features))
        if record.association is not None:
            model = CandidateScorer(mapping.build(AssociationParams, record.association, f"{where}: association",
                                                  FormatError))
        if record.depth_correction is not None:
            model = DepthCorrector(mapping.build(DepthCorrectionParams, record.depth_correction,
                                                 f"{where}: depth_correction", FormatError))
        model.load_state_dict(load_file(str(model_dir / MODEL_WEIGHTS)))
    except FormatError as err:
        raise FormatError(f"{err}; {RETRAIN}") from err
    except (OSError, RuntimeError, ValueError) as err:
        raise FormatError(f"{model_dir}: cannot load the model ({type(err).__name__}: {err}); {RETRAIN}") from err
    model.eval()
    return model, record


def load_variants(models_dir: Path) -> list[TrainedVariant]:
    """Every trained variant under `models_dir` (one sub-directory each), by name."""
    names = sorted(p.name for p in models_dir.iterdir() if is_model_dir(p)) if models_dir.is_dir() else []
    if not names:
        raise InputError(f"{models_dir}: no trained models; run `mmaud-pipe train` (or `dvc repro`)")
    return [TrainedVariant(name, *load_model(models_dir / name)) for name in names]
