"""A rosbag2 sqlite3 database read page by page, without its b-tree: salvage's last resort.

When an interior page of the `messages` table is damaged, SQLite cannot reach the leaf pages
under it, though they may be whole. Here every page of the file is read by the format's rules
(sqlite.org/fileformat2.html): each table-leaf page's cells, each cell's payload gathered from
the page and its overflow chain, and kept only when it decodes as a `messages` record (id as
the rowid, then integer topic_id, integer timestamp, blob data) whose chain is whole (every
page inside the file, no page twice, exactly the declared length). SQLite keeps no checksums:
damage inside a payload's bytes that leaves this structure whole is not seen.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import BinaryIO

TABLE_LEAF = 13
_INT_SIZES = {1: 1, 2: 2, 3: 3, 4: 4, 5: 6, 6: 8}


@dataclass(frozen=True)
class Geometry:
    page_size: int
    usable: int  # page size less the reserved bytes at each page's end
    pages: int


@dataclass(frozen=True)
class MessageCell:
    rowid: int
    topic_id: int
    timestamp: int
    data_size: int
    cell_pos: int  # byte offset of the cell in the file: where `read_message_data` finds it again


def geometry(fh: BinaryIO, file_size: int) -> Geometry | None:
    """The page size and count from the database header (None: no readable header)."""
    fh.seek(0)
    header = fh.read(100)
    if len(header) < 100 or not header.startswith(b"SQLite format 3\x00"):
        return None
    size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if size == 1 else size
    if page_size < 512 or page_size & (page_size - 1):
        return None
    return Geometry(page_size, page_size - header[20], file_size // page_size)


def _varint(buf: bytes, at: int) -> tuple[int, int]:
    value = 0
    for k in range(9):
        if at + k >= len(buf):
            raise ValueError("varint runs past the buffer")
        byte = buf[at + k]
        if k == 8:
            return (value << 8) | byte, at + 9
        value = (value << 7) | (byte & 0x7F)
        if byte < 0x80:
            return value, at + k + 1
    raise ValueError("unreachable")


def _payload(fh: BinaryIO, geo: Geometry, page: bytes, at: int) -> tuple[int, bytes]:
    """(rowid, whole payload) of the table-leaf cell at `at` in `page`; ValueError when damaged."""
    size, at = _varint(page, at)
    rowid, at = _varint(page, at)
    usable = geo.usable
    most, least = usable - 35, (usable - 12) * 32 // 255 - 23
    if size <= most:
        if at + size > usable:
            raise ValueError("cell runs past its page")
        return rowid, page[at : at + size]
    local = least + (size - least) % (usable - 4)
    local = local if local <= most else least
    if at + local + 4 > usable:
        raise ValueError("cell runs past its page")
    parts = [page[at : at + local]]
    have = local
    nxt = int.from_bytes(page[at + local : at + local + 4], "big")
    seen: set[int] = set()
    while have < size:
        if not 2 <= nxt <= geo.pages or nxt in seen:
            raise ValueError("overflow chain leaves the file or loops")
        seen.add(nxt)
        fh.seek((nxt - 1) * geo.page_size)
        overflow = fh.read(geo.page_size)
        take = min(size - have, usable - 4)
        parts.append(overflow[4 : 4 + take])
        have += take
        nxt = int.from_bytes(overflow[:4], "big")
    if nxt != 0:
        raise ValueError("overflow chain longer than the payload")
    return rowid, b"".join(parts)


def _message_record(payload: bytes) -> tuple[int, int, bytes]:
    """(topic_id, timestamp, data) of a `messages` record; ValueError for any other shape."""
    header_size, at = _varint(payload, 0)
    types = []
    while at < header_size:
        t, at = _varint(payload, at)
        types.append(t)
    if len(types) != 4 or types[0] != 0 or at != header_size:
        raise ValueError("not a messages record")
    values = []
    pos = header_size
    for t in types[1:3]:
        if t in (8, 9):
            values.append(t - 8)
            continue
        if t not in _INT_SIZES:
            raise ValueError("topic_id and timestamp must be integers")
        n = _INT_SIZES[t]
        values.append(int.from_bytes(payload[pos : pos + n], "big", signed=True))
        pos += n
    blob = types[3]
    if blob < 12 or blob % 2:
        raise ValueError("data must be a blob")
    if len(payload) - pos != (blob - 12) // 2:
        raise ValueError("record length does not match its header")
    return values[0], values[1], payload[pos:]


def message_cells(fh: BinaryIO, geo: Geometry) -> Iterator[MessageCell]:
    """Every whole `messages` record on any table-leaf page, in page order."""
    for pageno in range(1, geo.pages + 1):
        fh.seek((pageno - 1) * geo.page_size)
        page = fh.read(geo.page_size)
        top = 100 if pageno == 1 else 0
        if len(page) < geo.page_size or page[top] != TABLE_LEAF:
            continue
        cells = int.from_bytes(page[top + 3 : top + 5], "big")
        for k in range(cells):
            ptr = int.from_bytes(page[top + 8 + 2 * k : top + 10 + 2 * k], "big")
            if not top + 8 + 2 * cells <= ptr < geo.usable:
                continue
            try:
                rowid, payload = _payload(fh, geo, page, ptr)
                topic_id, timestamp, data = _message_record(payload)
            except (ValueError, IndexError):
                continue
            yield MessageCell(rowid, topic_id, timestamp, len(data), (pageno - 1) * geo.page_size + ptr)


def read_message_data(fh: BinaryIO, geo: Geometry, cell_pos: int) -> bytes:
    """The data of the `messages` record whose cell `message_cells` found at `cell_pos`."""
    page_start = cell_pos - cell_pos % geo.page_size
    fh.seek(page_start)
    page = fh.read(geo.page_size)
    _rowid, payload = _payload(fh, geo, page, cell_pos - page_start)
    return _message_record(payload)[2]
