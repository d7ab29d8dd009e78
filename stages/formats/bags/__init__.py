"""Bags in and out, one module per container: `ros1` (.bag), `mcap` (rosbag2's mcap storage
and ROS1-profile MCAP), `sqlite3` (rosbag2's sqlite3 storage); `chunks` is the chunk codec
they share, `common` the records every container uses. This module dispatches by container.

Readers behind one interface: ROS1 .bag (none/lz4/bz2), rosbag2 (directory, bare .db3 /
.mcap) through rosbags, and ROS1-profile MCAP (which rosbags refuses) through `mcap`; writers
through rosbags. A `BagSource` lists topics and yields `(topic, bag_time_ns, raw_bytes)`;
decoding is `pipeline.recording.codec`'s job. ROS1 bags can also be read in time slices
aligned to chunk starts, so several processes decompress disjoint chunks in parallel.

A truncated or damaged bag is a `DamagedError` naming `--salvage`. Salvage mode (`scan_bag`)
reads a damaged bag record by record from the start, without its index or summary, and after
a damaged record resynchronises on the next intact chunk (sqlite3: reads every row SQLite can
still read, then the leaf pages its tree no longer reaches); each skipped range is reported
with the kept messages either side of it per topic. The resulting `BagScan` (an in-memory
index of the intact part, with a `SalvageReport` of what was lost) is read through
`open_bag(path, scan)` like any other bag, in the same message order as the strict readers,
so a salvaged bag decodes to the same frames as an intact copy.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from pipeline.config import BagFormat, Compression
from pipeline.errors import ConfigError, DamagedError, InputError
from pipeline.recording.rosmsg import Serialization, normalize_msgtype, typestore
from pipeline.records import LostRange, SalvageReport, TopicGap, TopicSalvage
from stages.formats.bags import mcap, ros1, sqlite3
from stages.formats.bags.chunks import FileWindow, decompress_chunk, load_once
from stages.formats.bags.common import (
    SALVAGE_HINT,
    BagKind,
    Block,
    Contents,
    ScanState,
    TopicInfo,
    rosbag2_files,
)

__all__ = ["SALVAGE_HINT", "BagKind", "BagScan", "BagSource", "TopicInfo", "bag_path", "detect_kind", "open_bag",
           "scan_bag", "time_slices", "write_bag"]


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
    scan: BagScan | None = None  # salvage mode: the intact part, read from its index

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


@dataclass(frozen=True)
class BagScan:
    """What a record-by-record scan found intact in a damaged bag: an in-memory index.

    Message arrays are in file order; `conn` orders messages of equal bag time the way the
    strict reader does (ROS1: by connection id; MCAP: file order, conn 0). Picklable, so decode
    workers read their time slice from it without scanning again.
    """

    path: Path
    kind: BagKind
    serialization: Serialization
    files: tuple[Path, ...]
    topics: tuple[str, ...]
    types: tuple[str, ...]  # per topic
    blocks: tuple[Block, ...]
    time_ns: np.ndarray  # int64, per message
    topic: np.ndarray  # int32 index into topics
    conn: np.ndarray  # int64
    block: np.ndarray  # int32 index into blocks
    offset: np.ndarray  # int64: the message data inside its block's uncompressed bytes
    length: np.ndarray  # int64
    report: SalvageReport

    def messages(self, topics: list[str], start_ns: int | None = None, stop_ns: int | None = None
                 ) -> Iterator[tuple[str, int, bytes]]:
        """Raw messages of `topics` in the strict readers' order, optionally within [start, stop)."""
        return _iter_scanned(self, topics, start_ns, stop_ns)

    def source(self) -> BagSource:
        counts = np.bincount(self.topic, minlength=len(self.topics))
        topics = {t: TopicInfo(t, self.types[i], int(counts[i])) for i, t in enumerate(self.topics)}
        start = int(self.time_ns.min()) if len(self.time_ns) else 0
        end = int(self.time_ns.max()) + 1 if len(self.time_ns) else 0
        starts = np.full(len(self.blocks), np.iinfo(np.int64).max, np.int64)
        np.minimum.at(starts, self.block, self.time_ns)
        chunk_starts = sorted(int(t) for t in starts if t != np.iinfo(np.int64).max)
        compression = ",".join(sorted({b.compression or "none" for b in self.blocks})) or "none"
        return BagSource(self.path, self.kind, self.serialization, compression, start, end, topics, chunk_starts,
                         scan=self)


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
        return BagKind.mcap_ros1 if mcap.profile(path) == "ros1" else BagKind.rosbag2_mcap
    raise InputError(f"{path}: unknown bag type (expected .bag, .db3, .mcap or a rosbag2 directory)")


