"""cluster stage: extracted sequences -> LSTM-filtered, zero-padded Parquet shards.

Per sequence (in parallel): static-background removal, HDBSCAN per Mid-360 frame, tracks
through blocks of K frames, 9-D feature sequences, ground-truth labels. Then the LSTM
filter is trained on the training split's tracks only, scored on the test split, and
applied everywhere; each frame's LiDAR input is its Avia points plus the Mid-360 points of
the kept clusters. Shards, manifest, filter weights and metrics are written atomically.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.cluster.background import BackgroundParams, foreground_mask, static_voxels
from pipeline.cluster.clusters import HdbscanParams, cluster_frame
from pipeline.cluster.lstm_filter import (
    FilterParams,
    classification_metrics,
    config_dict,
    drone_probability,
    train_filter,
)
from pipeline.cluster.tracks import Track, TrackParams, build_tracks, track_features, track_label
from pipeline.errors import ConfigError, InputError
from pipeline.padding import pad
from pipeline.schema import (
    EXTRACT_FILE,
    EXTRACT_RUN_SUMMARY,
    MAX_CLUSTERS,
    SHARD_FILE,
    SHARD_FORMAT,
    SHARD_MANIFEST,
    SHARD_MAX_ROWS,
    SHARD_ROW_GROUP_ROWS,
    SHARD_VERSION,
    shard_schema,
    with_format_metadata,
)
from stages.io.atomic import atomic_path, clean_stale_temporaries, remove, sha256_file, write_bytes_atomic
from stages.io.tables import list_column_frames, read_extracted
from stages.progress import Ticker, run_tasks

FILTER_DIR = "filter"


@dataclass(frozen=True)
class ClusterParams:
    background: BackgroundParams = field(default_factory=BackgroundParams)
    hdbscan: HdbscanParams = field(default_factory=HdbscanParams)
    tracks: TrackParams = field(default_factory=TrackParams)
    filter: FilterParams = field(default_factory=FilterParams)
    lidar_pad: int = 64
    radar_pad: int = 32
    radar_max_range_m: float = 80.0  # range gate: the radar's far ghosts (100-400 m) never reach a shard
    # split -> drone names or sequence-name globs; unmatched sequences go to "other"
    splits: dict[str, list[str]] = field(default_factory=lambda: {
        "train": ["mavic2", "mavic3", "phantom4"], "test": ["m300"]})
    workers: int = 2

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ClusterParams:
        sections = {"background": BackgroundParams, "hdbscan": HdbscanParams, "tracks": TrackParams,
                    "filter": FilterParams}
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"params cluster: unknown keys {sorted(unknown)}")
        kwargs: dict[str, Any] = {}
        for key, value in values.items():
            if key in sections:
                bad = set(value or {}) - set(sections[key].__dataclass_fields__)
                if bad:
                    raise ConfigError(f"params cluster.{key}: unknown keys {sorted(bad)}")
                kwargs[key] = sections[key](**(value or {}))
            else:
                kwargs[key] = value
        params = cls(**kwargs)
        if "train" not in params.splits:
            raise ConfigError("params cluster.splits needs a 'train' split for the LSTM filter")
        return params

    def fingerprint(self) -> str:
        content = {k: v for k, v in asdict(self).items() if k != "workers"}
        return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class SequenceClusters:
    name: str
    path: Path
    drone: str | None
    stamps_ns: np.ndarray
    points: list[np.ndarray]  # per frame: foreground points (P, 3)
    labels: list[np.ndarray]  # per frame: cluster label per foreground point
    features: list[np.ndarray]  # per frame: (C, 9)
    centroids: list[np.ndarray]  # per frame: (C, 3)
    tracks: list[Track]
    track_labels: np.ndarray
    stats: dict[str, Any]


def finished_extraction(extracted_dir: Path) -> list[Path]:
    """The sequence files a finished `extract` run lists; an error if it did not finish."""
    summary_path = extracted_dir / EXTRACT_RUN_SUMMARY
    try:
        sequences = json.loads(summary_path.read_text())["sequences"]
    except FileNotFoundError as err:
        raise InputError(f"{summary_path}: missing, so extract did not finish; rerun `mmaud-pipe extract`") from err
    except (OSError, ValueError, KeyError) as err:
        raise InputError(f"{summary_path}: unreadable ({err}); rerun `mmaud-pipe extract --force`") from err
    files = [extracted_dir / EXTRACT_FILE.format(sequence=name) for name in sequences]
    missing = [f.name for f in files if not f.exists()]
    if missing or not files:
        raise InputError(f"{extracted_dir}: extract's summary lists {missing or 'no sequences'} that are not "
                         "there; rerun `mmaud-pipe extract`")
    return files


def split_of(sequence: str, drone: str | None, splits: dict[str, list[str]]) -> str:
    for split, patterns in splits.items():
        for pattern in patterns:
            if drone == pattern or fnmatch.fnmatch(sequence, pattern):
                return split
    return "other"


def cluster_sequence(path: Path, params: ClusterParams, ticker: Ticker) -> SequenceClusters:
    table = read_extracted(path, ["sequence", "stamp_ns", "drone", "mid360_xyz", "gt_valid",
                                  "gt_x_m", "gt_y_m", "gt_z_m"])
    if table.num_rows == 0:
        raise InputError(f"{path}: no frames; rerun extract on its bags")
    name = table.column("sequence")[0].as_py()
    drone = table.column("drone")[0].as_py()
    stamps = table.column("stamp_ns").to_numpy()
    frames = list_column_frames(table.column("mid360_xyz"), 3)
    gt_valid = table.column("gt_valid").to_numpy(zero_copy_only=False)
    gt = np.stack([table.column(f"gt_{a}_m").to_numpy(zero_copy_only=False) for a in "xyz"], axis=1)
    gt = np.nan_to_num(gt.astype(np.float64), nan=0.0)
    static = static_voxels(frames, params.background) if params.background.enabled else np.empty(0, np.int64)
    points, labels, features, centroids = [], [], [], []
    raw_points = fg_points = recovered = gt_frames = 0
    for f, frame in enumerate(frames):
        fg = frame[foreground_mask(frame, static, params.background)]
        clusters = cluster_frame(fg, params.hdbscan)
        points.append(fg)
        labels.append(clusters.labels)
        features.append(clusters.features)
        centroids.append(clusters.centroids)
        raw_points += len(frame)
        fg_points += len(fg)
        if gt_valid[f]:
            gt_frames += 1
            if len(clusters.centroids) and np.linalg.norm(clusters.centroids - gt[f], axis=1).min() <= \
                    params.tracks.label_distance_m:
                recovered += 1
        ticker.tick()
    tracks = build_tracks(centroids, stamps, params.tracks)
    track_labels = np.array([track_label(t, centroids, gt, gt_valid, params.tracks) for t in tracks], np.int64)
    ticker.flush()
    n_clusters = sum(len(c) for c in centroids)
    stats = {"frames": len(frames), "points_raw": int(raw_points), "points_foreground": int(fg_points),
             "static_voxels": len(static), "clusters": int(n_clusters),
             "clusters_per_frame": round(n_clusters / max(len(frames), 1), 3),
             "frames_with_gt": int(gt_frames), "frames_drone_cluster_found": int(recovered),
             "tracks": len(tracks), "tracks_drone": int((track_labels == 1).sum()),
             "tracks_unlabelled": int((track_labels == -1).sum())}
    return SequenceClusters(name, path, drone, stamps, points, labels, features, centroids, tracks, track_labels,
                            stats)


def _frame_rows(seq: SequenceClusters, split: str, keep_prob: list[np.ndarray], params: ClusterParams,
                overflow: dict[str, int]) -> pa.Table:
    """One shard row per frame: Avia + kept Mid-360 cluster points, radar, GT, kept centroids."""
    table = read_extracted(seq.path, ["sequence", "frame_index", "stamp_ns", "drone", "class_id", "gt_valid",
                                      "gt_stamp_ns", "gt_x_m", "gt_y_m", "gt_z_m", "avia_xyz", "radar_xyz",
                                      "radar_doppler"])
    avia = list_column_frames(table.column("avia_xyz"), 3)
    radar = list_column_frames(table.column("radar_xyz"), 3)
    doppler = list_column_frames(table.column("radar_doppler"), 1)
    n = table.num_rows
    lidar_points = np.zeros((n, params.lidar_pad, 3), np.float32)
    radar_points = np.zeros((n, params.radar_pad, 3), np.float32)
    radar_doppler = np.zeros((n, params.radar_pad), np.float32)
    clusters = np.zeros((n, MAX_CLUSTERS, 4), np.float32)
    lidar_count = np.zeros(n, np.int16)
    avia_count = np.zeros(n, np.int16)
    radar_count = np.zeros(n, np.int16)
    cluster_count = np.zeros(n, np.int8)
    threshold = params.filter.keep_threshold
    for f in range(n):
        prob = keep_prob[f]
        kept = np.flatnonzero(prob >= threshold)
        kept = kept[np.argsort(-prob[kept], kind="stable")]
        mid = seq.points[f][np.isin(seq.labels[f], kept)]
        merged = np.concatenate([avia[f], mid])
        lidar_points[f], lidar_count[f], over = pad(merged, params.lidar_pad)
        avia_count[f] = min(len(avia[f]), lidar_count[f])
        overflow["lidar"] += int(over)
        radar_in = np.concatenate([radar[f], doppler[f]], axis=1)
        in_range = (radar[f] ** 2).sum(axis=1) <= params.radar_max_range_m**2
        overflow["radar_range_gated"] += int((~in_range).sum())
        radar_in = radar_in[in_range]
        padded, radar_count[f], over = pad(radar_in, params.radar_pad)
        radar_points[f], radar_doppler[f] = padded[:, :3], padded[:, 3]
        overflow["radar"] += int(over)
        top = kept[:MAX_CLUSTERS]
        cluster_count[f] = len(top)
        clusters[f, : len(top), :3] = seq.centroids[f][top]
        clusters[f, : len(top), 3] = prob[top]
        overflow["clusters"] += int(len(kept) > MAX_CLUSTERS)
    gt_valid = table.column("gt_valid").to_numpy(zero_copy_only=False)
    schema = shard_schema(params.lidar_pad, params.radar_pad)

    def fixed(values: np.ndarray, width: int) -> pa.Array:
        flat = np.ascontiguousarray(values, dtype="<f4").view(np.uint8).reshape(-1)
        return pa.FixedSizeBinaryArray.from_buffers(pa.binary(width), n, [None, pa.py_buffer(flat)])

    cols = {
        "sequence": table.column("sequence"), "frame_index": table.column("frame_index"),
        "stamp_ns": table.column("stamp_ns"), "split": pa.array([split] * n, pa.string()),
        "drone": table.column("drone"), "class_id": table.column("class_id"),
        "gt_valid": pa.array(gt_valid),
        "gt_stamp_ns": pa.array(table.column("gt_stamp_ns").fill_null(0).to_numpy(), pa.int64()),
        **{f"gt_{a}_m": pa.array(np.nan_to_num(table.column(f"gt_{a}_m").to_numpy(zero_copy_only=False)
                                               .astype(np.float64), nan=0.0)) for a in "xyz"},
        "lidar_count": pa.array(lidar_count), "lidar_avia_count": pa.array(avia_count),
        "lidar_points": fixed(lidar_points, params.lidar_pad * 12),
        "radar_count": pa.array(radar_count), "radar_points": fixed(radar_points, params.radar_pad * 12),
        "radar_doppler": fixed(radar_doppler, params.radar_pad * 4),
        "cluster_count": pa.array(cluster_count), "clusters": fixed(clusters, MAX_CLUSTERS * 16),
    }
    return pa.table([cols[f.name] for f in schema], schema=schema)


def write_shards(rows: pa.Table, seq_name: str, split: str, shards_dir: Path, params: ClusterParams,
                 fingerprint: str) -> list[dict[str, Any]]:
    schema = with_format_metadata(shard_schema(params.lidar_pad, params.radar_pad), SHARD_FORMAT, SHARD_VERSION,
                                  {"lidar_pad": str(params.lidar_pad), "radar_pad": str(params.radar_pad),
                                   "params": fingerprint})
    entries = []
    for index, start in enumerate(range(0, max(rows.num_rows, 1), SHARD_MAX_ROWS)):
        part = rows.slice(start, SHARD_MAX_ROWS).cast(schema)
        rel = SHARD_FILE.format(split=split, sequence=seq_name, index=index)
        path = shards_dir / rel
        with atomic_path(path) as tmp:
            pq.write_table(part, tmp, row_group_size=SHARD_ROW_GROUP_ROWS, compression="zstd",
                           compression_level=3, use_dictionary=["sequence", "split", "drone"],
                           write_statistics=["sequence", "stamp_ns", "split"])
        entries.append({"path": rel, "rows": part.num_rows, "sha256": sha256_file(path),
                        "sequence": seq_name, "split": split})
    return entries


def _save_filter(model: Any, directory: Path, params: ClusterParams, metrics: dict[str, Any]) -> dict[str, str]:
    from safetensors.torch import save_file

    directory.mkdir(parents=True, exist_ok=True)
    weights = directory / "lstm_filter.safetensors"
    with atomic_path(weights) as tmp:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp),
                  metadata={"config": json.dumps(config_dict(params.filter), sort_keys=True)})
    config = directory / "lstm_filter.json"
    write_bytes_atomic(config, (json.dumps({"config": config_dict(params.filter), "test_metrics": metrics},
                                           indent=2, sort_keys=True) + "\n").encode())
    return {p.name: sha256_file(p) for p in (weights, config)}


def run(extracted_dir: Path, shards_dir: Path, params: ClusterParams, *, metrics_path: Path | None = None,
        quiet: bool = False) -> dict[str, Any]:
    files = finished_extraction(extracted_dir)
    import torch

    torch.set_num_threads(1)
    jobs = []
    for path in files:
        rows = pq.ParquetFile(path).metadata.num_rows
        jobs.append((path.stem, rows, (path, params)))
    sequences: list[SequenceClusters] = run_tasks(cluster_sequence, jobs, workers=params.workers,
                                                  description="cluster", unit="frame", quiet=quiet)
    splits = {s.name: split_of(s.name, s.drone, params.splits) for s in sequences}
    seqs_feats = {s.name: [track_features(t, s.features) for t in s.tracks] for s in sequences}
    train_x, train_y = [], []
    for s in sequences:
        if splits[s.name] == "train":
            for feats, label in zip(seqs_feats[s.name], s.track_labels, strict=True):
                if label >= 0:
                    train_x.append(feats)
                    train_y.append(label)
    if not train_x or len(set(train_y)) < 2:
        raise InputError("the training split has no labelled drone and non-drone tracks; check the split "
                         f"params ({params.splits}) and that the training sequences have ground truth")
    model = train_filter(train_x, np.array(train_y), params.filter)
    metrics_by_split: dict[str, Any] = {}
    keep_probs: dict[str, list[np.ndarray]] = {}
    for s in sequences:
        prob = drone_probability(model, seqs_feats[s.name])
        per_frame = [np.zeros(len(c), np.float32) for c in s.centroids]
        for t, p in zip(s.tracks, prob, strict=True):
            for f, c in zip(t.frames, t.clusters, strict=True):
                per_frame[f][c] = p
        keep_probs[s.name] = per_frame
        labelled = s.track_labels >= 0
        bucket = metrics_by_split.setdefault(splits[s.name], {"labels": [], "pred": []})
        bucket["labels"].append(s.track_labels[labelled])
        bucket["pred"].append(prob[labelled] >= params.filter.keep_threshold)
    filter_metrics = {split: classification_metrics(np.concatenate(v["labels"]), np.concatenate(v["pred"]))
                      for split, v in sorted(metrics_by_split.items())}
    shards_dir.mkdir(parents=True, exist_ok=True)
    clean_stale_temporaries(shards_dir)
    # All reading and training is done: only now does the old manifest go. It comes back
    # last, so a run killed while writing leaves shards without a manifest, which every
    # reader refuses, and a run that failed on its inputs leaves the earlier shards intact.
    remove(shards_dir / SHARD_MANIFEST)
    fingerprint = params.fingerprint()
    overflow = {"lidar": 0, "radar": 0, "clusters": 0, "radar_range_gated": 0}
    shard_entries: list[dict[str, Any]] = []
    wanted = set()
    for s in sequences:
        rows = _frame_rows(s, splits[s.name], keep_probs[s.name], params, overflow)
        entries = write_shards(rows, s.name, splits[s.name], shards_dir, params, fingerprint)
        shard_entries += entries
        wanted |= {e["path"] for e in entries}
    for stale in shards_dir.rglob("*.parquet"):  # shards of an earlier run that this one did not write
        if stale.relative_to(shards_dir).as_posix() not in wanted:
            remove(stale)
    filter_files = _save_filter(model, shards_dir / FILTER_DIR, params, filter_metrics.get("test", {}))
    manifest = {
        "format": SHARD_FORMAT, "format_version": SHARD_VERSION,
        "schema": [{"name": f.name, "type": str(f.type)} for f in shard_schema(params.lidar_pad, params.radar_pad)],
        "lidar_pad": params.lidar_pad, "radar_pad": params.radar_pad, "max_clusters": MAX_CLUSTERS,
        "params": asdict(params) | {"workers": None}, "params_hash": fingerprint,
        "inputs": {p.name: sha256_file(p) for p in files},
        "splits": {name: splits[name] for name in sorted(splits)},
        "shards": sorted(shard_entries, key=lambda e: e["path"]),
        "overflow": overflow, "filter": {"files": filter_files, "metrics": filter_metrics},
    }
    write_bytes_atomic(shards_dir / SHARD_MANIFEST, (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    summary = {"filter": filter_metrics, "overflow": overflow,
               "sequences": {s.name: {"split": splits[s.name], **s.stats} for s in sequences},
               "shards": len(shard_entries), "samples": int(sum(e["rows"] for e in shard_entries))}
    if metrics_path is not None:
        write_bytes_atomic(metrics_path, (json.dumps(summary, indent=2, sort_keys=True) + "\n").encode())
    return summary
