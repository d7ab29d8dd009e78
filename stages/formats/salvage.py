"""Salvage mode: a damaged bag read record by record from the start, without its index or summary.

`scan_bag` reads a ROS1 bag or an MCAP file (or a rosbag2 directory of them): every chunk is
decompressed, checked against its declared size (and CRC) and parsed whole before any of its
messages counts. After a damaged record the scan resynchronises on the next intact chunk (a
chunk record whose lengths agree and whose data decompresses and parses) and reads on; each
skipped range is reported with the kept messages either side of it per topic. The resulting `BagScan` (an
in-memory index of the intact part, with a `SalvageReport` of what was lost) is read through
`open_bag(path, scan)` like any other bag, in the same message order as the strict readers,
so a salvaged bag decodes to the same frames as an intact copy.
"""

from __future__ import annotations

import sqlite3
import struct
from collections.abc import Callable, Iterator
from contextlib import ExitStack, closing
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import numpy as np
from rosbags.rosbag1.reader import Header, ReaderError, RecordType
from rosbags.rosbag1.reader import normalize as normalize_topic

from pipeline.errors import InputError
from pipeline.recording.rosmsg import Serialization, normalize_msgtype
from pipeline.records import LostRange, SalvageReport, TopicGap, TopicSalvage
from stages.formats import sqlite_pages
from stages.formats.bags import BagKind, BagSource, TopicInfo, detect_kind
from stages.formats.chunks import ChunkDamage, FileWindow, decompress_chunk, load_once, ros1_record

if TYPE_CHECKING:
    from mcap.data_stream import ReadDataStream

ROS1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_ROWS = "sqlite3-rows"  # a Block holding one database's readable rows (`offset`: the row id)
SQLITE_CELLS = "sqlite3-cells"  # rows read from leaf pages the tree no longer reaches (`offset`: the cell's byte)
_MCAP_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


@dataclass(frozen=True)
class Block:
    """A run of bytes holding messages: a chunk (compressed or not) or one bare MCAP message."""

    file: int  # index into BagScan.files
    data_pos: int
    data_size: int
    compression: str  # ROS1: none/bz2/lz4; MCAP: ""/zstd/lz4
    size: int  # uncompressed
    crc: int = 0  # MCAP chunks: crc32 of the uncompressed bytes (0: none recorded)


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


@dataclass
class _ScanState:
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


def scan_bag(path: Path) -> BagScan:
    """Read a damaged ROS1 bag, MCAP file or rosbag2 sqlite3 database (or rosbag2 directory of
    them) from the start and index every intact chunk (sqlite3: every readable row)."""
    kind = detect_kind(path)
    state = _ScanState()
    if kind == BagKind.ros1:
        files: tuple[Path, ...] = (path,)
        _scan_ros1(path, 0, state)
        serialization: Serialization = "ros1"
    elif kind in (BagKind.rosbag2_mcap, BagKind.mcap_ros1):
        files = _rosbag2_files(path) if path.is_dir() else (path,)
        if not files:
            raise InputError(f"{path}: a rosbag2 directory without .mcap files; nothing to salvage")
        whole = [_scan_mcap(f, i, state) for i, f in enumerate(files)]
        state.complete = all(whole)
        serialization = "ros1" if kind == BagKind.mcap_ros1 else "cdr"
    else:
        files = _rosbag2_files(path, ".db3") if path.is_dir() else (path,)
        if not files:
            raise InputError(f"{path}: a rosbag2 directory without .db3 files; nothing to salvage")
        whole = [_scan_sqlite3(f, i, state) for i, f in enumerate(files)]
        state.complete = all(whole)
        serialization = "cdr"
    return _finish(path, kind, serialization, files, state)