@contextmanager
def open_bag(path: Path, scan: BagScan | None = None) -> Iterator[BagSource]:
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
        contents = ros1.contents(path)
    elif kind == BagKind.mcap_ros1:
        contents = mcap.contents(path)
    else:
        with AnyReader([path]) as reader:
            topics = {t: TopicInfo(t, normalize_msgtype(i.msgtype or "?"), i.msgcount)
                      for t, i in reader.topics.items()}
            contents = Contents("cdr", "none", reader.start_time, reader.end_time, topics, [])
    return BagSource(path, kind, *contents)


def _iter_messages(source: BagSource, topics: list[str], start_ns: int | None, stop_ns: int | None
                   ) -> Iterator[tuple[str, int, bytes]]:
    wanted = set(topics)
    if source.kind == BagKind.ros1:
        yield from ros1.messages(source.path, wanted, start_ns, stop_ns)
        return
    if source.kind == BagKind.mcap_ros1:
        yield from mcap.messages(source.path, wanted, start_ns, stop_ns)
        return
    with AnyReader([source.path]) as any_reader:
        conns = [c for c in any_reader.connections if c.topic in wanted]
        if not conns:
            return
        for conn, time_ns, raw in any_reader.messages(conns, start=start_ns, stop=stop_ns):
            yield conn.topic, time_ns, raw


