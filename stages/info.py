"""info: what `rosbag info` shows, plus the modality each topic would map to; with
`--salvage`, what a damaged bag still holds."""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import TopicError
from pipeline.recording.topics import resolve_topics
from pipeline.records import BagReport, TopicReport
from stages.formats.bags import open_bag, scan_bag


def run(paths: list[Path], named_topics: dict[str, str | None], salvage: bool = False) -> list[BagReport]:
    """One report per bag. With `salvage`, every bag is scanned record by record (every chunk
    decompressed and checked) and the report shows only what is intact, and what was lost."""
    reports = []
    for path in paths:
        scan = scan_bag(path) if salvage else None
        with open_bag(path, scan) as source:
            available = {t: i.msgtype for t, i in source.topics.items()}
            try:
                mapping = resolve_topics(available, named_topics, (), path.name)
            except TopicError:
                mapping = {}
            modality_of = {t: m for m, t in mapping.items()}
            duration = source.duration_s
            reports.append(BagReport(
                path=str(path), format=source.kind, compression=source.compression, start_ns=source.start_ns,
                end_ns=source.end_ns, duration_s=round(duration, 3),
                messages=sum(i.count for i in source.topics.values()),
                topics=[TopicReport(topic=t, type=i.msgtype, count=i.count,
                                    rate_hz=round(i.count / duration, 2) if duration > 0 else 0.0,
                                    modality=modality_of.get(t, "-")) for t, i in sorted(source.topics.items())],
                salvage=scan.report if scan else None))
    return reports
