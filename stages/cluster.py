"""cluster stage: extracted sequences -> LSTM-filtered, zero-padded Parquet shards.

Phase 1 (per sequence, in parallel): clustering and tracklets (`pipeline.cluster.sequence`);
each worker spills its sequence's foreground points to a temporary file and hands back only
the tracklet features. Then the LSTM filter is trained on the training split's tracklets, scored
on every split and applied everywhere. Phase 2 (per sequence): shard rows from the spill.
The main process holds one sequence's points at a time, however many sequences there are.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from pipeline import mapping
from pipeline.cluster.sequence import (
    ClusterFilterResult,
    SequenceTracklets,
    apply_cluster_filter,
    foreground_clusters,
    frames_drone_cluster_kept,
    label_tracklets,
    model_inputs,
    split_of,
    static_background,
    train_and_score_cluster_filter,
)
from pipeline.config import RUNTIME_ONLY, ClusterFilterParams, ClusterParams, fingerprint
from pipeline.errors import ConfigError, InputError
from pipeline.records import (
    ClusterSummary,
    FilterRecord,
    Overflow,
    SchemaField,
    ShardEntry,
    ShardManifest,
    SplitSequenceStats,
)
from pipeline.schema import (
    AVIA_COLUMNS,
    FILTER_DIR,
    GT_COLUMNS,
    GT_POSITION_COLUMNS,
    MAX_CLUSTERS,
    MID360_COLUMNS,
    RADAR_COLUMNS,
    SHARD_FORMAT,
    SHARD_MANIFEST,
    SHARD_VERSION,
    shard_schema,
)
from stages.executors import run_tasks
from stages.formats.atomic import (
    TMP_PREFIX,
    clean_stale_temporaries,
    disk_full_as_error,
    output_lock,
    remove,
    scratch_beside,
    sha256_file,
    write_json,
)
from stages.formats.cluster_filter import load_cluster_filter, save_cluster_filter
from stages.formats.extracted import finished_extraction, list_column_frames, read_extracted
from stages.formats.foreground import CARRIED, Foreground, foreground_file, write_foreground
from stages.formats.shards import shard_rows, write_manifest, write_shards
from stages.progress import Task, Ticker


@dataclass(frozen=True)
class ClusterJob:
    extracted: Path
    spill_dir: Path
    params: ClusterParams


def cluster_sequence(job: ClusterJob, ticker: Ticker) -> SequenceTracklets:
    """Phase 1 of one sequence: clusters, tracklets, labels; its points go to the spill."""
    table = read_extracted(job.extracted, [*CARRIED, MID360_COLUMNS.xyz])
    if table.num_rows == 0:
        raise InputError(f"{job.extracted}: no frames; rerun extract on its bags")
    name = table.column("sequence")[0].as_py()
    drone = table.column("drone")[0].as_py()
    frames = list_column_frames(table.column(MID360_COLUMNS.xyz), 3)
    gt_valid = table.column(GT_COLUMNS.valid).to_numpy(zero_copy_only=False)
    gt = np.stack([table.column(name).to_numpy(zero_copy_only=False) for name in GT_POSITION_COLUMNS], axis=1)
    gt = np.nan_to_num(gt.astype(np.float64), nan=0.0)
    static = static_background(frames, job.params)
    foreground, clusters = [], []
    for fg, frame_clusters in foreground_clusters(frames, static, job.params):
        foreground.append(fg)
        clusters.append(frame_clusters)
        ticker.tick()
    write_foreground(foreground_file(job.spill_dir, name), table, foreground, [c.labels for c in clusters])
    static_count = len(static[-1]) if static else 0  # the map the last frame is cleaned with
    result = label_tracklets(name, drone, table.column("stamp_ns").to_numpy(), clusters, gt, gt_valid,
                             sum(len(f) for f in frames), sum(len(f) for f in foreground), static_count, job.params)
    ticker.flush()
    return result


def _write_sequence_shards(seq: SequenceTracklets, split: str, keep_probability: list[np.ndarray], spill_dir: Path,
                           shards_dir: Path, params: ClusterParams, overflow: Overflow) -> list[ShardEntry]:
    """Phase 2 of one sequence: shard rows from its spill."""
    spill = Foreground(foreground_file(spill_dir, seq.name))
    try:
        inputs = model_inputs(spill.frames(AVIA_COLUMNS.xyz, 3), spill.foreground(), spill.labels(),
                              seq.centroids, keep_probability, spill.frames(RADAR_COLUMNS.xyz, 3),
                              spill.optional_frames(RADAR_COLUMNS.doppler, 1), spill.integers(RADAR_COLUMNS.age_ns),
                              params, overflow)
        rows = shard_rows(spill.table, split, inputs, params.lidar_pad, params.radar_pad)
        return write_shards(rows, seq.name, split, shards_dir, params.lidar_pad, params.radar_pad,
                            fingerprint(_recorded_params(params)))
    finally:
        spill.close()


def _move_into_place(staged: Path, shards_dir: Path, entries: list[ShardEntry]) -> None:
    """The staged shards and filter over the old ones; shards of an earlier run that this one
    did not write go. The old manifest goes first."""
    remove(shards_dir / SHARD_MANIFEST)
    for path in sorted(p for p in staged.rglob("*") if p.is_file()):
        target = shards_dir / path.relative_to(staged)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, target)
    wanted = {e.path for e in entries}
    for stale in shards_dir.rglob("*.parquet"):
        rel = stale.relative_to(shards_dir)
        if rel.as_posix() not in wanted and not rel.parts[0].startswith(TMP_PREFIX):
            remove(stale)


def _recorded_params(params: ClusterParams) -> dict[str, Any]:
    """The params as the shards record them (the manifest, and their fingerprint in every
    shard). The shard format names `cluster.tracklets` by its old key `tracks`: renaming it
    there would change every shard's bytes for no change in content."""
    return {("tracks" if key == "tracklets" else key): value for key, value in mapping.plain(params).items()}


