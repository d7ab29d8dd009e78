"""Salvage mode: truncated, unindexed and damaged bags give back every frame of every intact
chunk, exactly, and nothing else; strict mode refuses them in one line naming --salvage."""

from __future__ import annotations

import json
import shutil
import subprocess
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from rosbags.rosbag1 import Reader
from rosbags.rosbag1.reader import Header
from typer.testing import CliRunner

from pipeline.config import ExtractParams, OnDamagedBag
from pipeline.errors import DamagedError, InputError
from stages import extract
from stages.cli import app
from stages.formats.bags import open_bag, scan_bag, time_slices
from tests.bagtools import GENUINE_FRAME_WRITER, ros1_to_mcap
from tests.conftest import SYSTEM_PYTHON, needs_rosbag

SALVAGE = ExtractParams(on_damaged_bag=OnDamagedBag.salvage)
FRAMES_PER_CHUNK = 4
CHUNKS = 5
T0_NS = 1_700_000_000_000_001_234

# The genuine ROS1 writer (Debian's python3-rosbag). One chunk per group of frames: the
# chunk threshold is out of reach and `flush()` closes the chunk. With `open` the recorder
# dies (os._exit) in the middle of the last chunk: no index, no connection records at the
# end, and a chunk header whose sizes were never filled in -- what a killed `rosbag record`
# or an interrupted copy of a bag being written leaves.
GENUINE = GENUINE_FRAME_WRITER + textwrap.dedent("""
    import os, sys
    path, comp, chunks, per_chunk, mode = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
    bag = rosbag.Bag(path, "w", compression=comp, chunk_threshold=1 << 30)
    for g in range(chunks):
        for j in range(per_chunk):
            write_frame(bag, g * per_chunk + j)
        if g < chunks - 1 or mode == "close":
            bag.flush()
    if mode == "close":
        bag.close()
    else:
        bag._file.flush()
        os._exit(0)
""")


def _genuine(path: Path, compression: str, mode: str = "close") -> Path:
    subprocess.run([SYSTEM_PYTHON, "-c", GENUINE, str(path), compression, str(CHUNKS), str(FRAMES_PER_CHUNK), mode],
                   check=True)
    return path


def _chunk_ends(bag: Path) -> list[int]:
    """Where each chunk's data ends in an intact bag, in file order (rosbags reads its index)."""
    with Reader(bag) as reader:
        return sorted(reader.chunks[c.pos].datapos + reader.chunks[c.pos].datasize for c in reader.chunk_infos)


def _strict_messages(bag: Path) -> list[tuple[str, int, bytes, int]]:
    """(topic, bag time, raw bytes, end of its chunk) of an intact bag, in the strict reader's order."""
    import heapq

    with Reader(bag) as reader:
        ends = {c.pos: reader.chunks[c.pos].datapos + reader.chunks[c.pos].datasize for c in reader.chunk_infos}
        entries = list(heapq.merge(*[reader.indexes[c.id] for c in reader.connections]))
        messages = list(reader.messages())
    return [(c.topic, t, bytes(raw), ends[e.chunk_pos]) for (c, t, raw), e in zip(messages, entries, strict=True)]


def _salvaged(bag: Path) -> list[tuple[str, int, bytes]]:
    scan = scan_bag(bag)
    with open_bag(bag, scan) as source:
        return [(t, ns, bytes(raw)) for t, ns, raw in source.messages(sorted(source.topics))]


def _cut(src: Path, dst: Path, at: int) -> Path:
    dst.write_bytes(src.read_bytes()[:at])
    return dst


def _mid360_rows(out: Path, name: str) -> list[dict]:
    return pq.read_table(out / f"{name}.parquet", columns=["stamp_ns", "mid360_xyz", "radar_stamp_ns"]).to_pylist()


def _check_frames(out: Path, name: str, frames: int) -> None:
    """The first `frames` frames of the genuine bag, exactly: stamps, points, counts."""
    rows = _mid360_rows(out, name)
    assert [r["stamp_ns"] for r in rows] == [T0_NS + k * 100_000_000 for k in range(frames)]
    for k, row in enumerate(rows):
        np.testing.assert_array_equal(np.asarray(row["mid360_xyz"], np.float32).reshape(-1, 3),
                                      np.array([(k + 0.5, 1.25 * i, -1.5) for i in range(4)], np.float32))
    summary = json.loads((out / f"{name}.summary.json").read_text())
    assert summary["decoded"]["messages"] == {"mid360": frames, "radar": frames, "gt": frames}


