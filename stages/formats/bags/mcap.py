"""MCAP files (rosbag2's mcap storage, and ROS1-profile MCAP that `mcap convert x.bag` writes):
the strict reader of ROS1-profile files (rosbags refuses them; `mcap` reads them) and salvage
mode's scan.

Salvage reads record by record from the magic: every chunk is decompressed, checked against its
declared size and CRC and parsed whole before any of its messages counts; after a damaged
record the scan resynchronises on the next intact chunk. Channel ids are per file.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from io import BytesIO
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.errors import DamagedError, InputError
from pipeline.recording.rosmsg import normalize_msgtype
from stages.formats.bags.chunks import ChunkDamage, FileWindow, decompress_chunk
from stages.formats.bags.common import SALVAGE_HINT, Block, Contents, ScanState, TopicInfo, next_intact

if TYPE_CHECKING:
    from mcap.data_stream import ReadDataStream

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


# --- strict reading -----------------------------------------------------------------------------


def profile(path: Path) -> str:
    """The header's profile ("ros1" for ROS1-profile MCAP)."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as fh:
            return make_reader(fh).get_header().profile
    except Exception as err:
        raise DamagedError(f"{path}: not a readable MCAP file ({type(err).__name__}: {err}); re-copy it",
                           path) from err


def contents(path: Path) -> Contents:
    """A ROS1-profile MCAP file's topics and times, from its summary section."""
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
        return Contents("ros1", ",".join(sorted(chunk_comp)) or "none", start, end, topics, [])


def messages(path: Path, wanted: set[str], start_ns: int | None, stop_ns: int | None
             ) -> Iterator[tuple[str, int, bytes]]:
    """A ROS1-profile MCAP file's messages of `wanted` topics, in log-time order, within [start, stop)."""
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        mcap_reader = make_reader(fh)
        for _schema, channel, message in mcap_reader.iter_messages(topics=sorted(wanted), start_time=start_ns,
                                                                  end_time=stop_ns):
            yield channel.topic, message.log_time, bytes(message.data)


# --- salvage scan -------------------------------------------------------------------------------


def _record(stream_bytes: bytes | memoryview, op_pos: int, end: int) -> tuple[int, int, int]:
    """opcode, body start, body end of the MCAP record at `op_pos`, bounds-checked against `end`."""
    if op_pos + 9 > end:
        raise ChunkDamage("a record's opcode and length are cut off")
    from mcap.opcode import Opcode

    op, length = struct.unpack_from("<BQ", stream_bytes, op_pos)
    if op_pos + 9 + length > end:
        name = Opcode(op).name.lower().replace("_", " ") if op in iter(Opcode) else f"op 0x{op:02x}"
        raise ChunkDamage(f"a {name} record of {length:,} bytes runs past the end")
    return op, op_pos + 9, op_pos + 9 + length


def _body(body: bytes) -> ReadDataStream:
    from mcap.data_stream import ReadDataStream

    return ReadDataStream(BytesIO(body))


def _scan_chunk(raw: bytes, schemas: dict[int, str], channels: dict[int, tuple[str, int]]
                     ) -> tuple[np.ndarray, list[int]]:
    from mcap.opcode import Opcode
    from mcap.records import Channel, Schema

    rows, conns = [], []
    pos, end = 0, len(raw)
    while pos < end:
        op, start, stop = _record(raw, pos, end)
        if op == Opcode.MESSAGE:
            if stop - start < _MESSAGE_HEADER.size:
                raise ChunkDamage("a message record shorter than its header")
            channel, _seq, log_time, _pub = _MESSAGE_HEADER.unpack_from(raw, start)
            rows.append((log_time, 0, start + _MESSAGE_HEADER.size, stop - start - _MESSAGE_HEADER.size))
            conns.append(channel)
        elif op == Opcode.SCHEMA:
            schema = Schema.read(_body(raw[start:stop]))
            schemas.setdefault(schema.id, schema.name)
        elif op == Opcode.CHANNEL:
            ch = Channel.read(_body(raw[start:stop]))
            channels.setdefault(ch.id, (ch.topic, ch.schema_id))
        pos = stop
    return np.array(rows, np.int64).reshape(-1, 4), conns