def _without_runtime(values: dict[str, Any]) -> dict[str, Any]:
    """The params as the manifest records them: where and how widely the run went left out."""
    return values | dict.fromkeys(k for k in RUNTIME_ONLY if k in values)


def run(params: ClusterParams, extracted_dir: Path, shards_dir: Path, *, metrics_path: Path | None = None,
        quiet: bool = False, filter_dir: Path | None = None, only_splits: tuple[str, ...] = ()) -> ClusterSummary:
    """Holds `shards_dir` for the whole run: a second run into it is a BusyError. With
    `filter_dir` (a trained run's `filter/`) the LSTM filter is not trained but applied, so
    recordings without ground truth can be clustered. With `only_splits` only the sequences of
    those splits (`params.splits`) are clustered and written (the demo's live shards: the test
    flights, with the filter trained offline)."""
    with output_lock(shards_dir, "cluster"), disk_full_as_error(shards_dir):
        return _run(params, extracted_dir, shards_dir, metrics_path=metrics_path, quiet=quiet, filter_dir=filter_dir,
                    only_splits=only_splits)


def _of_splits(files: list[Path], params: ClusterParams, only_splits: tuple[str, ...]) -> list[Path]:
    """The extracted sequences whose split is among `only_splits` (all when it is empty)."""
    if not only_splits:
        return files
    unknown = sorted(set(only_splits) - {*params.splits, "other"})
    if unknown:
        raise ConfigError(f"--split {unknown[0]!r}: not a split of params cluster.splits ({', '.join(params.splits)})")
    chosen = []
    for path in files:
        first = pq.ParquetFile(path).read_row_group(0, columns=["sequence", "drone"]).slice(0, 1).to_pylist()
        if first and split_of(first[0]["sequence"], first[0]["drone"], params.splits) in only_splits:
            chosen.append(path)
    if not chosen:
        raise InputError(f"{files[0].parent if files else 'extracted'}: no sequence of split(s) "
                         f"{', '.join(only_splits)}; check params cluster.splits")
    return chosen