def time_slices(source: BagSource, parts: int) -> list[tuple[int | None, int | None]]:
    """Split a ROS1 bag into `parts` bag-time ranges whose boundaries are chunk starts."""
    starts = source.chunk_starts_ns
    if parts <= 1 or len(starts) < 2 * parts:
        return [(None, None)]
    cuts = [starts[len(starts) * i // parts] for i in range(1, parts)]
    bounds = [None, *cuts, None]
    return [(bounds[i], bounds[i + 1]) for i in range(parts)]


# --- salvage ----------------------------------------------------------------------------------


def scan_bag(path: Path) -> BagScan:
    """Read a damaged ROS1 bag, MCAP file or rosbag2 sqlite3 database (or rosbag2 directory of
    them) from the start and index every intact chunk (sqlite3: every readable row)."""
    kind = detect_kind(path)
    state = ScanState()
    if kind == BagKind.ros1:
        files: tuple[Path, ...] = (path,)
        ros1.scan(path, 0, state)
        serialization: Serialization = "ros1"
    elif kind in (BagKind.rosbag2_mcap, BagKind.mcap_ros1):
        files = rosbag2_files(path, ".mcap") if path.is_dir() else (path,)
        if not files:
            raise InputError(f"{path}: a rosbag2 directory without .mcap files; nothing to salvage")
        whole = [mcap.scan(f, i, state) for i, f in enumerate(files)]
        state.complete = all(whole)
        serialization = "ros1" if kind == BagKind.mcap_ros1 else "cdr"
    else:
        files = rosbag2_files(path, ".db3") if path.is_dir() else (path,)
        if not files:
            raise InputError(f"{path}: a rosbag2 directory without .db3 files; nothing to salvage")
        whole = [sqlite3.scan(f, i, state) for i, f in enumerate(files)]
        state.complete = all(whole)
        serialization = "cdr"
    return _finish(path, kind, serialization, files, state)


def _finish(path: Path, kind: BagKind, serialization: Serialization, files: tuple[Path, ...],
            state: ScanState) -> BagScan:
    for name, msgtype in state.conn_topic.values():  # topics without an intact message count too, as 0
        state.topic_index(name, msgtype)
    time_parts, topic_parts, conn_parts, block_parts, offset_parts, length_parts = [], [], [], [], [], []
    orphans = 0
    for b, (rows, conns) in enumerate(zip(state.rows, state.pending_conns, strict=True)):
        known = np.array([c in state.conn_topic for c in conns], bool)
        orphans += int((~known).sum())
        rows, ids = rows[known], [c for c in conns if c in state.conn_topic]
        time_parts.append(rows[:, 0])
        conn_parts.append(rows[:, 1])
        offset_parts.append(rows[:, 2])
        length_parts.append(rows[:, 3])
        topic_parts.append(np.array([state.topic_index(*state.conn_topic[c]) for c in ids], np.int32))
        block_parts.append(np.full(len(rows), b, np.int32))
    if orphans:
        state.damage.append(f"{orphans} messages of connections never defined were dropped")

    def cat(parts: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.empty(0, dtype)

    time_ns, topic = cat(time_parts, np.int64), cat(topic_parts, np.int32)
    per_topic = []
    for i, name in enumerate(state.topics):
        times = time_ns[topic == i]
        if len(times):
            per_topic.append(TopicSalvage(topic=name, type=state.types[i], messages=len(times),
                                          start_ns=int(times.min()), end_ns=int(times.max())))
    block_file = np.array([b.file for b in state.blocks], np.int64)[cat(block_parts, np.int32)]
    # where a message lies, to place it before or after a lost range: its block's byte offset, or
    # (sqlite3) its row id
    position = (cat(offset_parts, np.int64) if kind == BagKind.rosbag2_sqlite3
                else np.array([b.data_pos for b in state.blocks], np.int64)[cat(block_parts, np.int32)])
    lost = [_lost_range(files, state, r, time_ns, topic, block_file, position, by_row=kind == BagKind.rosbag2_sqlite3)
            for r in state.lost]
    report = SalvageReport(
        path=str(path), format=kind, damage="; ".join(state.damage) or "no damaged record found",
        bytes_total=state.bytes_total, bytes_read=state.bytes_read, chunks_read=state.chunks_read,
        chunks_declared=state.chunks_declared, complete=state.complete and not lost,
        topics=sorted(per_topic, key=lambda t: t.topic), lost=lost)
    return BagScan(path=path, kind=kind, serialization=serialization, files=files, topics=tuple(state.topics),
                   types=tuple(state.types), blocks=tuple(state.blocks), time_ns=time_ns, topic=topic,
                   conn=cat(conn_parts, np.int64), block=cat(block_parts, np.int32),
                   offset=cat(offset_parts, np.int64), length=cat(length_parts, np.int64), report=report)


def _lost_range(files: tuple[Path, ...], state: ScanState, lost: tuple[int, int, int, str], time_ns: np.ndarray,
                topic: np.ndarray, block_file: np.ndarray, block_pos: np.ndarray, by_row: bool = False) -> LostRange:
    """A skipped range with, per topic, the kept messages either side of it (and the chunks the
    bag's own index places inside it, when the index was read); `by_row`: a range of sqlite3 row
    ids, not bytes."""
    file_no, start, end, reason = lost
    in_file = block_file == file_no
    gaps = []
    for i, name in enumerate(state.topics):
        mine = in_file & (topic == i)
        before, after = time_ns[mine & (block_pos < start)], time_ns[mine & (block_pos >= end)]
        gaps.append(TopicGap(topic=name, last_before_ns=int(before.max()) if len(before) else None,
                             first_after_ns=int(after.min()) if len(after) else None))
    indexed = state.indexed_chunks.get(file_no)
    chunks = sum(start <= p < end for p in indexed) if indexed else None
    if by_row:
        return LostRange(file=files[file_no].name, byte_start=0, byte_end=0, chunks=None, reason=reason,
                         topics=sorted(gaps, key=lambda g: g.topic), rowid_start=start, rowid_end=end)
    return LostRange(file=files[file_no].name, byte_start=start, byte_end=end, chunks=chunks, reason=reason,
                     topics=sorted(gaps, key=lambda g: g.topic))


def _iter_scanned(scan: BagScan, topics: list[str], start_ns: int | None, stop_ns: int | None
                  ) -> Iterator[tuple[str, int, bytes]]:
    """Messages of `topics` from a scan, in the strict readers' order (bag time, then connection
    for ROS1, then file order); each block is decompressed once and dropped after its last message."""
    wanted_topics = set(topics)
    wanted = np.array([i for i, t in enumerate(scan.topics) if t in wanted_topics], np.int32)
    keep = np.isin(scan.topic, wanted)
    if start_ns is not None:
        keep &= scan.time_ns >= start_ns
    if stop_ns is not None:
        keep &= scan.time_ns < stop_ns
    idx = np.nonzero(keep)[0]
    order = idx[np.lexsort((idx, scan.conn[idx], scan.time_ns[idx]))]
    if scan.kind == BagKind.rosbag2_sqlite3:
        rows = sqlite3.scanned_data(scan.files, scan.blocks, scan.block[order], scan.offset[order])
        for i, data in zip(order, rows, strict=True):
            yield scan.topics[scan.topic[i]], int(scan.time_ns[i]), data
        return
    with ExitStack() as stack:
        windows = [FileWindow(stack.enter_context(f.open("rb")), f.stat().st_size) for f in scan.files]

        def load(b: int) -> bytes:
            block = scan.blocks[b]
            return decompress_chunk(windows[block.file].read(block.data_pos, block.data_size), block.compression,
                                    block.size, block.crc)

        for i, raw in zip(order, load_once([int(b) for b in scan.block[order]], load), strict=True):
            at = int(scan.offset[i])
            yield scan.topics[scan.topic[i]], int(scan.time_ns[i]), raw[at : at + int(scan.length[i])]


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
        ros1_writer = Ros1Writer(path)
        if compression != Compression.none:
            ros1_writer.set_compression(Ros1Writer.CompressionFormat[compression.name.upper()])
        writer: Ros1Writer | Ros2Writer = ros1_writer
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
