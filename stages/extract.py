"""extract stage: recordings -> one aligned Parquet file per sequence.

Per sequence: decode every mapped topic into spill files (Arrow IPC, one per modality and
time slice; ROS1 slices decompress in parallel processes), order each stream by header
stamp, associate every reference frame with the nearest frame of each other modality, and
write `<sequence>.parquet` row group by row group from the memory-mapped spills. Memory
stays bounded by a row group, not by the bag.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import tempfile
from collections import Counter, OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.align import nearest, offset_percentiles_ms, order_stream
from pipeline.codec import Cloud, GroundTruthPoint, decode_message
from pipeline.errors import ConfigError, DecodeError, InputError
from pipeline.schema import (
    EXTRACT_FILE,
    EXTRACT_FORMAT,
    EXTRACT_ROW_GROUP_ROWS,
    EXTRACT_RUN_SUMMARY,
    EXTRACT_SCHEMA,
    EXTRACT_SUMMARY_FILE,
    EXTRACT_VERSION,
    SPILL_CLOUD_SCHEMA,
    SPILL_GT_SCHEMA,
    with_format_metadata,
)
from pipeline.topics import MODALITIES, resolve_topics
from stages.io import challenge
from stages.io.atomic import atomic_path, clean_stale_temporaries, write_bytes_atomic
from stages.io.bagread import BagSource, open_bag, time_slices
from stages.progress import Ticker, run_tasks

BAG_SUFFIXES = (".bag", ".mcap", ".db3")
SPILL_BATCH_FRAMES = 32


@dataclass(frozen=True)
class ExtractParams:
    topics: dict[str, str | None] = field(default_factory=dict)
    required: tuple[str, ...] = ("mid360",)
    tolerance_ms: dict[str, float] = field(default_factory=lambda: {"avia": 50.0, "radar": 70.0, "gt": 100.0})
    # Bags whose stem matches with the same `sequence` group belong to one sequence.
    group_pattern: str = r"^(?P<sequence>.+?)(?:_gt|_groundtruth|_leica|_sensors)?$"
    drone_pattern: str = r"(?i)(mavic2|mavic3|phantom4|avata|m300|m30)"
    class_ids: dict[str, int] = field(default_factory=lambda: {
        "mavic2": 0, "mavic3": 1, "phantom4": 2, "avata": 3, "m300": 4})
    on_bad_message: str = "error"  # or "skip": count and leave out undecodable messages
    workers: int = 1

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ExtractParams:
        known = set(cls.__dataclass_fields__)
        unknown = set(values) - known
        if unknown:
            raise ConfigError(f"params extract: unknown keys {sorted(unknown)}; known: {sorted(known)}")
        values = dict(values)
        if "required" in values:
            values["required"] = tuple(values["required"])
        params = cls(**values)
        if params.on_bad_message not in ("error", "skip"):
            raise ConfigError("params extract.on_bad_message must be 'error' or 'skip'")
        bad = set(params.topics) - set(MODALITIES)
        if bad:
            raise ConfigError(f"unknown modality {sorted(bad)} in topics; modalities are {', '.join(MODALITIES)}")
        return params

    def fingerprint(self) -> str:
        content = {k: v for k, v in asdict(self).items() if k != "workers"}  # workers never change output
        return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class SequenceInput:
    name: str
    kind: str  # "bags" or "challenge"
    paths: tuple[Path, ...]


# --- discovery ----------------------------------------------------------------------------


def discover(inputs: list[Path], params: ExtractParams) -> list[SequenceInput]:
    """Bag files / rosbag2 directories grouped into sequences by name, and challenge folders."""
    bags: list[Path] = []
    sequences: list[SequenceInput] = []
    for path in inputs:
        if not path.exists():
            raise InputError(f"{path}: no such file or directory")
        if path.is_dir() and not (path / "metadata.yaml").exists():
            found = challenge.find_sequences(path)
            sequences += [SequenceInput(_safe_name(challenge.sequence_name(s)), "challenge", (s,)) for s in found]
            children = sorted(p for p in path.iterdir()
                              if p.suffix.lower() in BAG_SUFFIXES or (p / "metadata.yaml").exists())
            bags += [p for p in children if not p.name.startswith(".")]
            if not found and not children:
                raise InputError(f"{path}: holds no bags (.bag, .mcap, .db3, rosbag2 directories) "
                                 "and no challenge sequences (<seq>/lidar_360/*.npy)")
        else:
            bags.append(path)
    pattern = re.compile(params.group_pattern)
    groups: dict[str, list[Path]] = {}
    for bag in bags:
        stem = bag.name[: -len(bag.suffix)] if bag.suffix.lower() in BAG_SUFFIXES else bag.name
        match = pattern.match(stem)
        key = match.group("sequence") if match else stem
        groups.setdefault(_safe_name(key), []).append(bag)
    sequences += [SequenceInput(name, "bags", tuple(sorted(paths))) for name, paths in sorted(groups.items())]
    names = Counter(s.name for s in sequences)
    if dup := [n for n, c in names.items() if c > 1]:
        raise InputError(f"two inputs map to the same sequence name {dup[0]!r}; pass them in separate runs")
    return sorted(sequences, key=lambda s: s.name)


def _safe_name(name: str) -> str:
    """Sequence names come from files: keep them inside the output directory."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]", "_", name).lstrip(".")
    if not cleaned:
        raise InputError(f"cannot make a file name of sequence {name!r}")
    return cleaned


