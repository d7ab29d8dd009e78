"""rosbag2 sqlite3 databases (strict reading goes through rosbags): salvage mode's scan, and
the database read page by page.

The scan keeps every row of `messages` that SQLite can still read, in id order. When an
interior page of the table is damaged, SQLite cannot reach the leaf pages under it, though they
may be whole: salvage's last resort reads every page of the file by the format's rules
(sqlite.org/fileformat2.html): each table-leaf page's cells, each cell's payload gathered from
the page and its overflow chain, and kept only when it decodes as a `messages` record (id as
the rowid, then integer topic_id, integer timestamp, blob data) whose chain is whole (every
page inside the file, no page twice, exactly the declared length). SQLite keeps no checksums:
damage inside a payload's bytes that leaves this structure whole is not seen.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import ExitStack, closing
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from pipeline.recording.rosmsg import normalize_msgtype
from stages.formats.bags.common import Block, ScanState

SQLITE_ROWS = "sqlite3-rows"  # a Block holding one database's readable rows (`offset`: the row id)
SQLITE_CELLS = "sqlite3-cells"  # rows read from leaf pages the tree no longer reaches (`offset`: the cell's byte)
SQLITE_MESSAGES = "SELECT id, topic_id, timestamp, data FROM messages"


def _connect(path: Path) -> sqlite3.Connection:
    return sqlite3.connect(f"file:{path}?mode=ro", uri=True)


def _first_row(con: sqlite3.Connection, sql: str, args: tuple[int, ...] = ()) -> tuple | sqlite3.Error | None:
    """The first row of `sql`, None when there is none, the error when SQLite cannot read it."""
    try:
        return con.execute(sql, args).fetchone()
    except sqlite3.DatabaseError as err:
        return err


def scan(path: Path, file_no: int, state: ScanState) -> bool:
    """Every row of `messages` that SQLite can still read, in id order: a cursor over the table
    until it hits a damaged page, then ids probed one at a time (each lookup walks the b-tree
    from its root) until one reads, and the cursor resumes there. A row counts only once its
    whole payload (overflow pages included) was read. Where the cursor failed, the file is then
    read page by page (`message_cells`) for the rows on whole leaf pages that the damaged tree no
    longer reaches. True when every row was readable."""
    state.bytes_total += path.stat().st_size
    con = _connect(path)
    try:
        topics = con.execute("SELECT id, name, type FROM topics").fetchall()
    except sqlite3.DatabaseError as err:
        state.damage.append(f"{path.name}: the topics table is unreadable ({err}); no message can be attributed")
        con.close()
        return False
    for topic_id, name, msgtype in topics:
        state.conn_topic[(file_no << 32) | topic_id] = (name, normalize_msgtype(msgtype))
    last = _first_row(con, "SELECT max(id) FROM messages")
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
    cells: dict[int, MessageCell] | None = None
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
                got = _first_row(con, f"{SQLITE_MESSAGES} WHERE id = ?", (next_id,))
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


def _leaf_cells(path: Path) -> dict[int, MessageCell]:
    """Every whole `messages` record on the file's leaf pages by row id; a row id found twice
    (a stale copy) is dropped rather than guessed at."""
    with path.open("rb") as fh:
        geo = geometry(fh, path.stat().st_size)
        if geo is None:
            return {}
        found: dict[int, MessageCell] = {}
        twice: set[int] = set()
        for cell in message_cells(fh, geo):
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


def scanned_data(files: tuple[Path, ...], blocks: tuple[Block, ...], block_of: np.ndarray, offset: np.ndarray
                 ) -> Iterator[bytes]:
    """The data of each scanned row (`block_of`, `offset`: per row, its block and that block's
    `offset`), each read again: by id through SQLite, or from its leaf page where the scan found
    it only there (the scan kept only where they are)."""
    with ExitStack() as stack:
        cons: dict[int, sqlite3.Connection] = {}
        pages: dict[int, tuple[BinaryIO, Geometry]] = {}
        for b in sorted(set(block_of.tolist())):
            path = files[blocks[b].file]
            if blocks[b].compression == SQLITE_ROWS:
                cons[b] = stack.enter_context(closing(_connect(path)))
            else:
                fh = stack.enter_context(path.open("rb"))
                geo = geometry(fh, path.stat().st_size)
                assert geo is not None  # the scan read these pages
                pages[b] = (fh, geo)
        for b, at in zip(block_of.tolist(), offset.tolist(), strict=True):
            if b in cons:
                (data,) = cons[b].execute("SELECT data FROM messages WHERE id = ?", (at,)).fetchone()
            else:
                data = read_message_data(*pages[b], at)
            yield bytes(data)


# --- page by page -----------------------------------------------------------------------------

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
