"""The bag chunk decoder (stages/formats/bags/chunks.py): indexed_bzip2 and stdlib bz2 give the same
bytes and the same damage messages, and decoding keeps nothing of its input alive."""

from __future__ import annotations

import bz2
import gc
import tracemalloc

import numpy as np
import pytest

from stages.formats.bags import chunks
from stages.formats.bags.chunks import ChunkDamage, decompress_chunk

needs_fast = pytest.mark.skipif(not chunks.fast_bz2_available(), reason="indexed_bzip2 not installed")


def mm_cloud_chunk(seed: int, points: int = 40_000) -> bytes:
    """Bytes shaped like a Livox chunk: float32 x/y/z in whole millimetres, integer reflectivity."""
    rng = np.random.default_rng(seed)
    xyz = np.round(rng.normal(0, 20, (points, 3)), 3).astype(np.float32)
    reflectivity = rng.integers(0, 256, (points, 1)).astype(np.float32)
    return np.hstack([xyz, reflectivity]).tobytes()


def decode_both(data: bytes, size: int) -> tuple[bytes | str, bytes | str]:
    def one() -> bytes | str:
        try:
            return decompress_chunk(data, "bz2", size)
        except ChunkDamage as err:
            return f"ChunkDamage: {err}"

    fast = one()
    saved, chunks.indexed_bzip2 = chunks.indexed_bzip2, None
    try:
        return fast, one()
    finally:
        chunks.indexed_bzip2 = saved


@needs_fast
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_fast_decoder_gives_stdlibs_bytes_and_stdlibs_damage_messages(seed):
    raw = mm_cloud_chunk(seed)
    packed = bz2.compress(raw)
    fast, stdlib = decode_both(packed, len(raw))
    assert fast == stdlib == raw
    flipped = bytearray(packed)
    flipped[len(packed) // 2] ^= 0xFF
    cases = {"cut": (packed[: len(packed) // 2], len(raw)), "flipped": (bytes(flipped), len(raw)),
             "declared too long": (packed, len(raw) + 1), "declared too short": (packed, len(raw) - 1)}
    for name, (data, size) in cases.items():
        fast, stdlib = decode_both(data, size)
        assert isinstance(fast, str) and fast == stdlib, name


def test_decoding_keeps_nothing_of_its_input_alive():
    """indexed_bzip2 1.7.0 holds on to the file object it reads from; a bag's worth of chunks
    must not stay in memory (found by the 4-bag RSS benchmark)."""
    raw = mm_cloud_chunk(3, points=20_000)
    packed = bz2.compress(raw)
    gc.collect()
    tracemalloc.start()
    try:
        for _ in range(20):
            decompress_chunk(bytes(bytearray(packed)), "bz2", len(raw))  # a fresh input object each time
        gc.collect()
        retained, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert retained < 2 * len(packed), f"{retained:,} bytes retained after 20 chunks of {len(packed):,}"