# --- decode into spills ---------------------------------------------------------------------


class _Spill:
    """Buffered Arrow IPC writers, one per modality, for one decode job."""

    def __init__(self, directory: Path, part: str) -> None:
        self.directory, self.part = directory, part
        self.rows: dict[str, list[dict[str, Any]]] = {m: [] for m in MODALITIES}
        self.writers: dict[str, pa.ipc.RecordBatchFileWriter] = {}

    def path(self, modality: str) -> Path:
        return self.directory / f"{self.part}.{modality}.arrow"

    def add(self, modality: str, bag_ns: int, frame: Cloud | GroundTruthPoint) -> None:
        if isinstance(frame, GroundTruthPoint):
            x, y, z = frame.xyz_m
            row = {"stamp_ns": frame.stamp_ns, "bag_ns": bag_ns, "x_m": x, "y_m": y, "z_m": z}
        else:
            row = {"stamp_ns": frame.stamp_ns, "bag_ns": bag_ns, "xyz": frame.xyz.reshape(-1),
                   "intensity": frame.intensity, "doppler": frame.doppler}
        self.rows[modality].append(row)
        if len(self.rows[modality]) >= SPILL_BATCH_FRAMES:
            self._flush(modality)

    def _flush(self, modality: str) -> None:
        rows = self.rows[modality]
        if not rows:
            return
        schema = SPILL_GT_SCHEMA if modality == "gt" else SPILL_CLOUD_SCHEMA
        if modality == "gt":
            arrays = [pa.array([r[n] for r in rows], schema.field(n).type) for n in schema.names]
        else:
            arrays = [pa.array([r[n] for r in rows], pa.int64()) for n in ("stamp_ns", "bag_ns")]
            arrays += [_list_array([r[n] for r in rows]) for n in ("xyz", "intensity", "doppler")]
        if modality not in self.writers:
            self.writers[modality] = pa.ipc.new_file(str(self.path(modality)), schema)
        self.writers[modality].write_batch(pa.record_batch(arrays, schema=schema))
        rows.clear()

    def close(self) -> None:
        for modality in MODALITIES:
            self._flush(modality)
        for writer in self.writers.values():
            writer.close()


def _list_array(chunks: list[np.ndarray]) -> pa.ListArray:
    lengths = np.array([len(c) for c in chunks], np.int32)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    values = np.concatenate(chunks).astype(np.float32) if chunks else np.empty(0, np.float32)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values, pa.float32()))


def _empty_counts() -> dict[str, Any]:
    return {"messages": Counter(), "rows_total": Counter(), "rows_zero": Counter(), "rows_nonfinite": Counter(),
            "bad_messages": Counter(), "stamp_from_bag_time": Counter()}


