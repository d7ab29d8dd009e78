"""Bags in and out. Readers behind one interface: ROS1 .bag (none/lz4/bz2), rosbag2
(directory, bare .db3 / .mcap) through rosbags, and ROS1-profile MCAP (which rosbags
refuses) through `mcap`; writers through rosbags.

A `BagSource` lists topics and yields `(topic, bag_time_ns, raw_bytes)`; decoding is
`pipeline.recording.codec`'s job. ROS1 bags can also be read in time slices aligned to chunk starts, so
several processes decompress disjoint chunks in parallel.

A truncated or damaged bag is a `DamagedError` naming `--salvage`; salvage mode's scan of the
intact part lives in `stages.formats.salvage` (which builds on this module, never the other way)
and is read through `open_bag(path, scan)` as an `IntactPart`.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Protocol

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag1.reader import Header, IndexData, RecordType
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from pipeline.config import BagFormat, Compression
from pipeline.errors import ConfigError, DamagedError, InputError
from pipeline.recording.rosmsg import Serialization, normalize_msgtype, typestore
from stages.formats.chunks import ChunkDamage, FileWindow, decompress_chunk, load_once, ros1_record

SALVAGE_HINT = ("re-copy it, or rerun with --salvage to keep its intact chunks or rows (for extract also "
                "params extract.on_damaged_bag: salvage)")


class BagKind(StrEnum):
    """What a recording is, as read (a rosbag2 directory by its storage files)."""

    ros1 = "ros1"
    rosbag2_sqlite3 = "rosbag2-sqlite3"
    rosbag2_mcap = "rosbag2-mcap"
    mcap_ros1 = "mcap-ros1"  # ROS1-profile MCAP (`mcap convert x.bag`): rosbags refuses it, `mcap` reads it


class IntactPart(Protocol):
    """The intact part of a damaged bag, as salvage mode's scan found it (`salvage.BagScan`)."""

    def messages(self, topics: list[str], start_ns: int | None = None, stop_ns: int | None = None
                 ) -> Iterator[tuple[str, int, bytes]]: ...

    def source(self) -> BagSource: ...


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str
    count: int


@dataclass
class BagSource:
    path: Path
    kind: BagKind
    serialization: Serialization
    compression: str
    start_ns: int
    end_ns: int
    topics: dict[str, TopicInfo]
    chunk_starts_ns: list[int]  # ROS1 (and salvaged bags): start time of every chunk, ascending
    scan: IntactPart | None = None  # salvage mode: the intact part, read from its index

    @property
    def duration_s(self) -> float:
        return max(self.end_ns - self.start_ns, 0) / 1e9

    def messages(self, topics: list[str], start_ns: int | None = None, stop_ns: int | None = None
                 ) -> Iterator[tuple[str, int, bytes]]:
        """Raw messages of `topics` in bag-time order, optionally within [start, stop)."""
        try:
            if self.scan is not None:
                yield from self.scan.messages(topics, start_ns, stop_ns)
            else:
                yield from _iter_messages(self, topics, start_ns, stop_ns)
        except InputError:
            raise
        except Exception as err:  # rosbags, bz2, lz4, sqlite and mcap raise their own types on corrupt data
            hint = SALVAGE_HINT if self.scan is None else "re-copy it"
            raise DamagedError(f"{self.path}: damaged bag while reading messages ({type(err).__name__}: {err}); "
                               f"{hint}", self.path) from err


def detect_kind(path: Path) -> BagKind:
    if path.is_dir():
        if not (path / "metadata.yaml").exists():
            raise InputError(f"{path}: a directory without metadata.yaml is not a rosbag2 bag")
        storage = {p.suffix for p in path.iterdir()}
        return BagKind.rosbag2_mcap if ".mcap" in storage else BagKind.rosbag2_sqlite3
    if not path.exists():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".bag":
        return BagKind.ros1
    if suffix == ".db3":
        return BagKind.rosbag2_sqlite3
    if suffix == ".mcap":
        return BagKind.mcap_ros1 if _mcap_profile(path) == "ros1" else BagKind.rosbag2_mcap
    raise InputError(f"{path}: unknown bag type (expected .bag, .db3, .mcap or a rosbag2 directory)")


def _mcap_profile(path: Path) -> str:
    from mcap.reader import make_reader

    try:
        with path.open("rb") as fh:
            return make_reader(fh).get_header().profile
    except Exception as err:
        raise DamagedError(f"{path}: not a readable MCAP file ({type(err).__name__}: {err}); re-copy it",
                           path) from err


