"""ROS1 `.bag` v2.0 (chunks none/lz4/bz2): its records, the strict reader and salvage mode's scan.

Strict reading takes the connections, chunk infos and index entries from rosbags' reader and
decompresses each chunk here, once. Salvage mode reads record by record from the start: every
chunk is decompressed, checked against its declared size and parsed whole before any of its
messages counts; after a damaged record the scan resynchronises on the next intact chunk.
"""

from __future__ import annotations

import heapq
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import numpy as np
from rosbags.interfaces import Connection
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1.reader import Header, IndexData, ReaderError, RecordType
from rosbags.rosbag1.reader import normalize as normalize_topic

from pipeline.errors import DamagedError, InputError
from pipeline.recording.rosmsg import normalize_msgtype
from stages.formats.bags.chunks import ChunkDamage, FileWindow, decompress_chunk, load_once
from stages.formats.bags.common import SALVAGE_HINT, Block, Contents, ScanState, TopicInfo, next_intact

MAGIC = b"#ROSBAG V2.0\n"
_RECORD_NAMES: dict[int, str] = {RecordType.MSGDATA: "message", RecordType.BAGHEADER: "bag header",
                                 RecordType.IDXDATA: "index data", RecordType.CHUNK: "chunk",
                                 RecordType.CHUNK_INFO: "chunk info", RecordType.CONNECTION: "connection"}
_CHUNK_OP = b"\x04\x00\x00\x00op=\x05"  # the header field `op=<CHUNK>` with its length prefix
_HEADER_BEFORE_OP = 96  # a chunk header's fields before `op` (compression, size) fit in this


# --- records ------------------------------------------------------------------------------------


def _u32(data: bytes | memoryview, pos: int) -> int:
    return int(struct.unpack_from("<I", data, pos)[0])


def parse_record(buf: bytes | memoryview, pos: int, end: int) -> tuple[Header, int, int]:
    """The ROS1 record at `pos` of `buf` (`header_len header data_len data`), bounds-checked
    against `end`: its header, data start and data end."""
    if pos + 4 > end:
        raise ChunkDamage("a record header length is cut off")
    header_len = _u32(buf, pos)
    data_len_at = pos + 4 + header_len
    if data_len_at + 4 > end:
        raise ChunkDamage(f"a record header of {header_len} bytes runs past the end")
    header = Header.read(BytesIO(bytes(buf[pos:data_len_at])))
    data_len = _u32(buf, data_len_at)
    data_pos = data_len_at + 4
    if data_pos + data_len > end:
        raise ChunkDamage(f"a record's data of {data_len} bytes runs past the end (truncated)")
    return header, data_pos, data_pos + data_len


def read_record(window: FileWindow, pos: int) -> tuple[Header, int, int]:
    """The ROS1 record at byte `pos` of the file: its header, data start and data end."""
    head = window.read(pos, 4) if pos + 4 <= window.size else b""
    if not head:
        raise ChunkDamage("a record header length is cut off")
    header_len = _u32(head, 0)
    if pos + 8 + header_len > window.size:
        raise ChunkDamage(f"a record header of {header_len:,} bytes runs past the end of the file")
    rest = window.read(pos + 4, header_len + 4)
    header = Header.read(BytesIO(head + rest[:header_len]))
    data_len = _u32(rest, header_len)
    data_pos = pos + 8 + header_len
    if data_pos + data_len > window.size:
        op = header.get("op", b"")
        name = _RECORD_NAMES.get(op[0] if len(op) == 1 else -1, "record")
        raise ChunkDamage(f"a {name} record's data of {data_len:,} bytes runs past the end of the file "
                          "(truncated)")
    return header, data_pos, data_pos + data_len


# --- strict reading -----------------------------------------------------------------------------