def decode_bag_slice(path: Path, topic_modality: dict[str, str], start_ns: int | None, stop_ns: int | None,
                     spill_dir: Path, part: str, on_bad_message: str, ticker: Ticker) -> dict[str, Any]:
    """Decode one bag (or one time slice of it) into spill files; returns counts per modality."""
    counts = _empty_counts()
    spill = _Spill(spill_dir, part)
    with open_bag(path) as source:
        types = {t: i.msgtype for t, i in source.topics.items()}
        topics = [t for t in topic_modality if t in source.topics]
        for topic, bag_ns, raw in source.messages(topics, start_ns, stop_ns):
            modality = topic_modality[topic]
            try:
                if not 0 <= bag_ns < 2**63:
                    raise DecodeError(f"bag time {bag_ns} is outside the int64 nanosecond range")
                frame = decode_message(raw, types[topic], source.serialization)
            except DecodeError as err:
                if on_bad_message == "skip":
                    counts["bad_messages"][modality] += 1
                    continue
                raise InputError(f"{path}: topic {topic}, message at bag time {bag_ns} ns: {err}. "
                                 "Fix the recording, or set extract.on_bad_message: skip to count and "
                                 "drop such messages") from err
            if frame.stamp_ns == 0:  # driver left header.stamp unset: fall back to bag time
                frame = frame._replace(stamp_ns=bag_ns)
                counts["stamp_from_bag_time"][modality] += 1
            _keep(spill, counts, modality, bag_ns, frame)
            ticker.tick()
    spill.close()
    ticker.flush()
    return counts


def decode_challenge(sequence: Path, spill_dir: Path, part: str, ticker: Ticker) -> dict[str, Any]:
    counts = _empty_counts()
    spill = _Spill(spill_dir, part)
    for modality in MODALITIES:
        for stamp_ns, frame in challenge.read_frames(sequence, modality):
            _keep(spill, counts, modality, stamp_ns, frame)
            ticker.tick()
    spill.close()
    ticker.flush()
    return counts


def _keep(spill: _Spill, counts: dict[str, Any], modality: str, bag_ns: int, frame: Cloud | GroundTruthPoint) -> None:
    """Count a decoded frame (and the rows it dropped) and spill it."""
    counts["messages"][modality] += 1
    if isinstance(frame, Cloud):
        counts["rows_total"][modality] += frame.rows_total
        counts["rows_zero"][modality] += frame.rows_zero
        counts["rows_nonfinite"][modality] += frame.rows_nonfinite
    spill.add(modality, bag_ns, frame)


# --- align and write ------------------------------------------------------------------------


class SpillStream:
    """One modality's spill files, read a record batch at a time on demand.

    Stamps (and the small ground-truth columns) are read up front; point lists are fetched
    per output row group from the few batches it needs, so memory stays at a few batches
    however long the recording is.
    """

    CACHED_BATCHES = 4

    def __init__(self, paths: list[Path], schema: pa.Schema) -> None:
        self.schema = schema
        self._files = [pa.OSFile(str(p)) for p in paths]
        self._readers = [pa.ipc.open_file(f) for f in self._files]
        self._batches = [(r, b) for r, reader in enumerate(self._readers) for b in range(reader.num_record_batches)]
        scalar_names = [n for n in schema.names if not pa.types.is_list(schema.field(n).type)]
        scalars: dict[str, list[np.ndarray]] = {n: [] for n in scalar_names}
        sizes = []
        for r, b in self._batches:
            batch = self._readers[r].get_batch(b)
            sizes.append(batch.num_rows)
            for name in scalars:
                scalars[name].append(batch.column(name).to_numpy())
        self.columns = {n: (np.concatenate(v) if v else np.zeros(0, schema.field(n).type.to_pandas_dtype()))
                        for n, v in scalars.items()}
        self.starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._cache: OrderedDict[int, pa.RecordBatch] = OrderedDict()

    def __len__(self) -> int:
        return int(self.starts[-1])

    def close(self) -> None:
        for f in self._files:
            f.close()

    def _batch(self, i: int) -> pa.RecordBatch:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        r, b = self._batches[i]
        batch = self._readers[r].get_batch(b)
        self._cache[i] = batch
        if len(self._cache) > self.CACHED_BATCHES:
            self._cache.popitem(last=False)
        return batch

    def scalar(self, name: str, rows: np.ndarray) -> np.ndarray:
        column = self.columns[name]
        return column[np.maximum(rows, 0)] if len(column) else np.zeros(len(rows), column.dtype)

    def lists(self, name: str, rows: np.ndarray) -> pa.ListArray:
        """Rows of a list column; -1 gives an empty list."""
        valid = rows >= 0
        lengths = np.zeros(len(rows), np.int32)
        pieces = []
        if valid.any():
            wanted = rows[valid]
            batch_of = np.searchsorted(self.starts, wanted, side="right") - 1
            needed = np.unique(batch_of)
            arrays = [self._batch(int(i)).column(name) for i in needed]
            base = np.concatenate([[0], np.cumsum([len(a) for a in arrays])])
            local = base[np.searchsorted(needed, batch_of)] + (wanted - self.starts[batch_of])
            taken = pa.concat_arrays(arrays).take(pa.array(local))
            lengths[valid] = np.diff(np.asarray(taken.offsets))
            pieces.append(taken.flatten())
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
        values = pieces[0] if pieces else pa.array([], pa.float32())
        return pa.ListArray.from_arrays(pa.array(offsets), values)