@needs_rosbag
@pytest.mark.parametrize("compression", ["none", "bz2", "lz4"])
def test_genuine_bag_cut_anywhere_keeps_exactly_its_complete_chunks(tmp_path, compression):
    bag = _genuine(tmp_path / "whole.bag", compression)
    ends = _chunk_ends(bag)
    assert len(ends) == CHUNKS
    strict = _strict_messages(bag)
    size = bag.stat().st_size
    with bag.open("rb") as fh:  # the bag header says where the index section starts
        fh.seek(13)
        index_pos = Header.read(fh).get_uint64("index_pos")
    assert max(ends) < index_pos < size
    cuts = {"inside chunk 1": ends[0] - 7, "at the end of chunk 2's data": ends[1],
            "inside chunk 3's index records": ends[2] + 30, "inside chunk 4's data": (ends[2] + ends[3]) // 2,
            "inside the index section": index_pos + (size - index_pos) // 2, "one byte short": size - 1}
    for where, at in cuts.items():
        cut = _cut(bag, tmp_path / "cut.bag", at)
        expected = [(t, ns, raw) for t, ns, raw, end in strict if end <= at]
        chunks = sum(end <= at for end in ends)
        assert _salvaged(cut) == expected, where  # the same bytes in the same order, nothing invented
        report = scan_bag(cut).report
        assert report.chunks_read == chunks and report.bytes_total == at and report.bytes_read <= at, where
        assert report.complete == (chunks == CHUNKS), where
        out = tmp_path / f"out-{at}"
        with pytest.raises(DamagedError, match=r"cut\.bag: .*--salvage"):
            extract.run(ExtractParams(), [cut], out, quiet=True)
        assert not list(out.glob("*")), where  # strict mode left nothing
        if chunks == 0:
            with pytest.raises(InputError, match="salvage found no intact message"):
                extract.run(SALVAGE, [cut], out, quiet=True)
            continue
        summary = extract.run(SALVAGE, [cut], out, quiet=True)
        _check_frames(out, "cut", chunks * FRAMES_PER_CHUNK)
        if chunks == CHUNKS:  # decode workers read time slices of the scan: the same messages, the same file
            with open_bag(cut, scan_bag(cut)) as source:
                slices = time_slices(source, 2)
                assert len(slices) == 2 and [m for a, b in slices for m in source.messages(
                    sorted(source.topics), a, b)] == list(source.messages(sorted(source.topics)))
            extract.run(replace(SALVAGE, workers=2), [cut], tmp_path / "two", quiet=True)
            assert (tmp_path / "two" / "cut.parquet").read_bytes() == (out / "cut.parquet").read_bytes()
        (salvaged,) = summary.salvaged["cut"]
        assert salvaged.messages == len(expected) and {t.topic for t in salvaged.topics} == {
            "/livox/lidar", "/radar_enhanced_pcl", "/leica/point/relative"}
        last_lidar = T0_NS + (chunks * FRAMES_PER_CHUNK - 1) * 100_000_000 + 30_000_000
        assert {t.topic: t.end_ns for t in salvaged.topics}["/livox/lidar"] == last_lidar


@needs_rosbag
@pytest.mark.parametrize("compression", ["none", "bz2", "lz4"])
def test_genuine_bag_of_a_killed_recorder_keeps_every_closed_chunk(tmp_path, monkeypatch, compression):
    monkeypatch.chdir(tmp_path)  # default params, not the repository's params.yaml
    bag = _genuine(tmp_path / "killed.bag", compression, mode="open")
    closed = CHUNKS - 1
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["extract", str(bag), str(out), "-q"])
    assert result.exit_code == DamagedError.exit_code
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "killed.bag" in lines[0] and "--salvage" in lines[0]
    assert not out.exists() or not list(out.glob("*.parquet"))
    result = CliRunner().invoke(app, ["extract", str(bag), str(out), "-q", "--salvage"])
    assert result.exit_code == 0, result.output
    assert "salvaged" in result.output and "lost" in result.output and "unfinished chunk" in result.output
    _check_frames(out, "killed", closed * FRAMES_PER_CHUNK)
    (report,) = json.loads((out / "killed.summary.json").read_text())["salvaged"]
    assert report["chunks_read"] == closed and report["chunks_declared"] == 0 and not report["complete"]
    # info --salvage says the same, and --json carries the report
    result = CliRunner().invoke(app, ["info", "--salvage", "--json", str(bag)])
    assert result.exit_code == 0, result.output
    (info,) = json.loads(result.output)
    assert info["messages"] == 3 * closed * FRAMES_PER_CHUNK and info["salvage"]["chunks_read"] == closed
    assert {t["topic"]: t["count"] for t in info["topics"]}["/livox/lidar"] == closed * FRAMES_PER_CHUNK
    plain = CliRunner().invoke(app, ["info", "--salvage", str(bag)])
    assert plain.exit_code == 0 and "salvaged 48 messages from 4 intact chunks" in plain.output
    strict = CliRunner().invoke(app, ["info", str(bag)])
    assert strict.exit_code == DamagedError.exit_code and "--salvage" in strict.output


