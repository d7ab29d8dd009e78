"""`tune`'s output, `data/tuned/score.json` (a `TuneRecord`), read back by `score` and `predict`."""

from __future__ import annotations

from pathlib import Path

from pipeline.config import ScoreParams
from pipeline.errors import FormatError
from pipeline.evaluation.tuning import apply
from pipeline.records import TuneRecord


def read_tuned(path: Path) -> TuneRecord:
    try:
        return TuneRecord.from_json(path.read_text(), str(path))
    except OSError as err:
        raise FormatError(f"{path}: cannot read the tuned settings ({err}); run `mmaud-pipe tune`") from err


def tuned_params(params: ScoreParams, path: Path | None) -> ScoreParams:
    """score's params with the tuned settings of `path` over them (as they are without one)."""
    return params if path is None else apply(params, read_tuned(path))