def align_and_write(seq: SequenceInput, spill_dir: Path, parts: list[str], params: ExtractParams,
                    drone: str | None, class_id: int, out_path: Path, counts: dict[str, Any]) -> dict[str, Any]:
    streams: dict[str, SpillStream] = {}
    kept: dict[str, np.ndarray] = {}
    stream_stats: dict[str, Any] = {}
    for modality in MODALITIES:
        paths = [spill_dir / f"{part}.{modality}.arrow" for part in parts]
        schema = SPILL_GT_SCHEMA if modality == "gt" else SPILL_CLOUD_SCHEMA
        stream = streams[modality] = SpillStream([p for p in paths if p.exists()], schema)
        if len(stream) == 0:
            continue
        order = order_stream(stream.columns["stamp_ns"])
        kept[modality] = order.keep
        stream_stats[modality] = {"frames": len(stream), "out_of_order": order.out_of_order,
                                  "duplicate_stamps": order.duplicates}
    try:
        return _align_streams(seq, streams, kept, stream_stats, params, drone, class_id, out_path, counts)
    finally:
        for stream in streams.values():
            stream.close()


def _align_streams(seq: SequenceInput, streams: dict[str, SpillStream], kept: dict[str, np.ndarray],
                   stream_stats: dict[str, Any], params: ExtractParams, drone: str | None, class_id: int,
                   out_path: Path, counts: dict[str, Any]) -> dict[str, Any]:
    if "mid360" not in kept:
        raise InputError(f"sequence {seq.name}: no Mid-360 frames decoded from {', '.join(map(str, seq.paths))}")
    ref_rows = kept["mid360"]
    ref_ns = streams["mid360"].columns["stamp_ns"][ref_rows]
    matches: dict[str, tuple[np.ndarray, np.ndarray]] = {"mid360": (ref_rows, np.zeros(len(ref_rows), np.int64))}
    for modality in ("avia", "radar", "gt"):
        if modality not in kept:
            matches[modality] = (np.full(len(ref_ns), -1, np.int64), np.zeros(len(ref_ns), np.int64))
            continue
        stamps = streams[modality].columns["stamp_ns"][kept[modality]]
        tol_ns = int(params.tolerance_ms.get(modality, 50.0) * 1e6)
        match = nearest(ref_ns, stamps, tol_ns)
        rows = np.where(match.index >= 0, kept[modality][np.maximum(match.index, 0)], -1)
        matches[modality] = (rows, match.offset_ns)
    schema = with_format_metadata(EXTRACT_SCHEMA, EXTRACT_FORMAT, EXTRACT_VERSION, {
        "sequence": seq.name, "params": params.fingerprint(),
        "sources": json.dumps([p.name for p in seq.paths])})
    with atomic_path(out_path) as tmp, pq.ParquetWriter(str(tmp), schema, compression="zstd", compression_level=1,
                          use_dictionary=["sequence", "drone"], write_statistics=["stamp_ns", "frame_index"]) as writer:
        for start in range(0, len(ref_ns), EXTRACT_ROW_GROUP_ROWS):
            sl = slice(start, start + EXTRACT_ROW_GROUP_ROWS)
            writer.write_table(_row_group(seq.name, drone, class_id, start, ref_ns[sl],
                                          {m: (r[sl], o[sl]) for m, (r, o) in matches.items()}, streams, schema))
    valid = {m: matches[m][0] >= 0 for m in MODALITIES}
    return {
        "sequence": seq.name, "drone": drone, "class_id": class_id,
        "sources": [p.name for p in seq.paths],
        "rows": len(ref_ns),
        "streams": stream_stats,
        "matched_rows": {m: int(valid[m].sum()) for m in MODALITIES},
        "unmatched_rows": {m: int((~valid[m]).sum()) for m in MODALITIES},
        "offset_abs_ms": {m: offset_percentiles_ms(matches[m][1], valid[m]) for m in ("avia", "radar", "gt")},
        "messages": dict(counts["messages"]),
        "rows_total": dict(counts["rows_total"]),
        "dropped_zero_rows": dict(counts["rows_zero"]),
        "dropped_nonfinite_rows": dict(counts["rows_nonfinite"]),
        "bad_messages_skipped": dict(counts["bad_messages"]),
        "stamp_from_bag_time": dict(counts["stamp_from_bag_time"]),
    }


