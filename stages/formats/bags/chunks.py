"""Bag chunks: bounds-checked file reads and chunk decompression, shared by ROS1 and MCAP.

Every chunk of a ROS1 or MCAP bag is its own compressed stream (768 KiB by default, all
topics mixed). `decompress_chunk` returns exactly the declared number of bytes or raises
`ChunkDamage`. bz2 goes through `indexed_bzip2` when it is installed (the same bytes, its
block CRCs checked; per chunk 1.06x the speed of stdlib `bz2` on mm-quantized Livox chunks,
BENCHMARKS.md), else through stdlib `bz2`; anything `indexed_bzip2` refuses is decoded again by stdlib, so a
damaged chunk gets the same message either way. One difference remains: a chunk made of
several concatenated bz2 streams that together give its declared size is accepted by
`indexed_bzip2` and refused by stdlib (rosbag writes one stream per chunk).
"""

from __future__ import annotations

import bz2
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from io import BytesIO
from typing import BinaryIO, TypeVar

try:  # optional: the faster bz2 decoder (pip install 'mmaud-pipe[fast]')
    import indexed_bzip2  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - exercised where it is not installed
    indexed_bzip2 = None

K = TypeVar("K")


class ChunkDamage(Exception):
    """A damaged record or chunk (salvage mode's scan stops at the first)."""


def fast_bz2_available() -> bool:
    return indexed_bzip2 is not None


class FileWindow:
    """Reads records from a file without ever reading more than is there (`ros1.read_record`
    reads a ROS1 record through it)."""

    def __init__(self, fh: BinaryIO, size: int) -> None:
        self.fh, self.size = fh, size

    def read(self, pos: int, size: int) -> bytes:
        self.fh.seek(pos)
        data = self.fh.read(size)
        if len(data) != size:
            raise ChunkDamage(f"{size:,} bytes at byte {pos:,} are cut off")
        return data


def decompress_chunk(data: bytes, compression: str, size: int, crc: int = 0) -> bytes:
    """A chunk's bytes, never more than its declared size; ChunkDamage unless exactly that."""
    raw = _fast_bz2(data, size) if compression == "bz2" else None
    if raw is None:
        try:
            raw = _inflate(data, compression, size)
        except ChunkDamage:
            raise
        except Exception as err:  # bz2, lz4 and zstd each raise their own types on corrupt data
            raise ChunkDamage(f"it does not decompress ({type(err).__name__}: {err})") from err
    if len(raw) != size:
        raise ChunkDamage(f"it decompresses to {len(raw):,} bytes, its header says {size:,}")
    if crc and zlib.crc32(raw) != crc:
        raise ChunkDamage("its CRC does not match")
    return raw


def _fast_bz2(data: bytes, size: int) -> bytes | None:
    """indexed_bzip2's answer when it decodes exactly `size` bytes; None to let stdlib decide."""
    if indexed_bzip2 is None:
        return None
    source = BytesIO(data)
    try:  # the with-block joins its reader thread (an unclosed file aborts the interpreter at exit)
        with indexed_bzip2.open(source, parallelization=1) as stream:
            raw = stream.read(size + 1)
    except Exception:  # corrupt or cut off: stdlib names the damage
        return None
    finally:  # indexed_bzip2 1.7.0 never drops its reference to the file object: free the bytes it holds
        source.close()
    return raw if len(raw) == size else None


def _inflate(data: bytes, compression: str, size: int) -> bytes:
    if compression in ("none", ""):
        return data
    if compression == "bz2":
        bz = bz2.BZ2Decompressor()
        raw = bz.decompress(data, max_length=size + 1)
        if not bz.eof or bz.unused_data:
            raise ChunkDamage("its bz2 stream is incomplete or followed by other bytes")
        return raw
    if compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]

        lz = lz4.frame.LZ4FrameDecompressor()
        raw = lz.decompress(data, max_length=size + 1)
        if not lz.eof or lz.unused_data:
            raise ChunkDamage("its lz4 frame is incomplete or followed by other bytes")
        return bytes(raw)
    if compression == "zstd":
        import zstandard

        declared = zstandard.frame_content_size(data)
        if declared not in (-1, size):
            raise ChunkDamage(f"its zstd frame declares {declared} bytes, the chunk {size}")
        return bytes(zstandard.ZstdDecompressor().stream_reader(BytesIO(data)).read(size + 1))
    raise ChunkDamage(f"unknown chunk compression {compression!r}")


def load_once(keys: list[K], load: Callable[[K], bytes]) -> Iterator[bytes]:
    """`load(key)` for each key in turn, each loaded at its first use and dropped after its last
    (a chunk decompressed once, however many messages it holds, and not kept longer)."""
    left = Counter(keys)
    cache: dict[K, bytes] = {}
    for key in keys:
        raw = cache.get(key)
        if raw is None:
            raw = cache[key] = load(key)
        yield raw
        left[key] -= 1
        if not left[key]:
            del cache[key]
