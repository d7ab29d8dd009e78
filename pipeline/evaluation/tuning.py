"""The estimators' settings chosen by code on training and validation flights, never the test
split: a coordinate search over a grid, each setting scored by the pooled position RMSE (against
the recorded truth) of the classical method it belongs to (`methods.TUNED_BY`), built by the
very builder whose methods `score` scores (`classical.classical_methods`):

- `smoother.*` by `candidates:smoother` (the offline smoother over the frames' candidates),
- `tracker.*` by `candidates:tracker` (the causal tracker),
- `kalman.*` by `kalman:tracker` (the LiDAR-only baseline's causal filter),
- `multi_target.*` by `multi_target:tracker` (the multi-target tracker's causal pass, where its
  tracks and drone scores are made; its global association reads the same settings).
The learned methods' smoothers and trackers use the same settings (`score.smoother`,
`score.tracker`): they are chosen without a network, so no trained model shapes them.
"""

from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np

from pipeline import mapping
from pipeline.config import ScoreParams, TuneParams
from pipeline.dataset import SampleBatch
from pipeline.errors import ConfigError
from pipeline.evaluation.classical import classical_methods
from pipeline.evaluation.methods import TUNED_BY
from pipeline.evaluation.metrics import errors
from pipeline.evaluation.scoring import recorded_truth_m
from pipeline.records import TuneCandidate, TuneRecord

SECTIONS = tuple(TUNED_BY)


def _positions(section: str, batch: SampleBatch, sequences: dict[str, np.ndarray], prior_m: np.ndarray,
               params: ScoreParams) -> np.ndarray:
    """The track of the method that judges `section`'s settings, built as `score` builds it."""
    (judge,) = classical_methods(batch, sequences, prior_m, params, wanted=TUNED_BY[section])
    return judge.position_m


def _rmse(position_m: np.ndarray, batch: SampleBatch, sequences: dict[str, np.ndarray]) -> float:
    truth = recorded_truth_m(batch)
    err = np.concatenate([errors(position_m[idx], truth[idx]) for idx in sequences.values()])
    return float(np.sqrt(np.mean(err**2))) if len(err) else float("nan")


def with_setting(params: ScoreParams, key: str, value: float) -> ScoreParams:
    """`params` with `<section>.<field>` set (checked like params.yaml)."""
    section, _, name = key.partition(".")
    if section not in SECTIONS or not name:
        raise ConfigError(f"params tune.grid.{key}: a setting of {', '.join(SECTIONS)} (e.g. smoother.process_noise)")
    inner = mapping.with_changes(getattr(params, section), f"params tune.grid.{section}", ConfigError, **{name: value})
    return mapping.with_changes(params, "params score", ConfigError, **{section: inner})


def tune(batch: SampleBatch, sequences: dict[str, np.ndarray], prior_m: np.ndarray, params: ScoreParams,
         tuning: TuneParams, on_step: Callable[[], None] | None = None) -> TuneRecord:
    """Coordinate search: `tuning.passes` times over the grid's settings in order, each set to the
    value with the lowest RMSE of its method, the others held at their current values. A method
    reads only its own section, so a section's settings met before (the current value of the
    next key, every value again in a later pass) are scored once."""
    chosen = params
    candidates: list[TuneCandidate] = []
    rmse_of: dict[tuple[str, str], float] = {}
    for round_ in range(tuning.passes):
        for key, values in tuning.grid.items():
            section = key.partition(".")[0]
            scored = []
            for value in values:
                trial = with_setting(chosen, key, value)
                settings = (section, json.dumps(mapping.plain(getattr(trial, section)), sort_keys=True))
                if settings not in rmse_of:
                    rmse_of[settings] = _rmse(_positions(section, batch, sequences, prior_m, trial), batch, sequences)
                rmse = rmse_of[settings]
                scored.append((rmse, value))
                candidates.append(TuneCandidate(parameter=key, value=float(value), round=round_ + 1,
                                                position_rmse_m=round(rmse, 4)))
                if on_step:
                    on_step()
            best = min(scored, key=lambda s: (not np.isfinite(s[0]), s[0]))[1]  # ties: the first listed
            chosen = with_setting(chosen, key, best)
    picked = {key: float(mapping.plain(getattr(chosen, key.partition(".")[0]))[key.partition(".")[2]])
              for key in tuning.grid}
    return TuneRecord(chosen=picked, candidates=candidates, flights=list(sequences), splits=list(tuning.splits))


def apply(params: ScoreParams, record: TuneRecord) -> ScoreParams:
    """`params` with the tuned settings of `record`."""
    for key, value in record.chosen.items():
        params = with_setting(params, key, value)
    return params
