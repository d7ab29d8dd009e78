"""The oracle association (docs/EVALUATION.md rule 16): what sensing allows. Of each frame's
classical candidates it keeps only those near the truth, then runs the smoother and the tracker
of `candidates:*` (same params) over them; over the causally clustered shards the same rule under the
causal tracker is `oracle_association:live`, so the split between sensing and association shows live
too. It reads the truth, so only `score` builds it (a
module of its own: `tune` and `predict`, which have no truth, never import it); its kind,
`oracle`, keeps it out of `best` and the verdict."""

from __future__ import annotations

import numpy as np

from pipeline.config import ScoreParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.evaluation.classical import smoother_methods
from pipeline.evaluation.live import as_live
from pipeline.evaluation.methods import Estimator, Form, Method
from pipeline.learning.association import candidate_positions
from pipeline.records import MethodKind

ORACLE_RADIUS_M = 1.0  # a candidate this near the truth is taken to be the drone's


def oracle_scale(batch: SampleBatch, truth_m: np.ndarray, radius_m: float = ORACLE_RADIUS_M) -> np.ndarray:
    """(N, T) the candidates' weights as `candidate_evidence` reads them (`var_scale`): 1 (kept
    as they are) for a candidate within `radius_m` of the truth `truth_m` (N, 3), inf (dropped)
    for every other one and for every candidate of a frame without truth (NaN)."""
    positions, valid, _ = candidate_positions(batch)
    distance_m = np.linalg.norm(positions.numpy() - truth_m[:, None], axis=2)  # NaN where no truth
    return np.where(valid.numpy() & (distance_m <= radius_m), 1.0, np.inf)


def _description() -> str:
    return f"oracle (reads the truth): the classical candidates within {ORACLE_RADIUS_M:g} m of the truth only"


def oracle_methods(batch: SampleBatch, sequences: dict[str, np.ndarray], prior_m: np.ndarray, params: ScoreParams,
                   truth_m: np.ndarray) -> list[Method]:
    """The smoother and the tracker of `candidates:*` (same params) over only the candidates
    within `ORACLE_RADIUS_M` of the truth `truth_m` (N, 3): the distance from them to a method is
    association, from them to zero sensing."""
    return smoother_methods(Estimator.oracle_association, MethodKind.oracle, _description(), batch, sequences,
                            prior_m, params, var_scale=oracle_scale(batch, truth_m))


def live_oracle_methods(live: SampleBatch, prior_m: np.ndarray, params: ScoreParams, truth_m: np.ndarray
                        ) -> list[Method]:
    """`oracle_association:live`: the causal tracker of `candidates:*` (same params) over only the
    candidates of `live` (`live.live_test_frames`, as the `:live` rows read them) within
    `ORACLE_RADIUS_M` of the truth `truth_m` (N, 3, in their order): beside the `:live` rows, the
    distance from it to one is association, from it to zero sensing."""
    return [as_live(m) for m in smoother_methods(Estimator.oracle_association, MethodKind.oracle, _description(),
                                                 live, sequences_of(live), prior_m, params,
                                                 var_scale=oracle_scale(live, truth_m), forms=(Form.tracker,))]