def scan(path: Path, file_no: int, state: ScanState) -> bool:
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
        if fh.read(len(MAGIC)) != MAGIC:
            raise InputError(f"{path}: does not start like an MCAP file; nothing to salvage")
        pos = len(MAGIC)
        state.bytes_read += pos
        while pos < size:
            what = f"{path.name}: record at byte {pos:,}"
            try:
                op, start, stop = _record(window.read(pos, min(9, size - pos)), 0, size - pos)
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
                    chunk = Chunk.read(_body(window.read(start, stop - start)))
                    data_pos = start + 40 + len(chunk.compression.encode())
                    if data_pos + len(chunk.data) > stop:
                        raise ChunkDamage("its data runs past the record")
                    raw = decompress_chunk(chunk.data, chunk.compression, chunk.uncompressed_size,
                                           chunk.uncompressed_crc)
                    rows, conns = _scan_chunk(raw, schemas, channels)
                    state.blocks.append(Block(file_no, data_pos, len(chunk.data), chunk.compression,
                                              chunk.uncompressed_size, chunk.uncompressed_crc))
                    state.rows.append(rows)
                    state.pending_conns.append(conns)
                    state.chunks_read += 1
                elif op == Opcode.MESSAGE:  # a message outside any chunk
                    body = window.read(start, stop - start)
                    if len(body) < _MESSAGE_HEADER.size:
                        raise ChunkDamage("a message record shorter than its header")
                    channel, _seq, log_time, _pub = _MESSAGE_HEADER.unpack_from(body, 0)
                    state.blocks.append(Block(file_no, start, stop - start, "", stop - start))
                    state.rows.append(np.array([[log_time, 0, _MESSAGE_HEADER.size,
                                                 stop - start - _MESSAGE_HEADER.size]], np.int64))
                    state.pending_conns.append([channel])
                elif op == Opcode.SCHEMA:
                    schema = Schema.read(_body(window.read(start, stop - start)))
                    schemas.setdefault(schema.id, schema.name)
                elif op == Opcode.CHANNEL:
                    ch = Channel.read(_body(window.read(start, stop - start)))
                    channels.setdefault(ch.id, (ch.topic, ch.schema_id))
                elif op == Opcode.DATA_END:  # the data section is whole; the summary follows (its
                    data_end = True  # schemas and channels name the topics that have no message)
                elif op == Opcode.CHUNK_INDEX:  # message start and end times, then the chunk's offset
                    offset = struct.unpack_from("<Q", window.read(start + 16, 8))[0]
                    state.indexed_chunks.setdefault(file_no, []).append(offset)
            except (ChunkDamage, McapError, ValueError, OSError, EOFError, struct.error, UnicodeDecodeError) as err:
                reason = f"{what}{' (summary section)' if data_end else ''}: {err or type(err).__name__}"
                state.damage.append(reason)
                resume = None if data_end else _resync(window, pos + 1, size, schemas, channels)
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


_CHUNK_OP = b"\x06"
_COMPRESSIONS = ("", "zstd", "lz4")


def _resync(window: FileWindow, start: int, size: int, schemas: dict[int, str],
                 channels: dict[int, tuple[str, int]]) -> int | None:
    """The first byte at or after `start` where a whole, intact chunk record begins (its lengths
    agree, its data decompresses to the declared size and CRC and its records parse), or None."""
    return next_intact(window, start, size, _CHUNK_OP,
                        lambda op_pos: op_pos if _is_chunk(window, op_pos, size, schemas, channels) else None)


def _is_chunk(window: FileWindow, op_pos: int, size: int, schemas: dict[int, str],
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
        if body[32 : 32 + name_len].decode() not in _COMPRESSIONS:
            return False
        (records_len,) = struct.unpack_from("<Q", body, 32 + name_len)
        if records_len != length - 32 - name_len - 8:
            return False
        chunk = Chunk.read(_body(body))
        raw = decompress_chunk(chunk.data, chunk.compression, chunk.uncompressed_size, chunk.uncompressed_crc)
        _scan_chunk(raw, dict(schemas), dict(channels))  # copies: a candidate defines nothing
    except (ChunkDamage, McapError, ValueError, OSError, EOFError, struct.error, UnicodeDecodeError):
        return False
    return True