def contents(path: Path) -> Contents:
    """The topics, times and chunk starts the bag's index gives (DamagedError where the index
    disagrees with its chunk infos)."""
    with Ros1Reader(path) as reader:
        compression = _compression(reader)
        _check_index(path, reader)
        topics = {t: TopicInfo(t, normalize_msgtype(i.msgtype or "?"), i.msgcount)
                  for t, i in reader.topics.items()}
        starts = sorted(c.start_time for c in reader.chunk_infos)
        if not reader.chunk_infos:
            return Contents("ros1", compression, 0, 0, topics, [])
        return Contents("ros1", compression, reader.start_time, reader.end_time, topics, starts)


def _check_index(path: Path, reader: Ros1Reader) -> None:
    """The chunk infos' message counts against the index entries per connection: a damaged
    index record (e.g. its connection id) would otherwise drop messages without a word."""
    for conn in reader.connections:
        counted = sum(c.connection_counts.get(conn.id, 0) for c in reader.chunk_infos)
        indexed = len(reader.indexes.get(conn.id, []))
        if counted != indexed:
            raise DamagedError(f"{path}: damaged index: topic {conn.topic} has {counted} messages by the chunk "
                               f"infos but {indexed} index entries; {SALVAGE_HINT}", path)


def _compression(reader: Ros1Reader) -> str:
    kinds = set()
    assert reader.bio is not None
    for info in reader.chunk_infos[:8]:
        reader.bio.seek(info.pos)
        kinds.add(Header.read(reader.bio, RecordType.CHUNK).get_string("compression"))
    return ",".join(sorted(kinds)) or "none"


