"""report: metrics/score.html from what score wrote (score.json, score.md, predictions.parquet)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.evaluation.tables import plotted_methods
from pipeline.records import PageSummary, ScoreSummary
from pipeline.schema import GT_COLUMNS, GT_POSITION_COLUMNS, method_position_columns
from stages.formats.predictions import read_predictions
from stages.formats.score_page import FlightPlot, write_page


def run(metrics_path: Path, markdown_path: Path, predictions_path: Path, out_path: Path) -> PageSummary:
    for path, option in ((metrics_path, "--metrics"), (markdown_path, "--report")):
        if not path.is_file():
            raise InputError(f"{path}: not found; run `mmaud-pipe score` with {option} {path} first")
    summary = ScoreSummary.from_json(metrics_path.read_text(), str(metrics_path))
    table = read_predictions(predictions_path)
    shown = plotted_methods(summary)
    missing = [m for m in shown if method_position_columns(m)[0] not in table.column_names]
    if missing:
        raise InputError(f"{predictions_path}: no track of {missing[0]!r}, which {metrics_path} scores; "
                         "the two come from different score runs: rerun `mmaud-pipe score`")
    sequence = np.asarray(table.column("sequence").to_pylist(), dtype=object)
    stamps = table.column("stamp_ns").to_numpy()
    valid = table.column(GT_COLUMNS.valid).to_numpy(zero_copy_only=False)

    def xyz(columns: tuple[str, str, str], rows: np.ndarray) -> np.ndarray:
        return np.stack([table.column(name).to_numpy()[rows] for name in columns], axis=1)

    flights = []
    for name in summary.test_sequences:
        rows = np.flatnonzero(sequence == name)
        rows = rows[np.argsort(stamps[rows], kind="stable")]
        if not len(rows):
            raise InputError(f"{predictions_path}: no rows of test flight {name!r}; rerun `mmaud-pipe score`")
        truth = xyz(GT_POSITION_COLUMNS, rows)
        truth[~valid[rows]] = np.nan
        flights.append(FlightPlot(name=name, t_s=(stamps[rows] - stamps[rows][0]) / 1e9, truth_m=truth,
                                  tracks_m={m: xyz(method_position_columns(m), rows) for m in shown}))
    write_page(out_path, markdown_path.read_text(), flights)
    return PageSummary(path=str(out_path), flights=len(flights), methods_plotted=shown,
                       size_bytes=out_path.stat().st_size)
