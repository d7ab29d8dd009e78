"""view: one flight of the shards (and the tracks of score or predict) as a Foxglove MCAP."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import FormatError, InputError
from pipeline.evaluation.scoring import recorded_truth_m
from pipeline.records import ViewSummary
from pipeline.schema import position_columns
from stages.formats.flight_mcap import FlightFrames, write_flight_mcap
from stages.formats.shards import load_all
from stages.formats.trajectories import read_trajectory


def run(shards_dir: Path, out_path: Path, sequence: str, predictions_path: Path | None = None,
        methods: list[str] | None = None) -> ViewSummary:
    batch = load_all(shards_dir)
    flights = sequences_of(batch)
    if sequence not in flights:
        raise InputError(f"{shards_dir}: no sequence {sequence!r} (it holds {', '.join(flights)})")
    idx = flights[sequence]
    stamps = batch.stamp_ns[idx]
    tracks, stds = _tracks(predictions_path, sequence, stamps, methods) if predictions_path is not None else ({}, {})
    counts = write_flight_mcap(out_path, flight_frames(batch, idx, tracks, stds))
    return ViewSummary(sequence=sequence, frames=len(idx), messages=counts)


def flight_frames(batch: SampleBatch, idx: np.ndarray, tracks: dict[str, np.ndarray],
                  track_std: dict[str, np.ndarray]) -> FlightFrames:
    """A flight's frames as the shards hold them (Avia first, then the kept Mid-360 points)."""
    lidar, radar = batch.lidar_points.numpy(), batch.radar_points.numpy()
    lidar_count = batch.lidar_mask.sum(1).numpy()
    radar_count = batch.radar_mask.sum(1).numpy()
    avia = batch.lidar_avia_count.numpy()
    known = batch.radar_doppler_known.numpy()
    clusters, cluster_count = batch.clusters.numpy(), batch.cluster_count.numpy()
    truth = recorded_truth_m(batch)
    doppler = [batch.radar_doppler.numpy()[i, : radar_count[i]] if known[i]
               else np.full(radar_count[i], np.nan, np.float32) for i in idx]
    return FlightFrames(
        stamps_ns=batch.stamp_ns[idx], avia_m=[lidar[i, : avia[i]] for i in idx],
        mid360_kept_m=[lidar[i, avia[i] : lidar_count[i]] for i in idx],
        radar_m=[radar[i, : radar_count[i]] for i in idx],
        radar_age_s=[batch.radar_age_s.numpy()[i, : radar_count[i]] for i in idx], radar_doppler_mps=doppler,
        cluster_centroids_m=[clusters[i, : cluster_count[i], :3] for i in idx],
        cluster_probability=[clusters[i, : cluster_count[i], 3] for i in idx],
        truth_m=truth[idx], tracks_m=tracks, track_std_m=track_std)


def _tracks(path: Path, sequence: str, stamps_ns: np.ndarray, wanted: list[str] | None
            ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """method -> (n, 3) positions and 1-sigmas at the flight's frames, from score's
    predictions.parquet or a predict trajectory (NaN where the file has no row for a frame, or
    the method no uncertainty)."""
    try:
        names = pq.read_schema(path).names
    except (OSError, pa.ArrowInvalid) as err:
        raise FormatError(f"{path}: not a readable Parquet file ({err}); give score's predictions.parquet or a "
                          "trajectory of predict") from err
    x_m = position_columns("")[0]
    if x_m in names:  # predict's trajectory: one method, named in its metadata
        table = read_trajectory(path)
        method = (table.schema.metadata or {}).get(b"method", b"predict").decode()
        prefixes = {method: ""}
    elif any(n.endswith(f".{x_m}") for n in names):  # score's predictions: `<method>.x_m` ...
        table = pq.read_table(path)
        prefixes = {n[: -len(f".{x_m}")]: n[: -len(x_m)] for n in names if n.endswith(f".{x_m}")}
    else:
        raise FormatError(f"{path}: neither score's predictions nor a predict trajectory (no x_m columns)")
    if wanted:
        unknown = [w for w in wanted if w not in prefixes]
        if unknown:
            raise InputError(f"{path}: no method {unknown[0]!r} (it holds {', '.join(prefixes)})")
        prefixes = {w: prefixes[w] for w in wanted}
    rows = np.flatnonzero(np.asarray(table.column("sequence").to_pylist(), dtype=object) == sequence)
    if not len(rows):
        raise InputError(f"{path}: no rows of sequence {sequence!r}")
    at = table.column("stamp_ns").to_numpy()[rows]
    where = np.searchsorted(stamps_ns, at)
    hit = (where < len(stamps_ns)) & (stamps_ns[np.minimum(where, len(stamps_ns) - 1)] == at)

    def at_frames(columns: list[str]) -> np.ndarray:
        values = np.full((len(stamps_ns), 3), np.nan)
        if all(c in table.column_names for c in columns):
            values[where[hit]] = np.stack([table.column(c).to_numpy()[rows][hit] for c in columns], axis=1)
        return values

    positions = {method: at_frames(list(position_columns(p))) for method, p in prefixes.items()}
    # score's `<method>.std_<axis>_m` where the method has an uncertainty (a predict trajectory has none)
    sigmas = {method: at_frames(list(position_columns(f"{p}std_")) if p else ["-"]) for method, p in prefixes.items()}
    return positions, sigmas