def test_synth_bags_cut_at_every_chunk_boundary(tiny_bags, tmp_path):
    """rosbags-written ROS1 bags of every compression: cut just before and at each chunk's end."""
    for key in ("ros1-none", "ros1-lz4", "ros1-bz2"):
        (bag,) = [p for p in tiny_bags[key].glob("*.bag") if "_gt" not in p.name]
        strict = _strict_messages(bag)
        for end in _chunk_ends(bag):
            for at in (end - 1, end):
                cut = _cut(bag, tmp_path / "cut.bag", at)
                assert _salvaged(cut) == [(t, ns, raw) for t, ns, raw, e in strict if e <= at], (key, at)


def _mcap_bag(tiny_bags: dict[str, Path], tmp_path: Path, form: str) -> tuple[Path, Path]:
    """(what extract reads, the .mcap file inside it) of the mavic3 flight as a rosbag2 MCAP
    directory or as a ROS1-profile MCAP file (what `mcap convert` writes)."""
    if form == "rosbag2-mcap":
        (bag,) = [p for p in tiny_bags[form].iterdir() if p.is_dir() and "_gt" not in p.name
                  and p.name != "world_truth"]
        (storage,) = bag.glob("*.mcap")
        return bag, storage
    (ros1,) = [p for p in tiny_bags["ros1-none"].glob("*.bag") if "_gt" not in p.name]
    whole = ros1_to_mcap(ros1, tmp_path / "whole.mcap")
    return whole, whole