def _filter(sequences: list[SequenceTracklets], splits: dict[str, str], params: ClusterParams, filter_dir: Path | None
            ) -> tuple[ClusterFilterResult, ClusterFilterParams, bool]:
    """(result, the filter's params, whether it was trained here)."""
    if filter_dir is None:
        return train_and_score_cluster_filter(sequences, splits, params), params.filter, True
    model, given = load_cluster_filter(filter_dir)
    given = replace(given, keep_threshold=params.filter.keep_threshold)
    return apply_cluster_filter(model, sequences, splits, replace(params, filter=given)), given, False


def _run(params: ClusterParams, extracted_dir: Path, shards_dir: Path, *, metrics_path: Path | None,
         quiet: bool, filter_dir: Path | None, only_splits: tuple[str, ...]) -> ClusterSummary:
    files = _of_splits(finished_extraction(extracted_dir), params, only_splits)
    import torch

    torch.set_num_threads(1)
    shards_dir.mkdir(parents=True, exist_ok=True)
    clean_stale_temporaries(shards_dir)
    with scratch_beside(shards_dir) as spill_dir:
        staged = spill_dir / "staged"  # the new shards and filter, moved into place only once all are written
        tasks = [Task(path.stem, pq.ParquetFile(path).metadata.num_rows, ClusterJob(path, spill_dir, params))
                 for path in files]
        sequences = run_tasks(cluster_sequence, tasks, workers=params.workers, description="cluster", unit="frame",
                              quiet=quiet, executor=params.executor, ray_address=params.ray_address)
        splits = {s.name: split_of(s.name, s.drone, params.splits) for s in sequences}
        result, filter_params, trained = _filter(sequences, splits, params, filter_dir)
        overflow = Overflow()
        entries: list[ShardEntry] = []
        for s in sequences:
            entries += _write_sequence_shards(s, splits[s.name], result.keep_probability[s.name], spill_dir,
                                              staged, params, overflow)
        filter_files = save_cluster_filter(result.model, staged / FILTER_DIR, filter_params, result.metrics.get("test"))
        manifest = ShardManifest(
            format=SHARD_FORMAT, format_version=SHARD_VERSION,
            schema=[SchemaField(f.name, str(f.type)) for f in shard_schema(params.lidar_pad, params.radar_pad)],
            lidar_pad=params.lidar_pad, radar_pad=params.radar_pad, max_clusters=MAX_CLUSTERS,
            params=_without_runtime(_recorded_params(params)), params_hash=fingerprint(_recorded_params(params)),
            inputs={p.name: sha256_file(p) for p in files}, splits={name: splits[name] for name in sorted(splits)},
            shards=sorted(entries, key=lambda e: e.path), overflow=overflow,
            filter=FilterRecord(files=filter_files, metrics=result.metrics, trained=trained))
        # Everything is written (a full disk or bad input stopped us before this line with the
        # earlier shards intact); the manifest's content is complete too. Now renames only: the
        # old manifest goes, the staged files move into place, the new manifest comes last, so a
        # run killed in between leaves shards without a manifest, which every reader refuses.
        write_manifest(shards_dir, manifest, before_replace=lambda: _move_into_place(staged, shards_dir, entries))
    summary = ClusterSummary(
        filter=result.metrics, overflow=overflow,
        sequences={s.name: SplitSequenceStats(**mapping.plain(s.stats), split=splits[s.name],
                                              frames_drone_cluster_kept=frames_drone_cluster_kept(
                                                  s, result.keep_probability[s.name], filter_params.keep_threshold))
                   for s in sequences},
        shards=len(entries), samples=sum(e.rows for e in entries))
    if metrics_path is not None:
        write_json(metrics_path, summary)
    return summary