def messages(path: Path, wanted: set[str], start_ns: int | None, stop_ns: int | None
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
            header, data_pos, data_end = read_record(window, chunk_pos)
            if header.get_uint8("op") != RecordType.CHUNK:
                raise ChunkDamage(f"the index points at byte {chunk_pos:,}, which holds no chunk")
            return decompress_chunk(window.read(data_pos, data_end - data_pos), header.get_string("compression"),
                                    header.get_uint32("size"))

        for entry, raw in zip(entries, load_once([e.chunk_pos for e in entries], load), strict=True):
            yield _message(raw, entry, conns)


def _message(raw: bytes, entry: IndexData, conns: dict[int, Connection]) -> tuple[str, int, bytes]:
    """The message an index entry points at (connection records before it are skipped)."""
    pos = entry.offset
    while True:
        header, data_pos, data_end = parse_record(raw, pos, len(raw))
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


# --- salvage scan -------------------------------------------------------------------------------


def _connection(header: Header, data: bytes) -> tuple[int, str, str]:
    conn = header.get_uint32("conn")
    topic = normalize_topic(header.get_string("topic"))
    details = Header.read(BytesIO(struct.pack("<I", len(data)) + data))
    return conn, topic, normalize_msgtype(details.get_string("type"))


def _scan_chunk(raw: bytes) -> tuple[np.ndarray, list[int], dict[int, tuple[str, str]]]:
    """Parse a decompressed chunk whole: its messages (time, conn, offset, length) and connections."""
    rows, conns, defined = [], [], {}
    pos, end = 0, len(raw)
    while pos < end:
        header, data_pos, data_end = parse_record(raw, pos, end)
        op = header.get_uint8("op")
        if op == RecordType.CONNECTION:
            conn, topic, msgtype = _connection(header, raw[data_pos:data_end])
            defined[conn] = (topic, msgtype)
        elif op == RecordType.MSGDATA:
            conn = header.get_uint32("conn")
            rows.append((header.get_time("time"), conn, data_pos, data_end - data_pos))
            conns.append(conn)
        else:
            raise ChunkDamage(f"a record of op {op} inside the chunk")
        pos = data_end
    return np.array(rows, np.int64).reshape(-1, 4), conns, defined


def scan(path: Path, file_no: int, state: ScanState) -> None:
    """Scan one ROS1 bag into `state`, chunk by chunk, up to its index section."""
    size = path.stat().st_size
    state.bytes_total += size
    with path.open("rb") as fh:
        window = FileWindow(fh, size)
        if fh.read(len(MAGIC)) != MAGIC:
            raise InputError(f"{path}: does not start like a ROS1 v2.0 bag (#ROSBAG V2.0); nothing to salvage")
        pos = len(MAGIC)
        try:
            header, _, pos = read_record(window, pos)
            if header.get_uint8("op") != RecordType.BAGHEADER:
                raise ChunkDamage("the first record is not the bag header")
            state.chunks_declared = header.get_uint32("chunk_count")
        except (ChunkDamage, ReaderError) as err:
            state.damage.append(f"bag header at byte {len(MAGIC)}: {err}")
            state.bytes_read = len(MAGIC)
            return
        state.bytes_read = pos
        in_index = False
        while pos < size:
            what = f"record at byte {pos:,}"
            try:
                header, data_pos, data_end = read_record(window, pos)
                op = header.get_uint8("op")
                if op == RecordType.CHUNK:
                    what = f"chunk {state.chunks_read + 1} at byte {pos:,}"
                    if in_index:
                        raise ChunkDamage("a chunk after the index")
                    _keep_chunk(state, _read_chunk(window, header, data_pos, data_end, file_no))
                elif op in (RecordType.IDXDATA, RecordType.CHUNK_INFO):
                    in_index = in_index or op == RecordType.CHUNK_INFO
                    if op == RecordType.CHUNK_INFO:
                        state.indexed_chunks.setdefault(file_no, []).append(header.get_uint64("chunk_pos"))
                elif op == RecordType.CONNECTION:  # the index section: every chunk was written
                    in_index = True
                    conn, topic, msgtype = _connection(header, window.read(data_pos, data_end - data_pos))
                    state.conn_topic.setdefault(conn, (topic, msgtype))
                else:
                    raise ChunkDamage(f"unknown record op {op}")
            except (ChunkDamage, ReaderError, ValueError, OSError, EOFError, struct.error) as err:
                state.damage.append(f"{what}: {err}")
                resume = None if in_index else _resync(window, pos + 1, size, file_no)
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


@dataclass(frozen=True)
class _Chunk:
    block: Block
    rows: np.ndarray
    conns: list[int]
    defined: dict[int, tuple[str, str]]
    size: int  # the whole record's bytes


def _read_chunk(window: FileWindow, header: Header, data_pos: int, data_end: int, file_no: int) -> _Chunk:
    """A chunk record decompressed to exactly its declared size and parsed whole (ChunkDamage if not)."""
    compression, usize = header.get_string("compression"), header.get_uint32("size")
    if usize == 0 and data_end == data_pos:
        raise ChunkDamage("an unfinished chunk (its writer stopped before closing it)")
    raw = decompress_chunk(window.read(data_pos, data_end - data_pos), compression, usize)
    rows, conns, defined = _scan_chunk(raw)
    return _Chunk(Block(file_no, data_pos, data_end - data_pos, compression, usize), rows, conns, defined,
                  data_end - data_pos)


def _keep_chunk(state: ScanState, chunk: _Chunk) -> None:
    for conn, topic_type in chunk.defined.items():
        state.conn_topic.setdefault(conn, topic_type)
    state.blocks.append(chunk.block)
    state.rows.append(chunk.rows)
    state.pending_conns.append(chunk.conns)
    state.chunks_read += 1


def _resync(window: FileWindow, start: int, size: int, file_no: int) -> int | None:
    """The first byte at or after `start` where a whole, intact chunk record begins (its header
    parses, its data decompresses to the declared size and its records parse), or None."""

    def record_at(field_at: int) -> int | None:  # `op=CHUNK` lies in the header of a record just before it
        for record in range(max(start, field_at - 4 - _HEADER_BEFORE_OP), field_at - 3):
            try:
                header, data_pos, data_end = read_record(window, record)
                if header.get_uint8("op") != RecordType.CHUNK or data_pos - 4 <= field_at:
                    continue
                _read_chunk(window, header, data_pos, data_end, file_no)
            except (ChunkDamage, ReaderError, ValueError, OSError, EOFError, struct.error):
                continue
            return record
        return None

    return next_intact(window, start, size, _CHUNK_OP, record_at)