@contextmanager
def open_bag(path: Path, scan: IntactPart | None = None) -> Iterator[BagSource]:
    """Open any supported bag (or the intact part `scan` found of a damaged one); InputError
    with the file name on anything unreadable, DamagedError where salvage mode may help."""
    if scan is not None:
        yield scan.source()
        return
    kind = detect_kind(path)
    try:
        source = _describe(path, kind)
    except InputError:
        raise
    except Exception as err:
        raise DamagedError(f"{path}: cannot open {kind} bag ({type(err).__name__}: {err}); the file looks "
                           f"truncated or corrupt: {SALVAGE_HINT}", path) from err
    yield source


def _describe(path: Path, kind: BagKind) -> BagSource:
    if kind == BagKind.ros1:
        with Ros1Reader(path) as reader:
            compression = _ros1_compression(reader)
            _check_ros1_index(path, reader)
            topics = {t: TopicInfo(t, normalize_msgtype(i.msgtype or "?"), i.msgcount)
                      for t, i in reader.topics.items()}
            starts = sorted(c.start_time for c in reader.chunk_infos)
            if not reader.chunk_infos:
                return BagSource(path, kind, "ros1", compression, 0, 0, topics, [])
            return BagSource(path, kind, "ros1", compression, reader.start_time, reader.end_time, topics, starts)
    if kind == BagKind.mcap_ros1:
        from mcap.reader import make_reader

        with path.open("rb") as fh:
            summary = make_reader(fh).get_summary()
            if summary is None:
                raise DamagedError(f"{path}: MCAP file has no summary section (truncated?); {SALVAGE_HINT}", path)
            counts = summary.statistics.channel_message_counts if summary.statistics else {}
            topics = {}
            for cid, ch in summary.channels.items():
                schema = summary.schemas.get(ch.schema_id)
                topics[ch.topic] = TopicInfo(ch.topic, normalize_msgtype(schema.name if schema else "?"),
                                             counts.get(cid, 0))
            stats = summary.statistics
            start = stats.message_start_time if stats else 0
            end = stats.message_end_time if stats else 0
            chunk_comp = {c.compression for c in summary.chunk_indexes} or {""}
            return BagSource(path, kind, "ros1", ",".join(sorted(chunk_comp)) or "none", start, end, topics, [])
    with AnyReader([path]) as reader:
        topics = {t: TopicInfo(t, normalize_msgtype(i.msgtype or "?"), i.msgcount) for t, i in reader.topics.items()}
        return BagSource(path, kind, "cdr", "none", reader.start_time, reader.end_time, topics, [])


def _check_ros1_index(path: Path, reader: Ros1Reader) -> None:
    """The chunk infos' message counts against the index entries per connection: a damaged
    index record (e.g. its connection id) would otherwise drop messages without a word."""
    for conn in reader.connections:
        counted = sum(c.connection_counts.get(conn.id, 0) for c in reader.chunk_infos)
        indexed = len(reader.indexes.get(conn.id, []))
        if counted != indexed:
            raise DamagedError(f"{path}: damaged index: topic {conn.topic} has {counted} messages by the chunk "
                               f"infos but {indexed} index entries; {SALVAGE_HINT}", path)


def _ros1_compression(reader: Ros1Reader) -> str:
    kinds = set()
    assert reader.bio is not None
    for info in reader.chunk_infos[:8]:
        reader.bio.seek(info.pos)
        kinds.add(Header.read(reader.bio, RecordType.CHUNK).get_string("compression"))
    return ",".join(sorted(kinds)) or "none"


def _iter_messages(source: BagSource, topics: list[str], start_ns: int | None, stop_ns: int | None
                   ) -> Iterator[tuple[str, int, bytes]]:
    wanted = set(topics)
    if source.kind == BagKind.ros1:
        yield from _iter_ros1(source.path, wanted, start_ns, stop_ns)
        return
    if source.kind == BagKind.mcap_ros1:
        from mcap.reader import make_reader

        with source.path.open("rb") as fh:
            mcap_reader = make_reader(fh)
            for _schema, channel, message in mcap_reader.iter_messages(topics=sorted(wanted), start_time=start_ns,
                                                                  end_time=stop_ns):
                yield channel.topic, message.log_time, bytes(message.data)
        return
    with AnyReader([source.path]) as any_reader:
        conns = [c for c in any_reader.connections if c.topic in wanted]
        if not conns:
            return
        for conn, time_ns, raw in any_reader.messages(conns, start=start_ns, stop=stop_ns):
            yield conn.topic, time_ns, raw