def _rosbag2_files(directory: Path, suffix: str = ".mcap") -> tuple[Path, ...]:
    """A rosbag2 directory's storage files in recording order: as metadata.yaml lists them,
    else by the split number in their names."""
    import re

    import yaml

    try:
        info = yaml.safe_load((directory / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        listed = [directory / name for name in info["relative_file_paths"]]
        if listed and all(f.suffix == suffix and f.is_file() for f in listed):
            return tuple(listed)
    except Exception:  # a damaged metadata.yaml: fall back to the names
        pass
    return tuple(sorted(directory.glob(f"*{suffix}"), key=lambda f: [int(t) if t.isdigit() else t
                                                                 for t in re.split(r"(\d+)", f.name)]))


def _finish(path: Path, kind: BagKind, serialization: Serialization, files: tuple[Path, ...],
            state: _ScanState) -> BagScan:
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


def _lost_range(files: tuple[Path, ...], state: _ScanState, lost: tuple[int, int, int, str], time_ns: np.ndarray,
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


def _ros1_connection(header: Header, data: bytes) -> tuple[int, str, str]:
    conn = header.get_uint32("conn")
    topic = normalize_topic(header.get_string("topic"))
    details = Header.read(BytesIO(struct.pack("<I", len(data)) + data))
    return conn, topic, normalize_msgtype(details.get_string("type"))


def _scan_ros1_chunk(raw: bytes) -> tuple[np.ndarray, list[int], dict[int, tuple[str, str]]]:
    """Parse a decompressed chunk whole: its messages (time, conn, offset, length) and connections."""
    rows, conns, defined = [], [], {}
    pos, end = 0, len(raw)
    while pos < end:
        header, data_pos, data_end = ros1_record(raw, pos, end)
        op = header.get_uint8("op")
        if op == RecordType.CONNECTION:
            conn, topic, msgtype = _ros1_connection(header, raw[data_pos:data_end])
            defined[conn] = (topic, msgtype)
        elif op == RecordType.MSGDATA:
            conn = header.get_uint32("conn")
            rows.append((header.get_time("time"), conn, data_pos, data_end - data_pos))
            conns.append(conn)
        else:
            raise ChunkDamage(f"a record of op {op} inside the chunk")
        pos = data_end
    return np.array(rows, np.int64).reshape(-1, 4), conns, defined


def _scan_ros1(path: Path, file_no: int, state: _ScanState) -> None:
    size = path.stat().st_size
    state.bytes_total += size
    with path.open("rb") as fh:
        window = FileWindow(fh, size)
        if fh.read(len(ROS1_MAGIC)) != ROS1_MAGIC:
            raise InputError(f"{path}: does not start like a ROS1 v2.0 bag (#ROSBAG V2.0); nothing to salvage")
        pos = len(ROS1_MAGIC)
        try:
            header, _, pos = window.ros1_record(pos)
            if header.get_uint8("op") != RecordType.BAGHEADER:
                raise ChunkDamage("the first record is not the bag header")
            state.chunks_declared = header.get_uint32("chunk_count")
        except (ChunkDamage, ReaderError) as err:
            state.damage.append(f"bag header at byte {len(ROS1_MAGIC)}: {err}")
            state.bytes_read = len(ROS1_MAGIC)
            return
        state.bytes_read = pos
        in_index = False
        while pos < size:
            what = f"record at byte {pos:,}"
            try:
                header, data_pos, data_end = window.ros1_record(pos)
                op = header.get_uint8("op")
                if op == RecordType.CHUNK:
                    what = f"chunk {state.chunks_read + 1} at byte {pos:,}"
                    if in_index:
                        raise ChunkDamage("a chunk after the index")
                    _keep_ros1_chunk(state, _read_ros1_chunk(window, header, data_pos, data_end, file_no))
                elif op in (RecordType.IDXDATA, RecordType.CHUNK_INFO):
                    in_index = in_index or op == RecordType.CHUNK_INFO
                    if op == RecordType.CHUNK_INFO:
                        state.indexed_chunks.setdefault(file_no, []).append(header.get_uint64("chunk_pos"))
                elif op == RecordType.CONNECTION:  # the index section: every chunk was written
                    in_index = True
                    conn, topic, msgtype = _ros1_connection(header, window.read(data_pos, data_end - data_pos))
                    state.conn_topic.setdefault(conn, (topic, msgtype))
                else:
                    raise ChunkDamage(f"unknown record op {op}")
            except (ChunkDamage, ReaderError, ValueError, OSError, EOFError, struct.error) as err:
                state.damage.append(f"{what}: {err}")
                resume = None if in_index else _resync_ros1(window, pos + 1, size, file_no)
                if resume is None:
                    break
                state.lost.append((file_no, pos, resume, f"{what}: {err}"))
                pos = resume
                continue
            state.bytes_read += data_end - pos
            pos = data_end
        else:
            if not in_index:
                state.damage.append(f"the file ends after chunk {state.chunks_read} without an index "
                                    "(the writer never closed it)")
        state.complete = in_index or bool(state.chunks_declared and state.chunks_read == state.chunks_declared)


_ROS1_CHUNK_OP = b"\x04\x00\x00\x00op=\x05"  # the header field `op=<CHUNK>` with its length prefix
_RESYNC_WINDOW = 1 << 20  # bytes searched per read while resynchronising
_ROS1_HEADER_BEFORE_OP = 96  # a chunk header's fields before `op` (compression, size) fit in this


@dataclass(frozen=True)
class _Ros1Chunk:
    block: Block
    rows: np.ndarray
    conns: list[int]
    defined: dict[int, tuple[str, str]]
    size: int  # the whole record's bytes


def _read_ros1_chunk(window: FileWindow, header: Header, data_pos: int, data_end: int, file_no: int) -> _Ros1Chunk:
    """A chunk record decompressed to exactly its declared size and parsed whole (ChunkDamage if not)."""
    compression, usize = header.get_string("compression"), header.get_uint32("size")
    if usize == 0 and data_end == data_pos:
        raise ChunkDamage("an unfinished chunk (its writer stopped before closing it)")
    raw = decompress_chunk(window.read(data_pos, data_end - data_pos), compression, usize)
    rows, conns, defined = _scan_ros1_chunk(raw)
    return _Ros1Chunk(Block(file_no, data_pos, data_end - data_pos, compression, usize), rows, conns, defined,
                      data_end - data_pos)


def _keep_ros1_chunk(state: _ScanState, chunk: _Ros1Chunk) -> None:
    for conn, topic_type in chunk.defined.items():
        state.conn_topic.setdefault(conn, topic_type)
    state.blocks.append(chunk.block)
    state.rows.append(chunk.rows)
    state.pending_conns.append(chunk.conns)
    state.chunks_read += 1


def _next_intact(window: FileWindow, start: int, size: int, marker: bytes,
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


def _resync_ros1(window: FileWindow, start: int, size: int, file_no: int) -> int | None:
    """The first byte at or after `start` where a whole, intact chunk record begins (its header
    parses, its data decompresses to the declared size and its records parse), or None."""

    def record_at(field_at: int) -> int | None:  # `op=CHUNK` lies in the header of a record just before it
        for record in range(max(start, field_at - 4 - _ROS1_HEADER_BEFORE_OP), field_at - 3):
            try:
                header, data_pos, data_end = window.ros1_record(record)
                if header.get_uint8("op") != RecordType.CHUNK or data_pos - 4 <= field_at:
                    continue
                _read_ros1_chunk(window, header, data_pos, data_end, file_no)
            except (ChunkDamage, ReaderError, ValueError, OSError, EOFError, struct.error):
                continue
            return record
        return None

    return _next_intact(window, start, size, _ROS1_CHUNK_OP, record_at)


def _mcap_record(stream_bytes: bytes | memoryview, op_pos: int, end: int) -> tuple[int, int, int]:
    """opcode, body start, body end of the MCAP record at `op_pos`, bounds-checked against `end`."""
    if op_pos + 9 > end:
        raise ChunkDamage("a record's opcode and length are cut off")
    from mcap.opcode import Opcode

    op, length = struct.unpack_from("<BQ", stream_bytes, op_pos)
    if op_pos + 9 + length > end:
        name = Opcode(op).name.lower().replace("_", " ") if op in iter(Opcode) else f"op 0x{op:02x}"
        raise ChunkDamage(f"a {name} record of {length:,} bytes runs past the end")
    return op, op_pos + 9, op_pos + 9 + length


def _mcap_body(body: bytes) -> ReadDataStream:
    from mcap.data_stream import ReadDataStream

    return ReadDataStream(BytesIO(body))


def _scan_mcap_chunk(raw: bytes, schemas: dict[int, str], channels: dict[int, tuple[str, int]]
                     ) -> tuple[np.ndarray, list[int]]:
    from mcap.opcode import Opcode
    from mcap.records import Channel, Schema

    rows, conns = [], []
    pos, end = 0, len(raw)
    while pos < end:
        op, start, stop = _mcap_record(raw, pos, end)
        if op == Opcode.MESSAGE:
            if stop - start < _MCAP_MESSAGE_HEADER.size:
                raise ChunkDamage("a message record shorter than its header")
            channel, _seq, log_time, _pub = _MCAP_MESSAGE_HEADER.unpack_from(raw, start)
            rows.append((log_time, 0, start + _MCAP_MESSAGE_HEADER.size, stop - start - _MCAP_MESSAGE_HEADER.size))
            conns.append(channel)
        elif op == Opcode.SCHEMA:
            schema = Schema.read(_mcap_body(raw[start:stop]))
            schemas.setdefault(schema.id, schema.name)
        elif op == Opcode.CHANNEL:
            ch = Channel.read(_mcap_body(raw[start:stop]))
            channels.setdefault(ch.id, (ch.topic, ch.schema_id))
        pos = stop
    return np.array(rows, np.int64).reshape(-1, 4), conns


def _scan_mcap(path: Path, file_no: int, state: _ScanState) -> bool:
    """Scan one MCAP file; True when its data section is whole (only the summary may be lost).
    Channel ids are per file: they are kept as (file_no << 16) | id."""
    from mcap.exceptions import McapError
    from mcap.opcode import Opcode
    from mcap.records import Channel, Chunk, Schema

    size = path.stat().st_size
    state.bytes_total += size
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int]] = {}
    first_block = len(state.blocks)
    data_end = False
    with path.open("rb") as fh:
        window = FileWindow(fh, size)
        if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise InputError(f"{path}: does not start like an MCAP file; nothing to salvage")
        pos = len(MCAP_MAGIC)
        state.bytes_read += pos
        while pos < size:
            what = f"{path.name}: record at byte {pos:,}"
            try:
                op, start, stop = _mcap_record(window.read(pos, min(9, size - pos)), 0, size - pos)
                start, stop = pos + start, pos + stop
                if data_end and op in (Opcode.CHUNK, Opcode.MESSAGE):
                    raise ChunkDamage("a data record in the summary section")
                if op == Opcode.FOOTER:
                    if not data_end:
                        raise ChunkDamage("a footer before the data-end record")
                    state.bytes_read += size - pos
                    break
                if op == Opcode.CHUNK:
                    what = f"{path.name}: chunk {state.chunks_read + 1} at byte {pos:,}"
                    chunk = Chunk.read(_mcap_body(window.read(start, stop - start)))
                    data_pos = start + 40 + len(chunk.compression.encode())
                    if data_pos + len(chunk.data) > stop:
                        raise ChunkDamage("its data runs past the record")
                    raw = decompress_chunk(chunk.data, chunk.compression, chunk.uncompressed_size,
                                           chunk.uncompressed_crc)
                    rows, conns = _scan_mcap_chunk(raw, schemas, channels)
                    state.blocks.append(Block(file_no, data_pos, len(chunk.data), chunk.compression,
                                              chunk.uncompressed_size, chunk.uncompressed_crc))
                    state.rows.append(rows)
                    state.pending_conns.append(conns)
                    state.chunks_read += 1
                elif op == Opcode.MESSAGE:  # a message outside any chunk
                    body = window.read(start, stop - start)
                    if len(body) < _MCAP_MESSAGE_HEADER.size:
                        raise ChunkDamage("a message record shorter than its header")
                    channel, _seq, log_time, _pub = _MCAP_MESSAGE_HEADER.unpack_from(body, 0)
                    state.blocks.append(Block(file_no, start, stop - start, "", stop - start))
                    state.rows.append(np.array([[log_time, 0, _MCAP_MESSAGE_HEADER.size,
                                                 stop - start - _MCAP_MESSAGE_HEADER.size]], np.int64))
                    state.pending_conns.append([channel])
                elif op == Opcode.SCHEMA:
                    schema = Schema.read(_mcap_body(window.read(start, stop - start)))
                    schemas.setdefault(schema.id, schema.name)
                elif op == Opcode.CHANNEL:
                    ch = Channel.read(_mcap_body(window.read(start, stop - start)))
                    channels.setdefault(ch.id, (ch.topic, ch.schema_id))
                elif op == Opcode.DATA_END:  # the data section is whole; the summary follows (its
                    data_end = True  # schemas and channels name the topics that have no message)
                elif op == Opcode.CHUNK_INDEX:  # message start and end times, then the chunk's offset
                    offset = struct.unpack_from("<Q", window.read(start + 16, 8))[0]
                    state.indexed_chunks.setdefault(file_no, []).append(offset)
            except (ChunkDamage, McapError, ValueError, OSError, EOFError, struct.error, UnicodeDecodeError) as err:
                reason = f"{what}{' (summary section)' if data_end else ''}: {err or type(err).__name__}"
                state.damage.append(reason)
                resume = None if data_end else _resync_mcap(window, pos + 1, size, schemas, channels)
                if resume is None:
                    break
                state.lost.append((file_no, pos, resume, reason))
                pos = resume
                continue
            state.bytes_read += stop - pos
            pos = stop
        else:
            if not data_end:
                state.damage.append(f"{path.name}: the file ends without its data-end record (the writer never "
                                    "closed it)")
    for cid, (topic, schema_id) in channels.items():
        state.conn_topic[(file_no << 16) | cid] = (topic, normalize_msgtype(schemas.get(schema_id, "?")))
    for conns in state.pending_conns[first_block:]:
        conns[:] = [(file_no << 16) | c for c in conns]
    return data_end


_MCAP_CHUNK_OP = b"\x06"
_MCAP_COMPRESSIONS = ("", "zstd", "lz4")


def _resync_mcap(window: FileWindow, start: int, size: int, schemas: dict[int, str],
                 channels: dict[int, tuple[str, int]]) -> int | None:
    """The first byte at or after `start` where a whole, intact chunk record begins (its lengths
    agree, its data decompresses to the declared size and CRC and its records parse), or None."""
    return _next_intact(window, start, size, _MCAP_CHUNK_OP,
                        lambda op_pos: op_pos if _is_mcap_chunk(window, op_pos, size, schemas, channels) else None)


def _is_mcap_chunk(window: FileWindow, op_pos: int, size: int, schemas: dict[int, str],
                   channels: dict[int, tuple[str, int]]) -> bool:
    from mcap.exceptions import McapError
    from mcap.records import Chunk

    try:
        head = window.read(op_pos, min(9 + 36, size - op_pos))
        (length,) = struct.unpack_from("<Q", head, 1)
        (name_len,) = struct.unpack_from("<I", head, 9 + 28)
        if op_pos + 9 + length > size or name_len > 4 or 9 + 32 + name_len + 8 > 9 + length:
            return False
        body = window.read(op_pos + 9, length)
        if body[32 : 32 + name_len].decode() not in _MCAP_COMPRESSIONS:
            return False
        (records_len,) = struct.unpack_from("<Q", body, 32 + name_len)
        if records_len != length - 32 - name_len - 8:
            return False
        chunk = Chunk.read(_mcap_body(body))
        raw = decompress_chunk(chunk.data, chunk.compression, chunk.uncompressed_size, chunk.uncompressed_crc)
        _scan_mcap_chunk(raw, dict(schemas), dict(channels))  # copies: a candidate defines nothing
    except (ChunkDamage, McapError, ValueError, OSError, EOFError, struct.error, UnicodeDecodeError):
        return False
    return True


# --- rosbag2 sqlite3 -----------------------------------------------------------------------------

SQLITE_MESSAGES = "SELECT id, topic_id, timestamp, data FROM messages"


def _sqlite_open(path: Path) -> sqlite3.Connection:
    return sqlite3.connect(f"file:{path}?mode=ro", uri=True)


def _sqlite_try(con: sqlite3.Connection, sql: str, args: tuple[int, ...] = ()) -> tuple | sqlite3.Error | None:
    """The first row of `sql`, None when there is none, the error when SQLite cannot read it."""
    try:
        return con.execute(sql, args).fetchone()
    except sqlite3.DatabaseError as err:
        return err


def _scan_sqlite3(path: Path, file_no: int, state: _ScanState) -> bool:
    """Every row of `messages` that SQLite can still read, in id order: a cursor over the table
    until it hits a damaged page, then ids probed one at a time (each lookup walks the b-tree
    from its root) until one reads, and the cursor resumes there. A row counts only once its
    whole payload (overflow pages included) was read. Where the cursor failed, the file is then
    read page by page (`sqlite_pages`) for the rows on whole leaf pages that the damaged tree no
    longer reaches. True when every row was readable."""
    state.bytes_total += path.stat().st_size
    con = _sqlite_open(path)
    try:
        topics = con.execute("SELECT id, name, type FROM topics").fetchall()
    except sqlite3.DatabaseError as err:
        state.damage.append(f"{path.name}: the topics table is unreadable ({err}); no message can be attributed")
        con.close()
        return False
    for topic_id, name, msgtype in topics:
        state.conn_topic[(file_no << 32) | topic_id] = (name, normalize_msgtype(msgtype))
    last = _sqlite_try(con, "SELECT max(id) FROM messages")
    last_id = last[0] if isinstance(last, tuple) else None
    if isinstance(last, tuple) and last[0] is None:  # an empty table
        con.close()
        return True
    rows: list[tuple[int, int, int, int]] = []
    conns: list[int] = []

    def keep(rowid: int, topic_id: int, stamp_ns: int, data: bytes) -> None:
        rows.append((stamp_ns, rowid, rowid, len(data)))  # conn = rowid: equal stamps in id order, as strictly
        conns.append((file_no << 32) | topic_id)
        state.bytes_read += len(data)

    unreadable: list[int] = []
    cells: dict[int, sqlite_pages.MessageCell] | None = None
    next_id, reason = 1, ""
    while True:
        try:
            for row in con.execute(f"{SQLITE_MESSAGES} WHERE id >= ? ORDER BY id", (next_id,)):
                keep(*row)
                next_id = row[0] + 1
            break
        except sqlite3.DatabaseError as err:
            reason = reason or str(err)
            if cells is None:  # read the pages once: they also bound the ids where max(id) is unreadable
                cells = _leaf_cells(path)
            if last_id is None:
                last_id = max(cells, default=0)
            # The cursor failed at or after next_id (its seek can fail on a damaged page next to
            # a readable row): probe ids one by one, keep the first readable row, resume after it.
            got = None
            while next_id <= last_id:
                got = _sqlite_try(con, f"{SQLITE_MESSAGES} WHERE id = ?", (next_id,))
                next_id += 1
                if isinstance(got, tuple):
                    keep(*got)
                    break
                if got is not None:
                    unreadable.append(next_id - 1)
            if not isinstance(got, tuple):
                break
    con.close()
    state.blocks.append(Block(file=file_no, data_pos=0, data_size=0, compression=SQLITE_ROWS, size=0))
    state.rows.append(np.array(rows, np.int64).reshape(-1, 4))
    state.pending_conns.append(conns)
    recovered = [cells[r] for r in unreadable if cells and r in cells
                 and (file_no << 32) | cells[r].topic_id in state.conn_topic]
    if recovered:
        state.blocks.append(Block(file=file_no, data_pos=0, data_size=0, compression=SQLITE_CELLS, size=0))
        state.rows.append(np.array([(c.timestamp, c.rowid, c.cell_pos, c.data_size) for c in recovered], np.int64))
        state.pending_conns.append([(file_no << 32) | c.topic_id for c in recovered])
        state.bytes_read += sum(c.data_size for c in recovered)
        state.damage.append(f"{path.name}: {len(recovered)} rows the damaged tree no longer reaches read from "
                            "their leaf pages")
    lost = sorted(set(unreadable) - {c.rowid for c in recovered})
    for first, end in _runs(lost):
        state.damage.append(f"{path.name}: rows {first}-{end - 1} unreadable ({reason})")
        state.lost.append((file_no, first, end, f"rows unreadable: {reason}"))
    state.chunks_read += len(rows) + len(recovered)
    state.chunks_declared += last_id or 0
    return not unreadable


def _leaf_cells(path: Path) -> dict[int, sqlite_pages.MessageCell]:
    """Every whole `messages` record on the file's leaf pages by row id; a row id found twice
    (a stale copy) is dropped rather than guessed at."""
    with path.open("rb") as fh:
        geo = sqlite_pages.geometry(fh, path.stat().st_size)
        if geo is None:
            return {}
        found: dict[int, sqlite_pages.MessageCell] = {}
        twice: set[int] = set()
        for cell in sqlite_pages.message_cells(fh, geo):
            if cell.rowid in found:
                twice.add(cell.rowid)
            found[cell.rowid] = cell
    return {r: c for r, c in found.items() if r not in twice}


def _runs(ids: list[int]) -> Iterator[tuple[int, int]]:
    """Runs of consecutive (sorted) ids as [first, end)."""
    if not ids:
        return
    start = prev = ids[0]
    for i in ids[1:]:
        if i != prev + 1:
            yield start, prev + 1
            start = i
        prev = i
    yield start, prev + 1


def _iter_sqlite_rows(scan: BagScan, order: np.ndarray) -> Iterator[tuple[str, int, bytes]]:
    """The rows at `order`, each read again: by id through SQLite, or from its leaf page where
    the scan found it only there (the scan kept only where they are)."""
    with ExitStack() as stack:
        cons: dict[int, sqlite3.Connection] = {}
        pages: dict[int, tuple[BinaryIO, sqlite_pages.Geometry]] = {}
        for b in sorted(set(scan.block[order].tolist())):
            path = scan.files[scan.blocks[b].file]
            if scan.blocks[b].compression == SQLITE_ROWS:
                cons[b] = stack.enter_context(closing(_sqlite_open(path)))
            else:
                fh = stack.enter_context(path.open("rb"))
                geo = sqlite_pages.geometry(fh, path.stat().st_size)
                assert geo is not None  # the scan read these pages
                pages[b] = (fh, geo)
        for i in order:
            b, at = int(scan.block[i]), int(scan.offset[i])
            if b in cons:
                (data,) = cons[b].execute("SELECT data FROM messages WHERE id = ?", (at,)).fetchone()
            else:
                data = sqlite_pages.read_message_data(*pages[b], at)
            yield scan.topics[scan.topic[i]], int(scan.time_ns[i]), bytes(data)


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
        yield from _iter_sqlite_rows(scan, order)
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
