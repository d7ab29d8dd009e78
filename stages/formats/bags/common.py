"""What every bag container shares: the kinds of bag, the topic table and the contents a
strict reader finds, and salvage mode's records (the blocks a scan keeps, the state of one
scan, the resynchronising search, a rosbag2 directory's storage files in order)."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import NamedTuple

import numpy as np
import yaml

from pipeline.recording.rosmsg import Serialization
from stages.formats.bags.chunks import FileWindow

SALVAGE_HINT = ("re-copy it, or rerun with --salvage to keep its intact chunks or rows (for extract also "
                "params extract.on_damaged_bag: salvage)")
_RESYNC_WINDOW = 1 << 20  # bytes searched per read while resynchronising


class BagKind(StrEnum):
    """What a recording is, as read (a rosbag2 directory by its storage files)."""

    ros1 = "ros1"
    rosbag2_sqlite3 = "rosbag2-sqlite3"
    rosbag2_mcap = "rosbag2-mcap"
    mcap_ros1 = "mcap-ros1"  # ROS1-profile MCAP (`mcap convert x.bag`): rosbags refuses it, `mcap` reads it


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str
    count: int


class Contents(NamedTuple):
    """What a bag's index or summary says it holds (a `BagSource` without its path and kind)."""

    serialization: Serialization
    compression: str
    start_ns: int
    end_ns: int
    topics: dict[str, TopicInfo]
    chunk_starts_ns: list[int]


@dataclass(frozen=True)
class Block:
    """A run of bytes holding messages: a chunk (compressed or not) or one bare MCAP message."""

    file: int  # index into BagScan.files
    data_pos: int
    data_size: int
    compression: str  # ROS1: none/bz2/lz4; MCAP: ""/zstd/lz4
    size: int  # uncompressed
    crc: int = 0  # MCAP chunks: crc32 of the uncompressed bytes (0: none recorded)


@dataclass
class ScanState:
    """Accumulates one scan: connections/channels, blocks, messages, bytes and chunks read."""

    topics: list[str] = field(default_factory=list)
    types: list[str] = field(default_factory=list)
    blocks: list[Block] = field(default_factory=list)
    rows: list[np.ndarray] = field(default_factory=list)  # per block: (time, conn, offset, length) int64
    pending_conns: list[list[int]] = field(default_factory=list)  # per block: connection ids, resolved at the end
    conn_topic: dict[int, tuple[str, str]] = field(default_factory=dict)  # conn/channel id -> (topic, type)
    bytes_total: int = 0
    bytes_read: int = 0
    chunks_read: int = 0
    chunks_declared: int = 0
    complete: bool = False
    damage: list[str] = field(default_factory=list)
    lost: list[tuple[int, int, int, str]] = field(default_factory=list)  # (file, byte start, byte end, why)
    indexed_chunks: dict[int, list[int]] = field(default_factory=dict)  # file -> chunk offsets its index lists

    def topic_index(self, topic: str, msgtype: str) -> int:
        if topic not in self.topics:
            self.topics.append(topic)
            self.types.append(msgtype)
        return self.topics.index(topic)


def next_intact(window: FileWindow, start: int, size: int, marker: bytes,
                record_at: Callable[[int], int | None]) -> int | None:
    """Resynchronise: search forward from `start` for `marker` (1 MB windows, overlapping by the
    marker's length); `record_at(hit)` is the intact record the hit belongs to, or None."""
    at = start
    while at < size:
        buf = window.read(at, min(_RESYNC_WINDOW + len(marker), size - at))
        hit = buf.find(marker)
        while hit >= 0:
            record = record_at(at + hit)
            if record is not None:
                return record
            hit = buf.find(marker, hit + 1)
        at += _RESYNC_WINDOW
    return None


def rosbag2_files(directory: Path, suffix: str) -> tuple[Path, ...]:
    """A rosbag2 directory's storage files in recording order: as metadata.yaml lists them,
    else by the split number in their names."""
    try:
        info = yaml.safe_load((directory / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        listed = [directory / name for name in info["relative_file_paths"]]
        if listed and all(f.suffix == suffix and f.is_file() for f in listed):
            return tuple(listed)
    except Exception:  # a damaged metadata.yaml: fall back to the names
        pass
    return tuple(sorted(directory.glob(f"*{suffix}"), key=lambda f: [int(t) if t.isdigit() else t
                                                                 for t in re.split(r"(\d+)", f.name)]))
