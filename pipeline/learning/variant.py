"""A trained variant as `data/models/<name>/` holds it (its model and the record that built it),
and the drone-type classifier's inference on flights."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import mapping
from pipeline.config import AssociationParams, ClassifierParams, DepthCorrectionParams
from pipeline.dataset import SampleBatch
from pipeline.errors import FormatError
from pipeline.learning.association import CandidateScorer
from pipeline.learning.classify import UNKNOWN, FlightTypes, TypeClassifier, classify_flights
from pipeline.learning.depth_correction import DepthCorrector
from pipeline.learning.model import FusionNet
from pipeline.learning.temporal import TemporalNet
from pipeline.records import ModelRecord


@dataclass(frozen=True)
class TrainedVariant:
    """A trained model of `train.variants` as loaded from disk: a per-frame fusion network, a
    temporal model, the drone-type classifier, a learned association or a depth correction, with
    the record of what built it."""

    name: str
    model: FusionNet | TemporalNet | TypeClassifier | CandidateScorer | DepthCorrector
    record: ModelRecord


def classifier_params(record: ModelRecord) -> ClassifierParams:
    return mapping.build(ClassifierParams, record.classifier, f"variant {record.variant}: classifier", FormatError)


def association_params(record: ModelRecord) -> AssociationParams:
    return mapping.build(AssociationParams, record.association, f"variant {record.variant}: association",
                         FormatError)


def depth_correction_params(record: ModelRecord) -> DepthCorrectionParams:
    return mapping.build(DepthCorrectionParams, record.depth_correction, f"variant {record.variant}: depth_correction",
                         FormatError)


@dataclass(frozen=True)
class TypedFlight:
    """A flight's predicted drone type."""

    classes: list[str]
    result: FlightTypes
    class_id: int  # the predicted type as the class id the recordings use (-1: unknown, or not in the map)

    @property
    def drone_type(self) -> str:
        return UNKNOWN if self.result.flight.unknown else self.classes[self.result.flight.index]

    def frame_types(self) -> list[str]:
        return [self.classes[k] for k in self.result.frame_probabilities.argmax(axis=1)]


def classifier_prior(record: ModelRecord) -> np.ndarray:
    """Where the classifier's tracks start: its training flights' mean position (else the origin)."""
    return np.asarray(record.prior_m or np.zeros(3), np.float64)


def classify(classifier: TrainedVariant, batch: SampleBatch, sequences: dict[str, np.ndarray]
             ) -> dict[str, TypedFlight]:
    """Each flight's predicted drone type by a trained classifier variant."""
    assert isinstance(classifier.model, TypeClassifier)
    params = classifier_params(classifier.record)
    ids = classifier.record.class_ids or {}
    results = classify_flights(classifier.model, batch, sequences, classifier_prior(classifier.record), params)
    return {name: TypedFlight(params.classes, r, -1 if r.flight.unknown else int(ids.get(params.classes[r.flight.index],
                                                                                            -1)))
            for name, r in results.items()}
