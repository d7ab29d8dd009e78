"""extract's decode workers: recordings -> decoded spill files, with counts of every oddity.

A sequence becomes a list of typed jobs (one per bag, or per chunk-aligned time slice of a
ROS1 bag, or one per challenge folder); each job decodes its messages with
`pipeline.recording.codec` and spills them (`stages.formats.decoded`). Parts are named in time order,
so the aligned output does not depend on how many processes decoded them. A damaged bag that
salvage mode scanned is read from its scan (`BagScan`), sliced and decoded the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.config import ExtractParams, OnBadMessage
from pipeline.errors import DecodeError, InputError
from pipeline.recording.codec import Cloud, GroundTruthPoint, decode_message
from pipeline.recording.topics import resolve_topics
from pipeline.records import DecodeCounts
from pipeline.schema import MODALITIES
from stages.discover import SequenceInput
from stages.formats import challenge
from stages.formats.bags import BagKind, BagScan, BagSource, open_bag, time_slices
from stages.formats.decoded import DecodedWriter
from stages.progress import Task, Ticker


@dataclass(frozen=True)
class BagSliceJob:
    path: Path
    topic_modality: dict[str, str]  # topic -> modality, for the topics this bag holds
    start_ns: int | None  # bag-time range [start, stop), None = open
    stop_ns: int | None
    spill_dir: Path
    part: str
    on_bad_message: OnBadMessage
    scan: BagScan | None = None  # salvage mode: the intact part of a damaged bag


@dataclass(frozen=True)
class ChallengeJob:
    sequence: Path
    spill_dir: Path
    part: str


def _keep(spill: DecodedWriter, counts: DecodeCounts, modality: str, bag_ns: int,
          frame: Cloud | GroundTruthPoint) -> None:
    """Count a decoded frame (and the rows it dropped) and spill it."""
    counts.add("messages", modality)
    if isinstance(frame, Cloud):
        counts.add("rows_total", modality, frame.rows_total)
        counts.add("rows_zero", modality, frame.rows_zero)
        counts.add("rows_nonfinite", modality, frame.rows_nonfinite)
    spill.add(modality, bag_ns, frame)


def decode_bag_slice(job: BagSliceJob, ticker: Ticker) -> DecodeCounts:
    """Decode one bag (or one time slice of it) into spill files."""
    counts = DecodeCounts()
    spill = DecodedWriter(job.spill_dir, job.part)
    with open_bag(job.path, job.scan) as source:
        types = {t: i.msgtype for t, i in source.topics.items()}
        topics = [t for t in job.topic_modality if t in source.topics]
        for topic, bag_ns, raw in source.messages(topics, job.start_ns, job.stop_ns):
            modality = job.topic_modality[topic]
            try:
                if not 0 <= bag_ns < 2**63:
                    raise DecodeError(f"bag time {bag_ns} is outside the int64 nanosecond range")
                frame = decode_message(raw, types[topic], source.serialization)
            except DecodeError as err:
                if job.on_bad_message == OnBadMessage.skip:
                    counts.add("bad_messages", modality)
                    continue
                raise InputError(f"{job.path}: topic {topic}, message at bag time {bag_ns} ns: {err}. "
                                 "Fix the recording, or set extract.on_bad_message: skip to count and "
                                 "drop such messages") from err
            if frame.stamp_ns == 0:  # driver left header.stamp unset: fall back to bag time
                frame = frame._replace(stamp_ns=bag_ns)
                counts.add("stamp_from_bag_time", modality)
            _keep(spill, counts, modality, bag_ns, frame)
            ticker.tick()
    spill.close()
    ticker.flush()
    return counts


def decode_challenge(job: ChallengeJob, ticker: Ticker) -> DecodeCounts:
    counts = DecodeCounts()
    spill = DecodedWriter(job.spill_dir, job.part)
    for modality in MODALITIES:
        for stamp_ns, frame in challenge.read_frames(job.sequence, modality):
            _keep(spill, counts, modality, stamp_ns, frame)
            ticker.tick()
    spill.close()
    ticker.flush()
    return counts


def _bag_plan(seq: SequenceInput, params: ExtractParams, scans: dict[Path, BagScan]
              ) -> tuple[dict[Path, dict[str, str]], dict[Path, BagSource]]:
    """For each bag of the sequence, which of its topics feed which modality."""
    sources: dict[Path, BagSource] = {}
    available: dict[str, str] = {}
    for path in seq.paths:
        with open_bag(path, scans.get(path)) as source:
            if not source.topics and path in scans:
                raise InputError(f"{path}: salvage found no intact message ({scans[path].report.damage}); nothing "
                                 "to recover: re-copy it")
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


def bag_tasks(seq: SequenceInput, params: ExtractParams, spill_dir: Path, scans: dict[Path, BagScan] | None = None
              ) -> list[Task[BagSliceJob]]:
    """One job per bag, or per chunk-aligned slice of a ROS1 (or salvaged) bag when several
    workers decode; `scans` holds the damaged bags salvage mode read."""
    scans = scans or {}
    plan, sources = _bag_plan(seq, params, scans)
    tasks = []
    for b, (path, topic_modality) in enumerate(plan.items()):
        source = sources[path]
        sliced = source.kind == BagKind.ros1 or source.scan is not None
        slices = time_slices(source, params.workers) if sliced else [(None, None)]
        total = sum(source.topics[t].count for t in topic_modality)
        for s, (start, stop) in enumerate(slices):
            job = BagSliceJob(path, topic_modality, start, stop, spill_dir, f"p{b:04d}-{s:04d}", params.on_bad_message,
                              scans.get(path))
            tasks.append(Task(f"{path.name}[{s}]", total // len(slices), job))
    return tasks


def challenge_tasks(seq: SequenceInput, spill_dir: Path) -> list[Task[ChallengeJob]]:
    total = sum(len(challenge.modality_files(seq.paths[0], m)) for m in MODALITIES)
    return [Task(seq.name, total, ChallengeJob(seq.paths[0], spill_dir, "p0000"))]
