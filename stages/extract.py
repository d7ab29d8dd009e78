"""extract stage: recordings -> one aligned Parquet file per sequence.

Per sequence: decode every mapped topic into spill files (ROS1 slices decompress in
parallel processes), align every reference frame with the nearest frame of each other
modality (`pipeline.recording.align`), and write `<sequence>.parquet` row group by row group from the
memory-mapped spills: memory stays bounded by a row group, not by the bag.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from pipeline.config import ExtractParams, OnDamagedBag, fingerprint
from pipeline.errors import DamagedError, InputError
from pipeline.recording.align import align_sequence, alignment_stats, truth_of_stream
from pipeline.recording.radar import stream_repeat_ages_ns
from pipeline.records import (
    DecodeCounts,
    ExtractRunSummary,
    ExtractSummary,
    SequenceBrief,
    SequenceSummary,
    TruthStats,
)
from pipeline.schema import MODALITIES, SPILL_DIR_PREFIX
from stages.decode import bag_tasks, challenge_tasks, decode_bag_slice, decode_challenge
from stages.discover import InputKind, SequenceInput, discover, input_fingerprint, sequence_drone
from stages.executors import run_tasks
from stages.formats.atomic import clean_stale_temporaries, disk_full_as_error, output_lock
from stages.formats.bags import detect_kind
from stages.formats.decoded import DecodedStream
from stages.formats.extracted import (
    drop_run_summary,
    extracted_file,
    read_sequence_summary,
    write_extracted,
    write_run_summary,
    write_sequence_summary,
)
from stages.formats.salvage import SALVAGE_KINDS, BagScan, scan_bag


def extract_salvaging(seq: SequenceInput, out_dir: Path, params: ExtractParams, quiet: bool) -> SequenceSummary:
    """`extract_sequence`; with `on_damaged_bag: salvage`, a bag that turns out damaged (when
    opened or halfway through) is scanned and the sequence decoded again from its intact part.
    Strict reading trusts a bag's index or summary, and damage there can surface as a message
    that does not decode or a topic that is not there instead: after any other input error,
    every bag of the sequence is read once more from its records, ignoring both."""
    scans: dict[Path, BagScan] = {}
    while True:
        try:
            return extract_sequence(seq, out_dir, params, quiet, scans)
        except InputError as err:
            if params.on_damaged_bag != OnDamagedBag.salvage or seq.kind != InputKind.bags:
                raise
            bag = err.path if isinstance(err, DamagedError) and isinstance(err.path, Path) else None
            if bag is not None and bag in seq.paths and bag not in scans:
                scans[bag] = scan_bag(bag)
                continue
            rest = [p for p in seq.paths if p not in scans and detect_kind(p) in SALVAGE_KINDS]
            if not rest:
                raise
            scans.update({p: scan_bag(p) for p in rest})


def extract_sequence(seq: SequenceInput, out_dir: Path, params: ExtractParams, quiet: bool,
                     scans: dict[Path, BagScan] | None = None) -> SequenceSummary:
    """One sequence into `<sequence>.parquet`; `scans` are damaged bags read in salvage mode."""
    scans = scans or {}
    drone, class_id = sequence_drone(seq, params)
    with tempfile.TemporaryDirectory(prefix=SPILL_DIR_PREFIX, dir=out_dir) as spill_name:
        spill_dir = Path(spill_name)
        description = f"extract {seq.name}"
        counts = DecodeCounts()
        if seq.kind == InputKind.challenge:
            challenge = challenge_tasks(seq, spill_dir)
            parts = [t.job.part for t in challenge]
            results = run_tasks(decode_challenge, challenge, workers=1, description=description, unit="msg",
                                quiet=quiet)
        else:
            bags = bag_tasks(seq, params, spill_dir, scans)
            parts = [t.job.part for t in bags]
            results = run_tasks(decode_bag_slice, bags, workers=params.workers, description=description, unit="msg",
                                quiet=quiet, start_method="fork", executor=params.executor,
                                ray_address=params.ray_address)
        for r in results:
            counts.merge(r)
        streams = {m: DecodedStream(spill_dir, parts, m) for m in MODALITIES}
        try:
            where = f"sequence {seq.name} ({', '.join(map(str, seq.paths))})"
            alignment = align_sequence({m: s.columns["stamp_ns"] for m, s in streams.items()}, params.tolerance_ms,
                                       where)
            gt = streams["gt"]
            truth = truth_of_stream(alignment.reference_ns, gt.columns["stamp_ns"],
                                    np.stack([gt.columns[f"{a}_m"] for a in "xyz"], axis=1), params)
            ages = _radar_ages(streams["radar"], params)
            sources = [p.name for p in seq.paths]
            write_extracted(extracted_file(out_dir, seq.name), seq.name, drone, class_id, alignment, truth, ages,
                            streams, fingerprint(params), sources, before_replace=lambda: drop_run_summary(out_dir))
        finally:
            for stream in streams.values():
                stream.close()
    return SequenceSummary(
        sequence=seq.name, drone=drone, class_id=class_id, sources=sources, alignment=alignment_stats(alignment),
        decoded=counts,
        truth=TruthStats(mode=params.gt_mode.value, rows=int(truth.valid.sum()),
                         interpolated_rows=truth.interpolated_rows,
                         velocity_rows=int(np.isfinite(truth.velocity_mps).all(axis=1).sum())),
        inputs=input_fingerprint(seq), params=fingerprint(params), salvaged=[s.report for s in scans.values()])


def _radar_ages(radar: DecodedStream, params: ExtractParams) -> list[np.ndarray]:
    """Age of every radar point (by stream row), from repeats in stamp order."""
    rows = np.arange(len(radar))
    xyz = radar.lists("xyz", rows)
    offsets, values = np.asarray(xyz.offsets), xyz.values.to_numpy()
    frames = [values[offsets[r]:offsets[r + 1]].reshape(-1, 3) for r in rows]
    return stream_repeat_ages_ns(radar.columns["stamp_ns"], frames, int(params.radar_repeat_window_ms * 1e6),
                                 params.radar_repeat_match_m)


def run(params: ExtractParams, inputs: list[Path], out_dir: Path, *, quiet: bool = False,
        force: bool = False) -> ExtractSummary:
    """Extract every sequence in `inputs` into `out_dir`; skips sequences already done. Holds
    `out_dir` for the whole run: a second run into it is a BusyError."""
    with output_lock(out_dir, "extract"), disk_full_as_error(out_dir):
        return _run(params, inputs, out_dir, quiet=quiet, force=force)


def _run(params: ExtractParams, inputs: list[Path], out_dir: Path, *, quiet: bool, force: bool) -> ExtractSummary:
    sequences = discover(inputs, params)
    if not sequences:
        raise InputError(f"no bags or challenge sequences in {', '.join(map(str, inputs))}")
    out_dir.mkdir(parents=True, exist_ok=True)
    clean_stale_temporaries(out_dir)
    for stale in out_dir.glob(f"{SPILL_DIR_PREFIX}*"):
        shutil.rmtree(stale, ignore_errors=True)
    summaries, skipped = [], []
    for seq in sequences:
        previous = None if force else read_sequence_summary(out_dir, seq.name)
        if (previous is not None and extracted_file(out_dir, seq.name).exists()
                and previous.inputs == input_fingerprint(seq) and previous.params == fingerprint(params)
                and (not previous.salvaged or params.on_damaged_bag == OnDamagedBag.salvage)):
            summaries.append(previous)
            skipped.append(seq.name)
            continue
        summary = extract_salvaging(seq, out_dir, params, quiet)
        write_sequence_summary(out_dir, summary)
        summaries.append(summary)
    run_summary = ExtractRunSummary(
        sequences=[s.sequence for s in summaries], rows=sum(s.alignment.rows for s in summaries),
        per_sequence={s.sequence: SequenceBrief(rows=s.alignment.rows, matched_rows=s.alignment.matched_rows,
                                                offset_abs_ms=s.alignment.offset_abs_ms, streams=s.alignment.streams,
                                                bad_messages_skipped=s.decoded.bad_messages) for s in summaries})
    # Written last: `cluster` reads only the sequences it lists, so a killed run never looks complete.
    write_run_summary(out_dir, run_summary)
    return ExtractSummary(run_summary, skipped, {s.sequence: s.salvaged for s in summaries if s.salvaged})
