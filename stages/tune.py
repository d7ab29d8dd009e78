"""tune stage: score's estimator settings chosen on the tuning splits' flights -> data/tuned/score.json.

Reads only the splits `tune.splits` names (never the test split: the params refuse it), runs the
coordinate search of `pipeline.evaluation.tuning`, and writes every candidate's figure beside the
chosen values. `score --tuned` and `predict --tuned` apply them over params.yaml's score section.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.config import ScoreParams, TuneParams
from pipeline.dataset import concat, sequences_of, truth_mean
from pipeline.evaluation.tuning import tune
from pipeline.records import TuneRecord
from stages.formats.atomic import disk_full_as_error, output_lock, write_json
from stages.formats.shards import load_split
from stages.progress import make_progress


def run(tuning: TuneParams, params: ScoreParams, shards_dir: Path, out_path: Path, *, quiet: bool = False
        ) -> TuneRecord:
    """Holds `out_path`'s directory for the whole run: a second run into it is a BusyError."""
    with output_lock(out_path.parent, "tune"), disk_full_as_error(out_path.parent):
        batch = concat([load_split(shards_dir, split) for split in tuning.splits])
        train = load_split(shards_dir, "train")
        prior = truth_mean(train.gt_position_m.numpy(), train.gt_valid.numpy())  # as `train` records it
        with make_progress(disable=quiet) as progress:
            task = progress.add_task("tune", total=tuning.passes * sum(len(v) for v in tuning.grid.values()),
                                     unit="trial")
            record = tune(batch, sequences_of(batch), prior, params, tuning,
                          on_step=lambda: progress.advance(task))
        out_path.parent.mkdir(parents=True, exist_ok=True)
        write_json(out_path, record)
    return record
