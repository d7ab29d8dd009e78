"""extract stage: recordings -> one aligned Parquet file per sequence.

Per sequence: decode every mapped topic into spill files (ROS1 slices in parallel tasks),
then one task aligns every reference frame with the nearest frame of each other modality
(`pipeline.recording.align`) and writes `<sequence>.parquet` row group by row group from the
memory-mapped spills: memory stays bounded by a row group, not by the bag. Sequences overlap
(`extract.sequences_in_flight` of them at once: the next one decodes while the last one
aligns and writes); the driver only plans, schedules and gathers the summaries.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import TaskID

from pipeline.config import ExtractParams, OnDamagedBag, fingerprint
from pipeline.errors import DamagedError, InputError
from pipeline.recording.align import align_sequence, alignment_stats, truth_of_stream
from pipeline.recording.radar import stream_repeat_ages_ns
from pipeline.records import (
    DecodeCounts,
    ExtractRunSummary,
    ExtractSummary,
    SalvageReport,
    SequenceBrief,
    SequenceSummary,
    TruthStats,
)
from pipeline.schema import MODALITIES, SPILL_DIR_PREFIX, position_columns
from stages.decode import bag_tasks, challenge_tasks, decode_bag_slice, decode_challenge
from stages.discover import InputKind, SequenceInput, discover, input_fingerprint, sequence_drone
from stages.executors import Done, TaskPool
from stages.formats.atomic import clean_stale_temporaries, disk_full_as_error, output_lock
from stages.formats.bags import BagScan, scan_bag
from stages.formats.decoded import DecodedStream
from stages.formats.extracted import (
    drop_run_summary,
    extracted_file,
    read_sequence_summary,
    write_extracted,
    write_run_summary,
    write_sequence_summary,
)
from stages.progress import Task, Ticker, make_progress


@dataclass(frozen=True)
class FinishJob:
    """A decoded sequence to align and write (one task, on any worker or node)."""

    seq: SequenceInput
    out_dir: Path
    spill_dir: Path
    parts: tuple[str, ...]
    params: ExtractParams
    drone: str | None
    class_id: int
    decoded: DecodeCounts
    salvaged: tuple[SalvageReport, ...]


def finish_sequence(job: FinishJob, ticker: Ticker) -> SequenceSummary:
    """Align the decoded streams, write `<sequence>.parquet`, then its summary."""
    seq, params = job.seq, job.params
    streams = {m: DecodedStream(job.spill_dir, list(job.parts), m) for m in MODALITIES}
    try:
        where = f"sequence {seq.name} ({', '.join(map(str, seq.paths))})"
        alignment = align_sequence({m: s.columns["stamp_ns"] for m, s in streams.items()}, params.tolerance_ms,
                                   where)
        gt = streams["gt"]
        truth = truth_of_stream(alignment.reference_ns, gt.columns["stamp_ns"],
                                np.stack([gt.columns[name] for name in position_columns("")], axis=1), params)
        ages = _radar_ages(streams["radar"], params)
        sources = [p.name for p in seq.paths]
        write_extracted(extracted_file(job.out_dir, seq.name), seq.name, job.drone, job.class_id, alignment, truth,
                        ages, streams, fingerprint(params), sources,
                        before_replace=lambda: drop_run_summary(job.out_dir))
    finally:
        for stream in streams.values():
            stream.close()
    summary = SequenceSummary(
        sequence=seq.name, drone=job.drone, class_id=job.class_id, sources=sources,
        alignment=alignment_stats(alignment), decoded=job.decoded,
        truth=TruthStats(mode=params.gt_mode.value, rows=int(truth.valid.sum()),
                         interpolated_rows=truth.interpolated_rows,
                         velocity_rows=int(np.isfinite(truth.velocity_mps).all(axis=1).sum())),
        inputs=input_fingerprint(seq), params=fingerprint(params), salvaged=list(job.salvaged))
    write_sequence_summary(job.out_dir, summary)
    ticker.tick()
    return summary


def _radar_ages(radar: DecodedStream, params: ExtractParams) -> list[np.ndarray]:
    """Age of every radar point (by stream row), from repeats in stamp order."""
    rows = np.arange(len(radar))
    xyz = radar.lists("xyz", rows)
    offsets, values = np.asarray(xyz.offsets), xyz.values.to_numpy()
    frames = [values[offsets[r]:offsets[r + 1]].reshape(-1, 3) for r in rows]
    return stream_repeat_ages_ns(radar.columns["stamp_ns"], frames, int(params.radar_repeat_window_ms * 1e6),
                                 params.radar_repeat_match_m)


def _salvage_applies(params: ExtractParams, seq: SequenceInput) -> bool:
    return params.on_damaged_bag == OnDamagedBag.salvage and seq.kind == InputKind.bags


def salvage_scans(err: InputError, seq: SequenceInput, params: ExtractParams, scans: dict[Path, BagScan]) -> bool:
    """With `on_damaged_bag: salvage`, scan what `err` says is damaged, so that the sequence can
    be decoded again from the intact parts; False when there is nothing left to scan (the
    caller raises `err`). Strict reading trusts a bag's index or summary, and damage there can
    surface as a message that does not decode or a topic that is not there instead: after any
    other input error, every bag of the sequence is read once more from its records."""
    if not _salvage_applies(params, seq):
        return False
    bag = err.path if isinstance(err, DamagedError) and isinstance(err.path, Path) else None
    if bag is not None and bag in seq.paths and bag not in scans:
        scans[bag] = scan_bag(bag)
        return True
    rest = [p for p in seq.paths if p not in scans]
    scans.update({p: scan_bag(p) for p in rest})
    return bool(rest)


@dataclass
class _Sequence:
    """One sequence in flight: its spill, the decode tasks still out, what they counted."""

    seq: SequenceInput
    spill_dir: Path
    bar: TaskID
    scans: dict[Path, BagScan] = field(default_factory=dict)
    parts: tuple[str, ...] = ()
    drone: str | None = None
    class_id: int = 0
    decoding: set[int] = field(default_factory=set)
    counts: DecodeCounts = field(default_factory=DecodeCounts)
    failed: InputError | None = None


class _Scheduler:
    """Decode tasks of up to `sequences_in_flight` sequences, each sequence's finish task as
    soon as its last slice is decoded, a damaged sequence redone from its intact parts."""

    def __init__(self, pool: TaskPool, params: ExtractParams, out_dir: Path, written_bar: TaskID) -> None:
        self.pool, self.params, self.out_dir, self.written_bar = pool, params, out_dir, written_bar
        self.owner: dict[int, _Sequence] = {}
        self.spills: list[Path] = []
        self.summaries: dict[str, SequenceSummary] = {}
        self.in_flight = 0  # sequences admitted and not yet written

    def run(self, sequences: list[SequenceInput]) -> dict[str, SequenceSummary]:
        waiting = deque(sequences)
        while waiting or self.pool.pending:
            while waiting and self.in_flight < self.params.sequences_in_flight:
                self._admit(waiting.popleft())
            if self.pool.pending:
                self._take(self.pool.next_done())
        return self.summaries

    def _admit(self, seq: SequenceInput) -> None:
        spill_dir = Path(tempfile.mkdtemp(prefix=SPILL_DIR_PREFIX, dir=self.out_dir))
        self.spills.append(spill_dir)
        self.in_flight += 1
        state = _Sequence(seq, spill_dir, self.pool.progress.add_task(f"extract {seq.name}", total=0, unit="msg"))
        state.drone, state.class_id = sequence_drone(seq, self.params)
        self._submit_decodes(state)

    def _submit_decodes(self, state: _Sequence) -> None:
        seq, params = state.seq, self.params
        while True:
            try:
                fn: Callable[[Any, Ticker], DecodeCounts]
                if seq.kind == InputKind.challenge:
                    tasks: list[Task[Any]] = list(challenge_tasks(seq, state.spill_dir))
                    fn = decode_challenge
                else:
                    tasks, fn = list(bag_tasks(seq, params, state.spill_dir, state.scans)), decode_bag_slice
                break
            except InputError as err:
                if not salvage_scans(err, seq, params, state.scans):
                    raise
        state.parts = tuple(t.job.part for t in tasks)
        state.counts, state.failed = DecodeCounts(), None
        self.pool.progress.reset(state.bar, total=sum(t.units for t in tasks))
        for task in tasks:
            keyed = Task(f"{seq.name}/{task.key}", task.units, task.job)
            handle = self.pool.submit(fn, keyed, state.bar)
            state.decoding.add(handle)
            self.owner[handle] = state

    def _take(self, done: Done) -> None:
        state = self.owner.pop(done.handle)
        if done.error is not None and not (isinstance(done.error, InputError)
                                           and _salvage_applies(self.params, state.seq)):
            raise done.error
        if done.handle not in state.decoding:  # the finish task
            if done.error is not None:
                self._redo(state, done.error)
                return
            self.summaries[state.seq.name] = done.value
            shutil.rmtree(state.spill_dir, ignore_errors=True)
            self.in_flight -= 1
            return
        state.decoding.discard(done.handle)
        if done.error is not None:
            state.failed = state.failed or done.error
        else:
            state.counts.merge(done.value)
        if state.decoding:
            return
        if state.failed is not None:
            self._redo(state, state.failed)
            return
        job = FinishJob(state.seq, self.out_dir, state.spill_dir, state.parts, self.params, state.drone,
                        state.class_id, state.counts, tuple(s.report for s in state.scans.values()))
        handle = self.pool.submit(finish_sequence, Task(f"{state.seq.name}/write", 1, job), self.written_bar)
        self.owner[handle] = state

    def _redo(self, state: _Sequence, err: InputError) -> None:
        """Decode the sequence again from the intact parts of its damaged bags, or raise."""
        if not salvage_scans(err, state.seq, self.params, state.scans):
            raise err
        for spilled in state.spill_dir.iterdir():
            spilled.unlink()
        self._submit_decodes(state)


def run(params: ExtractParams, inputs: list[Path], out_dir: Path, *, quiet: bool = False,
        force: bool = False) -> ExtractSummary:
    """Extract every sequence in `inputs` into `out_dir`; skips sequences already done. Holds
    `out_dir` for the whole run: a second run into it is a BusyError."""
    with output_lock(out_dir, "extract"), disk_full_as_error(out_dir):
        return _run(params, inputs, out_dir, quiet=quiet, force=force)


def _already_done(seq: SequenceInput, out_dir: Path, params: ExtractParams) -> SequenceSummary | None:
    previous = read_sequence_summary(out_dir, seq.name)
    if (previous is not None and extracted_file(out_dir, seq.name).exists()
            and previous.inputs == input_fingerprint(seq) and previous.params == fingerprint(params)
            and (not previous.salvaged or params.on_damaged_bag == OnDamagedBag.salvage)):
        return previous
    return None


def _run(params: ExtractParams, inputs: list[Path], out_dir: Path, *, quiet: bool, force: bool) -> ExtractSummary:
    driver_cpu0 = time.process_time()
    sequences = discover(inputs, params)
    if not sequences:
        raise InputError(f"no bags or challenge sequences in {', '.join(map(str, inputs))}")
    out_dir.mkdir(parents=True, exist_ok=True)
    clean_stale_temporaries(out_dir)
    for stale in out_dir.glob(f"{SPILL_DIR_PREFIX}*"):
        shutil.rmtree(stale, ignore_errors=True)
    done = {} if force else {s.name: p for s in sequences if (p := _already_done(s, out_dir, params)) is not None}
    todo = [s for s in sequences if s.name not in done]
    scheduler = None
    try:
        with make_progress(disable=quiet) as progress, TaskPool(
                progress, workers=params.workers, start_method="fork", executor=params.executor,
                ray_address=params.ray_address) as pool:
            written_bar = progress.add_task("aligned and written", total=len(todo), unit="seq")
            scheduler = _Scheduler(pool, params, out_dir, written_bar)
            finished = scheduler.run(todo)
    finally:  # after the pool: no task still writes there
        for spill_dir in scheduler.spills if scheduler else []:
            shutil.rmtree(spill_dir, ignore_errors=True)
    summaries = [done.get(s.name) or finished[s.name] for s in sequences]
    run_summary = ExtractRunSummary(
        sequences=[s.sequence for s in summaries], rows=sum(s.alignment.rows for s in summaries),
        per_sequence={s.sequence: SequenceBrief(rows=s.alignment.rows, matched_rows=s.alignment.matched_rows,
                                                offset_abs_ms=s.alignment.offset_abs_ms, streams=s.alignment.streams,
                                                bad_messages_skipped=s.decoded.bad_messages) for s in summaries})
    # Written last: `cluster` reads only the sequences it lists, so a killed run never looks complete.
    write_run_summary(out_dir, run_summary)
    driver_cpu_s = time.process_time() - driver_cpu0 - pool.inline_cpu_s
    skipped = [s.name for s in sequences if s.name in done]
    return ExtractSummary(run_summary, skipped, {s.sequence: s.salvaged for s in summaries if s.salvaged},
                          driver_cpu_s=driver_cpu_s, task_cpu_s=pool.task_cpu_s)