def _mcap_chunks(path: Path) -> list[tuple[int, int]]:
    """(start, end) of every chunk record of an intact MCAP file, from its summary."""
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    return sorted((c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in summary.chunk_indexes)


@pytest.mark.parametrize("form", ["rosbag2-mcap", "mcap-ros1"])
def test_mcap_cut_at_chunk_boundaries_keeps_exactly_the_complete_chunks(tiny_bags, tmp_path, form):
    bag, storage = _mcap_bag(tiny_bags, tmp_path, form)
    with open_bag(bag) as source:
        strict = list(source.messages(sorted(source.topics)))
    chunks = _mcap_chunks(storage)
    assert len(chunks) >= 2
    data = storage.read_bytes()
    for i, (start, end) in enumerate(chunks):
        for at in ((start + end) // 2, end):
            work = tmp_path / f"cut{at}"
            if bag.is_dir():
                shutil.copytree(bag, work / bag.name)
                target = work / bag.name
                (target / storage.name).write_bytes(data[:at])
            else:
                work.mkdir()
                target = work / "cut.mcap"
                target.write_bytes(data[:at])
            kept = i + (at == end)
            scan = scan_bag(target)
            assert scan.report.chunks_read == kept, (form, at)
            with open_bag(target, scan) as source:
                got = list(source.messages(sorted(source.topics)))
            # every message of the kept chunks, in the strict order, and none other
            in_kept = {m for c in chunks[:kept] for m in _chunk_messages(storage, c)}
            assert got == [m for m in strict if (m[1], m[2]) in in_kept] and len(got) == len(in_kept), (form, at)
            with pytest.raises(DamagedError, match="--salvage"):
                extract.run(ExtractParams(), [target], work / "out", quiet=True)
            if kept:
                summary = extract.run(SALVAGE, [target], work / "out", quiet=True)
                assert summary.run.rows == sum(1 for t, _, _ in got if t == "/livox/lidar")


def _chunk_messages(path: Path, chunk: tuple[int, int]) -> list[tuple[int, bytes]]:
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    with path.open("rb") as fh:
        fh.seek(chunk[0] + 9)
        record = Chunk.read(ReadDataStream(fh))
    return [(r.log_time, bytes(r.data)) for r in breakup_chunk(record) if isinstance(r, Message)]


def test_damaged_chunk_in_an_indexed_bag_is_salvaged_when_reading_fails_midway(tiny_bags, tmp_path):
    """The index is intact, so the bag opens; chunk 2's bz2 data is not, so reading fails midway.
    Salvage mode scans the bag then, skips chunk 2 to the next intact chunk and keeps every other
    chunk's messages exactly, and any worker count gives the same file."""
    (src,) = [p for p in tiny_bags["ros1-bz2"].glob("*.bag") if "_gt" not in p.name]
    folder = tmp_path / "in"
    shutil.copytree(tiny_bags["ros1-bz2"], folder, ignore=shutil.ignore_patterns("manifest.json"))
    bag = folder / src.name
    ends = _chunk_ends(bag)
    data = bytearray(bag.read_bytes())
    data[ends[1] - 100] ^= 0xFF  # inside chunk 2's compressed data
    bag.write_bytes(bytes(data))
    strict = _strict_messages(src)
    with pytest.raises(DamagedError, match="--salvage"):
        extract.run(ExtractParams(), [folder], tmp_path / "strict", quiet=True)
    one = extract.run(SALVAGE, [folder], tmp_path / "one", quiet=True)
    two = extract.run(ExtractParams(on_damaged_bag=OnDamagedBag.salvage, workers=2), [folder], tmp_path / "two",
                      quiet=True)
    name = src.stem
    assert (tmp_path / "one" / f"{name}.parquet").read_bytes() == (tmp_path / "two" / f"{name}.parquet").read_bytes()
    (report,) = one.salvaged[name]
    assert report.chunks_read == len(ends) - 1 and report.chunks_declared == len(ends) and "chunk 2" in report.damage
    (lost,) = report.lost
    assert lost.chunks == 1 and ends[0] < lost.byte_start < ends[1] < lost.byte_end < ends[2] and not report.complete
    kept = [m for m in strict if m[3] != ends[1]]
    assert _salvaged(bag) == [(t, ns, raw) for t, ns, raw, _ in kept]  # exactly, in order, nothing invented
    for gap in lost.topics:  # the kept messages either side of the lost chunk
        assert gap.last_before_ns == max(ns for t, ns, _, end in strict if t == gap.topic and end == ends[0])
        assert gap.first_after_ns == min(ns for t, ns, _, end in strict if t == gap.topic and end == ends[2])
    lidar = [ns for t, ns, _, _ in kept if t == "/livox/lidar"]
    assert one.run.rows == len(lidar) == two.run.rows
    assert {t.topic: t.messages for t in report.topics} == {
        topic: sum(1 for t, *_ in kept if t == topic) for topic in {t for t, *_ in strict}}


def test_intact_bags_give_the_same_bytes_in_salvage_mode_and_a_salvaged_sequence_is_redone_strictly(
        tiny_bags, tmp_path):
    for key in ("ros1-bz2", "rosbag2-mcap"):
        strict = extract.run(ExtractParams(), [tiny_bags[key]], tmp_path / key / "strict", quiet=True)
        salvage = extract.run(SALVAGE, [tiny_bags[key]], tmp_path / key / "salvage", quiet=True)
        assert salvage.salvaged == {} and strict.run == salvage.run
        for f in (tmp_path / key / "strict").iterdir():
            assert f.read_bytes() == (tmp_path / key / "salvage" / f.name).read_bytes(), f.name
    # a salvaged sequence: skipped by a salvage rerun, refused (not silently kept) by a strict one
    folder = tmp_path / "cut"
    shutil.copytree(tiny_bags["ros1-lz4"], folder, ignore=shutil.ignore_patterns("manifest.json"))
    (bag,) = [p for p in folder.glob("*.bag") if "_gt" not in p.name]
    _cut(bag, bag, _chunk_ends(bag)[0] + 40)
    out = tmp_path / "out"
    extract.run(SALVAGE, [folder], out, quiet=True)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    again = extract.run(SALVAGE, [folder], out, quiet=True)
    assert again.skipped_already_done == [bag.stem] and again.salvaged[bag.stem][0].chunks_read == 1
    with pytest.raises(DamagedError, match="--salvage"):
        extract.run(ExtractParams(), [folder], out, quiet=True)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # the earlier output stays as it was


def test_what_salvage_cannot_read_is_a_clean_error(tiny_bags, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    not_a_bag = tmp_path / "x.bag"
    not_a_bag.write_bytes(b"#ROSBAG V1.2\n" + bytes(100))
    with pytest.raises(InputError, match=r"does not start like a ROS1 v2\.0 bag"):
        scan_bag(not_a_bag)
    (bag,) = [p for p in tiny_bags["ros1-none"].glob("*.bag") if "_gt" not in p.name]
    header_cut = _cut(bag, tmp_path / "header.bag", 2000)  # inside the 4 KB bag header
    report = scan_bag(header_cut).report
    assert report.chunks_read == 0 and report.messages == 0 and "bag header" in report.damage
    result = CliRunner().invoke(app, ["extract", str(header_cut), str(tmp_path / "out"), "-q", "--salvage"])
    lines = result.output.strip().splitlines()
    assert result.exit_code == InputError.exit_code and len(lines) == 1 and "no intact message" in lines[0]


def test_a_damaged_index_record_is_refused_strictly_and_salvaged_whole(tiny_bags, tmp_path):
    """A flipped connection id in an index record made the indexed reader drop that chunk's
    messages of the topic silently (found by the salvage mutation suite); now the counts are
    checked against the chunk infos, strict mode refuses, and salvage keeps every message."""
    folder = tmp_path / "in"
    shutil.copytree(tiny_bags["ros1-none"], folder, ignore=shutil.ignore_patterns("manifest.json"))
    (bag,) = [p for p in folder.glob("*.bag") if "_gt" not in p.name]
    strict = _strict_messages(bag)
    data = bytearray(bag.read_bytes())
    at = data.index(b"conn=", max(_chunk_ends(bag))) + 5  # the last chunk's first index record
    data[at : at + 4] = (7).to_bytes(4, "little")
    bag.write_bytes(bytes(data))
    with pytest.raises(DamagedError, match=r"damaged index: topic .* index entries; re-copy it, or rerun with --salv"):
        extract.run(ExtractParams(), [folder], tmp_path / "strict", quiet=True)
    assert _salvaged(bag) == [(t, ns, raw) for t, ns, raw, _ in strict]
    summary = extract.run(SALVAGE, [folder], tmp_path / "out", quiet=True)
    assert summary.salvaged[bag.stem][0].complete and summary.run.rows == sum(t == "/livox/lidar" for t, *_ in strict)


def test_damage_the_strict_reader_trusts_in_an_index_is_read_past_in_salvage_mode(tiny_bags, tmp_path):
    """A topic name flipped in the index section's connection record: the indexed reader
    reports a topic that is not there (a TopicError, not a damaged bag); salvage mode reads
    every bag of the sequence from its records instead and keeps every message."""
    from pipeline.config import DEFAULT_TOPICS
    from pipeline.errors import TopicError

    folder = tmp_path / "in"
    shutil.copytree(tiny_bags["ros1-none"], folder, ignore=shutil.ignore_patterns("manifest.json"))
    (bag,) = [p for p in folder.glob("*.bag") if "_gt" not in p.name]
    strict = _strict_messages(bag)
    data = bytearray(bag.read_bytes())
    at = data.index(b"topic=/livox/lidar", max(_chunk_ends(bag)))
    data[at : at + 18] = b"topic=/livox/lidaX"
    bag.write_bytes(bytes(data))
    params = ExtractParams(topics=dict(DEFAULT_TOPICS))
    with pytest.raises(TopicError, match="/livox/lidar"):
        extract.run(params, [folder], tmp_path / "strict", quiet=True)
    summary = extract.run(replace(params, on_damaged_bag=OnDamagedBag.salvage), [folder], tmp_path / "out",
                          quiet=True)
    reports = summary.salvaged[bag.stem]
    assert len(reports) == 2 and all(r.complete for r in reports)  # both bags read from their records
    assert summary.run.rows == sum(t == "/livox/lidar" for t, *_ in strict)


def _overwrite(src: Path, dst: Path, at: int, length: int) -> Path:
    """A copy of `src` with `length` bytes from `at` overwritten (a bad sector, a partly rewritten file)."""
    data = bytearray(src.read_bytes())
    data[at : at + length] = bytes((7 * k + 0xA5) & 0xFF for k in range(length))
    dst.write_bytes(bytes(data))
    return dst


@needs_rosbag
@pytest.mark.parametrize(("compression", "where"), [("none", "header"), ("bz2", "header"), ("lz4", "header"),
                                                     ("bz2", "data"), ("lz4", "data")])
def test_a_genuine_bag_with_a_chunk_overwritten_in_the_middle_keeps_every_other_chunk(tmp_path, compression, where):
    """Chunk 3 of 5 overwritten (its record header, or bytes of its compressed data): salvage
    resynchronises on chunk 4 and gives back every message of chunks 1, 2, 4 and 5 exactly, in
    order, none invented or doubled, and reports the lost range with the messages either side."""
    bag = _genuine(tmp_path / "whole.bag", compression)
    with Reader(bag) as reader:
        chunk_pos = sorted(c.pos for c in reader.chunk_infos)
        ends = sorted(reader.chunks[c.pos].datapos + reader.chunks[c.pos].datasize for c in reader.chunk_infos)
    strict = _strict_messages(bag)
    at = chunk_pos[2] if where == "header" else (chunk_pos[2] + ends[2]) // 2
    damaged = _overwrite(bag, tmp_path / "damaged.bag", at, 12)
    kept = [(t, ns, raw) for t, ns, raw, end in strict if end != ends[2]]
    assert len(kept) == len(strict) - len(strict) // CHUNKS
    assert _salvaged(damaged) == kept
    report = scan_bag(damaged).report
    (lost,) = report.lost
    assert (lost.byte_start, lost.byte_end, lost.chunks) == (chunk_pos[2], chunk_pos[3], 1)
    assert report.chunks_read == CHUNKS - 1 and not report.complete and "skipped 1 damaged range (" in report.line()
    for gap in lost.topics:
        assert gap.last_before_ns == max(ns for t, ns, _, end in strict if t == gap.topic and end == ends[1])
        assert gap.first_after_ns == min(ns for t, ns, _, end in strict if t == gap.topic and end == ends[3])
    out = tmp_path / "out"
    extract.run(SALVAGE, [damaged], out, quiet=True)
    stamps = [r["stamp_ns"] for r in _mid360_rows(out, "damaged")]
    lost_frames = range(2 * FRAMES_PER_CHUNK, 3 * FRAMES_PER_CHUNK)
    assert stamps == [T0_NS + k * 100_000_000 for k in range(CHUNKS * FRAMES_PER_CHUNK) if k not in lost_frames]


@pytest.mark.parametrize(("form", "where"), [("rosbag2-mcap", "header"), ("mcap-ros1", "header"),
                                             ("mcap-ros1", "data")])
def test_an_mcap_with_a_chunk_overwritten_in_the_middle_keeps_every_other_chunk(tiny_bags, tmp_path, form, where):
    """The middle chunk's record start (opcode, length) or, where chunks are compressed with a CRC
    (mcap's writer), bytes of its data overwritten: every message of every other chunk, exactly.
    (rosbags writes uncompressed chunks without a CRC: damage inside their messages cannot be seen.)"""
    bag, storage = _mcap_bag(tiny_bags, tmp_path, form)
    with open_bag(bag) as source:
        strict = list(source.messages(sorted(source.topics)))
    chunks = _mcap_chunks(storage)
    assert len(chunks) >= 3
    middle = len(chunks) // 2
    start, end = chunks[middle]
    at = start if where == "header" else (start + end) // 2
    work = tmp_path / "damaged"
    if bag.is_dir():
        shutil.copytree(bag, work / bag.name)
        target = work / bag.name
        _overwrite(storage, target / storage.name, at, 16)
    else:
        work.mkdir()
        target = _overwrite(storage, work / "damaged.mcap", at, 16)
    scan = scan_bag(target)
    with open_bag(target, scan) as source:
        got = list(source.messages(sorted(source.topics)))
    lost_messages = set(_chunk_messages(storage, chunks[middle]))
    assert lost_messages and got == [m for m in strict if (m[1], m[2]) not in lost_messages]
    (lost,) = scan.report.lost
    assert (lost.byte_start, lost.byte_end, lost.chunks) == (start, chunks[middle + 1][0], 1)
    assert scan.report.chunks_read == len(chunks) - 1 and not scan.report.complete


# --- rosbag2 sqlite3 ---------------------------------------------------------------------------


def _varint(page: bytes, at: int) -> tuple[int, int]:
    """SQLite's big-endian varint at `at`: its value and the offset after it."""
    value = 0
    for k in range(9):
        byte = page[at + k]
        if k == 8:
            return (value << 8) | byte, at + 9
        value = (value << 7) | (byte & 0x7F)
        if byte < 0x80:
            return value, at + k + 1
    raise AssertionError("unreachable")


def _sqlite_pages(db: Path) -> tuple[int, dict[int, list[int]], dict[int, int]]:
    """Page size; the rowids of every leaf page of `messages`; the rowid owning every overflow
    page. Read from the file's bytes by the format's rules (sqlite.org/fileformat2.html), with
    only the page numbers and kinds taken from SQLite's dbstat table."""
    import apsw

    con = apsw.Connection(str(db), flags=apsw.SQLITE_OPEN_READONLY)
    pages = list(con.execute("SELECT pageno, pagetype FROM dbstat WHERE name = 'messages'"))
    con.close()
    raw = db.read_bytes()
    page_size = int.from_bytes(raw[16:18], "big")
    usable = page_size - raw[20]
    leaves, owner = {}, {}
    for pageno, kind in pages:
        if kind != "leaf":
            continue
        page = raw[(pageno - 1) * page_size: pageno * page_size]
        assert page[0] == 13  # a table leaf
        leaves[pageno] = []
        for k in range(int.from_bytes(page[3:5], "big")):
            at = int.from_bytes(page[8 + 2 * k: 10 + 2 * k], "big")
            size, at = _varint(page, at)
            rowid, at = _varint(page, at)
            leaves[pageno].append(rowid)
            if size <= usable - 35:
                continue
            least = (usable - 12) * 32 // 255 - 23
            local = least + (size - least) % (usable - 4)
            local = local if local <= usable - 35 else least
            nxt = int.from_bytes(page[at + local: at + local + 4], "big")
            while nxt:
                owner[nxt] = rowid
                nxt = int.from_bytes(raw[(nxt - 1) * page_size: (nxt - 1) * page_size + 4], "big")
    return page_size, leaves, owner


def _sqlite_rows(db: Path) -> list[tuple[int, str, int, bytes]]:
    """(rowid, topic, bag time, data) of every message, in the strict reader's order."""
    import sqlite3

    con = sqlite3.connect(db)
    rows = con.execute("SELECT messages.id, topics.name, timestamp, data FROM messages JOIN topics "
                       "ON messages.topic_id = topics.id ORDER BY timestamp, messages.id").fetchall()
    con.close()
    return rows


def _sqlite_copy(tiny_bags, tmp_path: Path) -> tuple[Path, Path]:
    (bag,) = [p for p in tiny_bags["rosbag2-sqlite3"].iterdir() if p.is_dir() and "_gt" not in p.name
              and p.name != "world_truth"]
    copy = tmp_path / "in" / bag.name
    shutil.copytree(bag, copy)
    (db,) = copy.glob("*.db3")
    return copy, db


def test_a_sqlite3_bag_whose_interior_page_is_damaged_gives_back_every_row_from_the_leaf_pages(tiny_bags,
                                                                                              tmp_path):
    """The messages table's root (its one interior page) overwritten: SQLite reaches no row at
    all, every leaf page is whole, so every row comes back, exactly, in order."""
    bag, db = _sqlite_copy(tiny_bags, tmp_path)
    pristine = _sqlite_rows(db)
    page_size, _leaves, _owner = _sqlite_pages(db)
    import apsw

    con = apsw.Connection(str(db), flags=apsw.SQLITE_OPEN_READONLY)
    (interior,) = [p for (p,) in con.execute("SELECT pageno FROM dbstat WHERE name = 'messages' "
                                              "AND pagetype = 'internal'")]
    con.close()
    data = bytearray(db.read_bytes())
    data[(interior - 1) * page_size: interior * page_size] = bytes([0xA5]) * page_size
    db.write_bytes(bytes(data))
    scan = scan_bag(bag)
    with open_bag(bag, scan) as source:
        got = list(source.messages(sorted(source.topics)))
    assert got == [(t, ns, raw) for _rowid, t, ns, raw in pristine]
    report = scan.report
    assert report.lost == [] and not report.complete and report.chunks_read == len(pristine)
    assert f"{len(pristine)} rows the damaged tree no longer reaches read from their leaf pages" in report.damage
    assert "every row recovered" in report.line()


@pytest.mark.parametrize("page_kind", ["leaf", "overflow"])
def test_a_sqlite3_bag_with_a_damaged_page_gives_back_every_row_of_the_intact_pages(tiny_bags, tmp_path,
                                                                                   page_kind):
    bag, db = _sqlite_copy(tiny_bags, tmp_path)
    pristine = _sqlite_rows(db)
    page_size, leaves, owner = _sqlite_pages(db)
    if page_kind == "leaf":
        pageno = sorted(leaves)[len(leaves) // 2]
        lost_ids = set(leaves[pageno])
    else:
        pageno = sorted(owner)[len(owner) // 2]
        lost_ids = {owner[pageno]}
    data = bytearray(db.read_bytes())
    data[(pageno - 1) * page_size: pageno * page_size] = bytes([0xA5]) * page_size
    db.write_bytes(bytes(data))
    with pytest.raises(DamagedError, match=r"--salvage"):
        extract.run(ExtractParams(), [bag.parent], tmp_path / "strict", quiet=True)
    scan = scan_bag(bag)
    with open_bag(bag, scan) as source:
        got = list(source.messages(sorted(source.topics)))
    assert lost_ids and got == [(t, ns, raw) for rowid, t, ns, raw in pristine if rowid not in lost_ids]
    report = scan.report
    assert not report.complete and report.messages == len(pristine) - len(lost_ids)
    assert (report.chunks_read, report.chunks_declared) == (len(pristine) - len(lost_ids), len(pristine))
    (lost,) = report.lost
    assert (lost.rowid_start, lost.rowid_end) == (min(lost_ids), max(lost_ids) + 1)
    assert f"skipped row ids {min(lost_ids)}-{max(lost_ids)}" in report.line()
    summary = extract.run(SALVAGE, [bag.parent], tmp_path / "salvaged", quiet=True)
    (salvaged,) = summary.salvaged.values()
    assert salvaged[0].lost == report.lost


def test_a_damaged_metadata_yaml_does_not_stop_a_readable_sqlite3_database(tiny_bags, tmp_path):
    bag, _db = _sqlite_copy(tiny_bags, tmp_path)
    intact = extract.run(ExtractParams(), [bag.parent], tmp_path / "intact", quiet=True)
    (bag / "metadata.yaml").write_bytes(b"rosbag2_bagfile_information: [\x00 unclosed")
    with pytest.raises(DamagedError, match=r"metadata|yaml|--salvage"):
        extract.run(ExtractParams(), [bag.parent], tmp_path / "strict", quiet=True)
    summary = extract.run(SALVAGE, [bag.parent], tmp_path / "salvaged", quiet=True)
    (reports,) = summary.salvaged.values()
    assert reports[0].complete and "every row is readable" in reports[0].line()
    (name,) = intact.run.sequences
    assert ((tmp_path / "salvaged" / f"{name}.parquet").read_bytes()
            == (tmp_path / "intact" / f"{name}.parquet").read_bytes())
