"""The method vocabulary, and the records the builders return (docs/EVALUATION.md).

A method is an estimator in one form over time: its name is `<estimator>:<form>`, or the
estimator alone where it has a single form (`constant`). The estimators without a trained
model are a closed set (`Estimator`); a trained variant's name (from params) is the estimator
of its methods (`VariantName`). `MethodName.parse` and `str(MethodName)` round-trip, and this
is the one module that spells a method name or splits one: every other module goes through
`MethodName` (tests/test_method_vocabulary.py holds that).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import NewType

import numpy as np

from pipeline.config import Modalities
from pipeline.errors import ConfigError
from pipeline.records import MethodKind

VariantName = NewType("VariantName", str)  # a trained variant (params train.variants): a learned estimator


class Estimator(StrEnum):
    """The estimators that need no trained model."""

    constant = "constant"  # the training flights' mean position: the sanity row every method must beat by far
    hold_last_cluster = "hold_last_cluster"
    hold_last_radar = "hold_last_radar"
    # a network's anchor without the network, per modalities (`ANCHORS`)
    reference_only = "reference_only"
    reference_only_lidar = "reference_only_lidar"
    reference_only_radar = "reference_only_radar"
    kalman = "kalman"  # the paper's LiDAR-only baseline
    candidates = "candidates"  # the classical candidates under the smoother and the tracker, no network
    # the classical candidates under a multi-target tracker: tracker = its causal drone track,
    # smoother = its offline global association, then the robust smoother (params score.multi_target)
    multi_target = "multi_target"
    # those of the candidates within 1 m of the truth under the same smoother and tracker: the bound
    # of sensing (kind oracle; built by score, which has the truth)
    oracle_association = "oracle_association"


class Form(StrEnum):
    """How an estimator's estimates become a track over time."""

    causal = "causal"  # a per-frame estimator: frames without evidence hold the last estimate
    # offline: gaps interpolated, then the paper's post-processing (section 2.3), `POST_PROCESSING`
    none = "none"
    smoothing = "smoothing"
    outlier_fix = "outlier_fix"
    outlier_fix_and_smoothing = "both"  # kalman: on the tracker's track
    # an offline smoother over each flight: over the frames' candidates the robust smoother (params
    # score.smoother); kalman: the RTS smoother over each of the tracker's tracks
    smoother = "smoother"
    # a causal tracker: over the frames' candidates the robust tracker (params score.tracker); kalman:
    # the filter with its track management (params score.kalman)
    tracker = "tracker"
    gru = "gru"  # a temporal network over a whole flight
    # the estimator's causal tracker over the causally clustered shards (`cluster --causal`):
    # causal end to end (`LIVE_TRACKERS`)
    live = "live"


POST_PROCESSING = (Form.none, Form.smoothing, Form.outlier_fix, Form.outlier_fix_and_smoothing)
SEPARATOR = ":"


@dataclass(frozen=True)
class MethodName:
    estimator: Estimator | VariantName
    form: Form | None = None  # None: the estimator's only form

    @classmethod
    def parse(cls, name: str) -> MethodName:
        """The name as metrics/score.json writes it; a ConfigError names what is wrong."""
        head, separator, tail = name.partition(SEPARATOR)
        if not head or (separator and tail not in set(Form)) or SEPARATOR in tail:
            raise ConfigError(f"method name {name!r}: `<estimator>` or `<estimator>:<form>` with a form among "
                              f"{', '.join(Form)}; see the method names in metrics/score.json")
        estimator = Estimator(head) if head in set(Estimator) else VariantName(head)
        return cls(estimator, Form(tail) if separator else None)

    def __str__(self) -> str:
        return str(self.estimator) if self.form is None else f"{self.estimator}{SEPARATOR}{self.form}"


# the anchor of a network of these modalities, without the network: its sanity row
ANCHORS = {Modalities.fusion: Estimator.reference_only, Modalities.lidar: Estimator.reference_only_lidar,
           Modalities.radar: Estimator.reference_only_radar}

# the classical method whose pooled RMSE chooses each section of params score that `tune` tunes
TUNED_BY = {"smoother": MethodName(Estimator.candidates, Form.smoother),
            "tracker": MethodName(Estimator.candidates, Form.tracker),
            "kalman": MethodName(Estimator.kalman, Form.tracker),
            "multi_target": MethodName(Estimator.multi_target, Form.tracker)}


# the causal trackers scored again over the causally clustered shards, each as `<estimator>:live`
LIVE_TRACKERS = (MethodName(Estimator.multi_target, Form.tracker), MethodName(Estimator.kalman, Form.tracker),
                 MethodName(Estimator.candidates, Form.tracker))


class VelocitySource(StrEnum):
    state = "state"  # the estimator's own velocity (filter / smoother state, temporal model)
    central_difference = "central_difference"  # of the track: offline methods
    backward_difference = "backward_difference"  # of the track: causal methods
    zero = "zero"


@dataclass(frozen=True)
class Method:
    name: MethodName
    kind: MethodKind
    causal: bool  # the estimator uses no frame after the one it estimates
    velocity_source: VelocitySource
    description: str
    position_m: np.ndarray  # (N, 3) in batch order
    velocity_mps: np.ndarray  # (N, 3)
    # It reads the kept Mid-360 clusters (in its LiDAR points or candidates): the shards'
    # static-background map is built from the whole flight and the LSTM keeps a cluster for
    # its whole track (blocks of up to 2 s), so those inputs look ahead: not causal end to end.
    reads_clusters: bool = True
    anchor: MethodName | None = None  # a per-frame network's own anchor without the network, in the same form
    position_std_m: np.ndarray | None = None  # (N, 3) the estimator's own 1-sigma, where it has one
    # its clusters came from causally clustered shards (`cluster --causal`), whatever the main shards are
    clusters_causal: bool = False


@dataclass(frozen=True)
class PerFrame:
    """Per-frame estimates of one estimator; frames where `known` is False have no evidence."""

    estimator: Estimator | VariantName
    kind: MethodKind
    description: str
    position_m: np.ndarray  # (N, 3)
    known: np.ndarray  # (N,) bool
    reads_clusters: bool = True  # False for a radar-only estimator
    anchor: Estimator | None = None  # the estimator it is judged against (a network: its anchor)