def _iter_ros1(path: Path, wanted: set[str], start_ns: int | None, stop_ns: int | None
               ) -> Iterator[tuple[str, int, bytes]]:
    """A ROS1 bag's messages of `wanted` topics through its index, in rosbags' order (bag time;
    equal times by connection, then chunk and offset); each chunk decompressed once, when its first message is due, and
    dropped after its last. (Decompressing ahead in a background thread was slower: BENCHMARKS.md.)"""
    with Ros1Reader(path) as reader:
        conns = {c.id: c for c in reader.connections if c.topic in wanted}
        entries = [e for e in heapq.merge(*(reader.indexes[i] for i in conns))
                   if (start_ns is None or e.time >= start_ns) and (stop_ns is None or e.time < stop_ns)]
    with path.open("rb") as fh:
        window = FileWindow(fh, path.stat().st_size)

        def load(chunk_pos: int) -> bytes:
            header, data_pos, data_end = window.ros1_record(chunk_pos)
            if header.get_uint8("op") != RecordType.CHUNK:
                raise ChunkDamage(f"the index points at byte {chunk_pos:,}, which holds no chunk")
            return decompress_chunk(window.read(data_pos, data_end - data_pos), header.get_string("compression"),
                                    header.get_uint32("size"))

        for entry, raw in zip(entries, load_once([e.chunk_pos for e in entries], load), strict=True):
            yield _ros1_message(raw, entry, conns)


def _ros1_message(raw: bytes, entry: IndexData, conns: dict[int, Connection]) -> tuple[str, int, bytes]:
    """The message an index entry points at (connection records before it are skipped)."""
    pos = entry.offset
    while True:
        header, data_pos, data_end = ros1_record(raw, pos, len(raw))
        op = header.get_uint8("op")
        if op != RecordType.CONNECTION:
            break
        pos = data_end
    if op != RecordType.MSGDATA:
        raise ChunkDamage(f"the index points at a record of op {op}, not a message")
    conn = conns.get(header.get_uint32("conn"))
    if conn is None or header.get_time("time") != entry.time:
        raise ChunkDamage("a message does not match its index entry (connection or time)")
    return conn.topic, entry.time, raw[data_pos:data_end]


def time_slices(source: BagSource, parts: int) -> list[tuple[int | None, int | None]]:
    """Split a ROS1 bag into `parts` bag-time ranges whose boundaries are chunk starts."""
    starts = source.chunk_starts_ns
    if parts <= 1 or len(starts) < 2 * parts:
        return [(None, None)]
    cuts = [starts[len(starts) * i // parts] for i in range(1, parts)]
    bounds = [None, *cuts, None]
    return [(bounds[i], bounds[i + 1]) for i in range(parts)]


# --- writing ------------------------------------------------------------------------------


def bag_path(directory: Path, stem: str, fmt: BagFormat) -> Path:
    """ROS1 bags are files `<stem>.bag`; rosbag2 bags are directories `<stem>/`."""
    return directory / (f"{stem}.bag" if fmt == BagFormat.ros1 else stem)


def write_bag(path: Path, fmt: BagFormat, compression: Compression,
              topics: dict[str, str], messages: Iterable[tuple[str, int, bytes]]) -> int:
    """Write `(topic, bag_time_ns, raw_bytes)` records; `topics` maps topic -> msgtype.

    Raw bytes must be ROS1-serialized for `ros1` and CDR for rosbag2. Returns the count.
    """
    if fmt == BagFormat.ros1:
        store = typestore("ros1")
        ros1 = Ros1Writer(path)
        if compression != Compression.none:
            ros1.set_compression(Ros1Writer.CompressionFormat[compression.name.upper()])
        writer: Ros1Writer | Ros2Writer = ros1
    else:
        if compression != Compression.none:
            raise ConfigError("rosbag2 output is written uncompressed (mcap chunks are zstd/lz4 in the "
                              "ROS 2 tool chain); use --compression none")
        store = typestore("cdr")
        plugin = StoragePlugin.MCAP if fmt == BagFormat.rosbag2_mcap else StoragePlugin.SQLITE3
        writer = Ros2Writer(path, version=9, storage_plugin=plugin)
    count = 0
    with writer:
        conns = {t: writer.add_connection(t, mt, typestore=store) for t, mt in topics.items()}
        for topic, time_ns, raw in messages:
            writer.write(conns[topic], time_ns, raw)
            count += 1
    return count