def _row_group(sequence: str, drone: str | None, class_id: int, first_index: int, ref_ns: np.ndarray,
               matches: dict[str, tuple[np.ndarray, np.ndarray]], streams: dict[str, SpillStream],
               schema: pa.Schema) -> pa.Table:
    n = len(ref_ns)
    cols: dict[str, pa.Array] = {
        "sequence": pa.array([sequence] * n, pa.string()),
        "frame_index": pa.array(np.arange(first_index, first_index + n, dtype=np.int32)),
        "stamp_ns": pa.array(ref_ns, pa.int64()),
        "drone": pa.array([drone] * n, pa.string()),
        "class_id": pa.array(np.full(n, class_id, np.int16)),
    }
    for modality in MODALITIES:
        rows, offset = matches[modality]
        valid = rows >= 0
        stream = streams[modality]
        cols[f"{modality}_stamp_ns"] = pa.array(stream.scalar("stamp_ns", rows), pa.int64(), mask=~valid)
        cols[f"{modality}_offset_ns"] = pa.array(offset, pa.int64())
        cols[f"{modality}_valid"] = pa.array(valid)
        if modality == "gt":
            for axis in ("x", "y", "z"):
                cols[f"gt_{axis}_m"] = pa.array(stream.scalar(f"{axis}_m", rows), pa.float64(), mask=~valid)
            continue
        xyz = stream.lists("xyz", rows)
        cols[f"{modality}_num_points"] = pa.array((np.diff(np.asarray(xyz.offsets)) // 3).astype(np.int32))
        cols[f"{modality}_xyz"] = xyz
        cols[f"{modality}_intensity"] = stream.lists("intensity", rows)
        if f"{modality}_doppler" in schema.names:
            cols[f"{modality}_doppler"] = stream.lists("doppler", rows)
    return pa.table([cols[name] for name in schema.names], schema=schema)


# --- the stage ------------------------------------------------------------------------------


def _bag_plan(seq: SequenceInput, params: ExtractParams) -> tuple[dict[Path, dict[str, str]], dict[Path, BagSource]]:
    sources: dict[Path, BagSource] = {}
    available: dict[str, str] = {}
    for path in seq.paths:
        with open_bag(path) as source:
            if not source.topics:
                raise InputError(f"{path}: the bag holds no messages; re-record or drop it from the inputs")
            sources[path] = source
            for topic, info in source.topics.items():
                available[topic] = info.msgtype
    names = ", ".join(p.name for p in seq.paths)
    where = seq.paths[0].name if len(seq.paths) == 1 else f"sequence {seq.name} ({names})"
    resolved = resolve_topics(available, params.topics, params.required, where)
    plan = {path: {t: m for m, t in resolved.items() if t in src.topics} for path, src in sources.items()}
    return plan, sources


def _sequence_drone(seq: SequenceInput, params: ExtractParams) -> tuple[str | None, int]:
    if seq.kind == "challenge":
        cid = challenge.class_id(seq.paths[0])
        names = {v: k for k, v in params.class_ids.items()}
        return (names.get(cid) if cid is not None else None), (-1 if cid is None else cid)
    match = re.search(params.drone_pattern, seq.name)
    drone = match.group(1).lower() if match else None
    return drone, params.class_ids.get(drone, -1) if drone else -1


def _input_fingerprint(seq: SequenceInput) -> list[dict[str, Any]]:
    files = []
    for path in seq.paths:
        for f in sorted([path] if path.is_file() else (p for p in path.rglob("*") if p.is_file())):
            files.append({"name": f.relative_to(path.parent).as_posix(), "size_bytes": f.stat().st_size})
    return files


def extract_sequence(seq: SequenceInput, out_dir: Path, params: ExtractParams, quiet: bool) -> dict[str, Any]:
    drone, class_id = _sequence_drone(seq, params)
    with tempfile.TemporaryDirectory(prefix=".spill-", dir=out_dir) as spill_name:
        spill_dir = Path(spill_name)
        jobs: list[tuple[str, int, tuple[Any, ...]]] = []
        parts: list[str] = []  # spill-file prefixes, in time order (bag by bag, slice by slice)
        if seq.kind == "challenge":
            total = sum(len(challenge.modality_files(seq.paths[0], m)) for m in MODALITIES)
            parts.append("p0000")
            jobs.append((seq.name, total, (seq.paths[0], spill_dir, parts[-1])))
            fn: Any = decode_challenge
        else:
            plan, sources = _bag_plan(seq, params)
            fn = decode_bag_slice
            for b, (path, topic_modality) in enumerate(plan.items()):
                source = sources[path]
                slices = time_slices(source, params.workers) if source.kind == "ros1" else [(None, None)]
                total = sum(source.topics[t].count for t in topic_modality)
                for s, (start, stop) in enumerate(slices):
                    parts.append(f"p{b:04d}-{s:04d}")
                    jobs.append((f"{path.name}[{s}]", total // len(slices),
                                 (path, topic_modality, start, stop, spill_dir, parts[-1], params.on_bad_message)))
        results = run_tasks(fn, jobs, workers=params.workers, description=f"extract {seq.name}",
                            unit="msg", quiet=quiet, start_method="fork")
        counts = _empty_counts()
        for r in results:
            for key in counts:
                counts[key].update(r[key])
        return align_and_write(seq, spill_dir, parts, params, drone, class_id,
                               out_dir / EXTRACT_FILE.format(sequence=seq.name), counts)


def run(inputs: list[Path], out_dir: Path, params: ExtractParams, *, quiet: bool = False,
        force: bool = False) -> dict[str, Any]:
    """Extract every sequence in `inputs` into `out_dir`; skips sequences already done."""
    sequences = discover(inputs, params)
    if not sequences:
        raise InputError(f"no bags or challenge sequences in {', '.join(map(str, inputs))}")
    out_dir.mkdir(parents=True, exist_ok=True)
    clean_stale_temporaries(out_dir)
    for stale in out_dir.glob(".spill-*"):
        shutil.rmtree(stale, ignore_errors=True)
    summaries, skipped = [], []
    for seq in sequences:
        out_path = out_dir / EXTRACT_FILE.format(sequence=seq.name)
        summary_path = out_dir / EXTRACT_SUMMARY_FILE.format(sequence=seq.name)
        inputs_fp = _input_fingerprint(seq)
        if not force and out_path.exists() and summary_path.exists():
            previous = json.loads(summary_path.read_text())
            if previous.get("inputs") == inputs_fp and previous.get("params") == params.fingerprint():
                summaries.append(previous)
                skipped.append(seq.name)
                continue
        summary = extract_sequence(seq, out_dir, params, quiet)
        summary["inputs"] = inputs_fp
        summary["params"] = params.fingerprint()
        write_bytes_atomic(summary_path, (json.dumps(summary, indent=2, sort_keys=True) + "\n").encode())
        summaries.append(summary)
    run_summary = {"sequences": [s["sequence"] for s in summaries],
                   "rows": sum(s["rows"] for s in summaries),
                   "per_sequence": {s["sequence"]: {k: s[k] for k in ("rows", "matched_rows", "offset_abs_ms",
                                                                       "streams", "bad_messages_skipped")}
                                    for s in summaries}}
    # The run summary is written last and lists the sequences of the last finished run:
    # `cluster` reads only those, so a killed run never looks complete to it.
    write_bytes_atomic(out_dir / EXTRACT_RUN_SUMMARY,
                       (json.dumps(run_summary, indent=2, sort_keys=True) + "\n").encode())
    run_summary["skipped_already_done"] = skipped
    return run_summary

