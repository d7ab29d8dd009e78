"""Seeded mutation suite over extract: damaged inputs of every form, each case bounded in time.

Every case must end in a valid extraction (possibly of the undamaged part, damage counted)
or a one-line error with a non-zero exit; never a traceback, a hang, or a partial file.
Run in a child with a memory limit (RLIMIT_AS) so unbounded allocation shows up too:

    python -m tests.mutations --cases 300 --seed 0 [--work DIR] [--salvage]

With `--salvage`, extract runs with `--salvage`, and each case also counts the frames
(messages of the damaged sensor bag) in chunks that lie wholly before the first damaged byte
of the original file, against the frames the extraction recovered: fewer recovered than that,
more than the file held, or (after a truncation) a Mid-360 stamp the intact file does not
have, is a failure.
"""

from __future__ import annotations

import argparse
import json
import random
import resource
import shutil
import signal
import struct
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

FORMS = ("ros1-none", "ros1-lz4", "ros1-bz2", "rosbag2-sqlite3", "rosbag2-mcap", "mcap-ros1", "challenge")
CASE_TIMEOUT_S = 30
MEMORY_LIMIT_BYTES = 6 * 1024**3


class CaseTimeout(Exception):
    pass


def _alarm(_signum, _frame):
    raise CaseTimeout()


def chunk_layout(form: str, target: Path) -> list[tuple[int, int, int]]:
    """(record start, record end, messages) of every chunk of an intact target file, read with
    the libraries' own indexed readers (rosbags for ROS1, the MCAP summary), not salvage code."""
    if form.startswith("ros1"):
        from rosbags.rosbag1 import Reader

        with Reader(target) as reader:
            return sorted((c.pos, reader.chunks[c.pos].datapos + reader.chunks[c.pos].datasize,
                           sum(c.connection_counts.values())) for c in reader.chunk_infos)
    if form in ("rosbag2-mcap", "mcap-ros1"):
        from mcap.data_stream import ReadDataStream
        from mcap.reader import make_reader
        from mcap.records import Chunk, Message
        from mcap.stream_reader import breakup_chunk

        layout = []
        with target.open("rb") as fh:
            summary = make_reader(fh).get_summary()
            assert summary is not None
            for c in summary.chunk_indexes:
                fh.seek(c.chunk_start_offset + 9)
                records = breakup_chunk(Chunk.read(ReadDataStream(fh)))
                layout.append((c.chunk_start_offset, c.chunk_start_offset + c.chunk_length,
                               sum(isinstance(r, Message) for r in records)))
        return sorted(layout)
    return []  # sqlite3 and challenge folders: salvage mode does not apply


def _reference_stamps(inputs: dict[str, Path]) -> dict[str, list[int]]:
    """Mid-360 stamps of every intact input, extracted strictly."""
    from pipeline.config import ExtractParams
    from stages import extract
    from stages.formats.extracted import read_extracted

    stamps = {}
    with tempfile.TemporaryDirectory() as tmp:
        for form, path in inputs.items():
            out = Path(tmp) / form
            extract.run(ExtractParams(), [path], out, quiet=True)
            stamps[form] = sorted(s for f in sorted(out.glob("*.parquet"))
                                  for s in read_extracted(f, ["stamp_ns"]).column("stamp_ns").to_pylist())
    return stamps


def build_inputs(root: Path) -> dict[str, Path]:
    """Small valid inputs of every form; key -> directory holding one sequence."""
    from rosbags.rosbag1 import Reader

    from pipeline.config import BagFormat, Compression
    from stages import synth
    from tests.bagtools import ros1_to_mcap
    from tests.conftest import tiny_world

    world = tiny_world(duration_s=2.0)
    out = {}
    for key in FORMS[:5]:
        fmt, comp = ("ros1", key.split("-")[1]) if key.startswith("ros1") else (key, "none")
        out[key] = root / key
        synth.run_world(world, out[key], fmt=BagFormat(fmt), compression=Compression(comp), workers=1,
                        flights=["mavic3"], quiet=True)
        (out[key] / "manifest.json").unlink()
    out["mcap-ros1"] = root / "mcap-ros1"
    out["mcap-ros1"].mkdir()
    for bag in sorted(out["ros1-none"].glob("*.bag")):
        with Reader(bag):
            pass
        ros1_to_mcap(bag, out["mcap-ros1"] / f"{bag.stem}.mcap")
    out["challenge"] = root / "challenge"
    rng = np.random.default_rng(0)
    seq = out["challenge"] / "train" / "seq0001"
    for folder in ("lidar_360", "livox_avia", "radar_enhance_pcl", "ground_truth", "class"):
        (seq / folder).mkdir(parents=True)
    for k in range(6):
        stamp = f"1706255621.{100000 * k + 600:06d}"
        cloud = np.zeros((96, 3))
        cloud[:12] = rng.uniform(-9, 9, (12, 3))
        np.save(seq / "lidar_360" / f"{stamp}.npy", cloud)
        np.save(seq / "livox_avia" / f"{stamp}.npy", np.zeros((48, 3)))
        np.save(seq / "radar_enhance_pcl" / f"{stamp}.npy", rng.uniform(-5, 5, (2, 3)) if k % 2 else np.zeros((0,)))
        np.save(seq / "ground_truth" / f"{stamp}.npy", np.array([1.0, 2.0, 3.0 + k]))
        np.save(seq / "class" / f"{stamp}.npy", np.array([1]))
    return out


def _target(form: str, case_dir: Path, rng: random.Random) -> Path:
    """The file a case damages: the sensor bag (or its storage file), or a challenge .npy."""
    if form == "challenge":
        return rng.choice(sorted(case_dir.rglob("*.npy")))
    files = [p for p in sorted(case_dir.rglob("*")) if p.is_file() and p.suffix in (".bag", ".mcap", ".db3")
             and "_gt" not in p.parts[-1] and "_gt" not in p.parent.name]
    return files[0]


def mutate(path: Path, kind: str, rng: random.Random) -> str:
    data = bytearray(path.read_bytes())
    n = len(data)
    if kind == "truncate":
        cut = rng.randrange(0, n)
        path.write_bytes(bytes(data[:cut]))
        return f"truncate at {cut}/{n}"
    if kind.startswith("flip"):
        region = {"flip_header": (0, min(4200, n)), "flip_middle": (n // 4, 3 * n // 4),
                  "flip_tail": (max(0, n - 4096), n)}[kind]
        count = rng.randint(1, 8)
        for _ in range(count):
            i = rng.randrange(*region)
            data[i] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(data))
        return f"{kind} x{count} in {region}"
    if kind in ("length_zero", "length_huge"):
        i = rng.randrange(0, max(n - 4, 1)) & ~3
        data[i : i + 4] = struct.pack("<I", 0 if kind == "length_zero" else 0xFFFFFFF0)
        path.write_bytes(bytes(data))
        return f"{kind} at {i}"
    raise ValueError(kind)


def rewrite_bag(path: Path, kind: str, rng: random.Random) -> str:
    """Structurally valid ROS1 bags with odd content: duplicated / reordered messages,
    wrong message-definition text, an oversized declared array length."""
    from rosbags.rosbag1 import Reader
    from rosbags.rosbag1 import Writer as Ros1Writer

    with Reader(path) as reader:
        conns = [(c.id, c.topic, c.msgtype, c.msgdef.data, c.digest) for c in reader.connections]
        records = [(c.id, t, bytes(raw)) for c, t, raw in reader.messages()]
    if kind == "duplicate":
        picks = rng.sample(range(len(records)), k=min(5, len(records)))
        records += [records[i] for i in picks]
        records.sort(key=lambda r: r[1])
    elif kind == "reorder":
        i = rng.randrange(0, max(len(records) - 6, 1))
        records[i : i + 6] = reversed(records[i : i + 6])
    elif kind == "oversized_array":
        idx = [i for i, r in enumerate(records) if conns[r[0]][2].endswith("PointCloud2")]
        i = rng.choice(idx)
        cid, t, raw = records[i]
        raw = bytearray(raw)
        # PointCloud2 (ROS1) ends with `uint8[] data` then `bool is_dense`: find the u32 whose
        # value is exactly the number of bytes between it and is_dense, and inflate it.
        pos = len(raw) - 1
        for j in range(0, len(raw) - 5):
            (length,) = struct.unpack_from("<I", raw, j)
            if length and j + 4 + length == pos:
                raw[j : j + 4] = struct.pack("<I", 0x7FFFFFF0)
                break
        records[i] = (cid, t, bytes(raw))
    path.unlink()
    writer = Ros1Writer(path)
    with writer:
        handles = {}
        for cid, topic, msgtype, msgdef, md5 in conns:
            if kind == "wrong_definition" and msgtype.endswith("PointCloud2"):
                msgdef = "int32 nothing_like_a_point_cloud\n"
            handles[cid] = writer.add_connection(topic, msgtype, msgdef=msgdef, md5sum=md5)
        for cid, t, raw in records:
            writer.write(handles[cid], t, raw)
    return kind


BYTE_KINDS = ("truncate", "flip_header", "flip_middle", "flip_tail", "length_zero", "length_huge")
# forms whose chunks carry a checksum (bz2's block CRC, the mcap writer's chunk CRC): damage to a
# message's bytes is seen, so salvage may never yield a frame the intact file does not hold
# (uncompressed ROS1 and rosbags' MCAP chunks, and SQLite pages, have no checksum to see it by)
CHECKSUMMED_FORMS = ("ros1-bz2", "mcap-ros1")
BAG_KINDS = ("duplicate", "reorder", "wrong_definition", "oversized_array")


def _first_change(original: bytes, damaged: bytes) -> int:
    """The first byte offset where `damaged` differs from `original` (a cut is a change)."""
    n = min(len(original), len(damaged))
    a, b = np.frombuffer(original[:n], np.uint8), np.frombuffer(damaged[:n], np.uint8)
    diff = np.nonzero(a != b)[0]
    if len(diff):
        return int(diff[0])
    return n if len(original) != len(damaged) else len(original)


def run_case(inputs: dict[str, Path], work: Path, case: int, seed: int, salvage: bool = False,
             layouts: dict[str, list[tuple[int, int, int]]] | None = None,
             stamps: dict[str, list[int]] | None = None) -> dict:
    from typer.testing import CliRunner

    from stages.cli import app
    from stages.formats.extracted import read_extracted

    rng = random.Random(seed * 1_000_003 + case)
    form = FORMS[case % len(FORMS)]
    kinds = BYTE_KINDS + (BAG_KINDS if form.startswith("ros1") else ())
    kind = rng.choice(kinds)
    case_dir = work / f"case{case:05d}" / form
    shutil.copytree(inputs[form], case_dir)
    target = _target(form, case_dir, rng)
    original = target.read_bytes()
    detail = rewrite_bag(target, kind, rng) if kind in BAG_KINDS else mutate(target, kind, rng)
    layout = (layouts or {}).get(form, [])
    frames: dict[str, int] = {}
    if salvage and layout and kind in BYTE_KINDS:
        first = _first_change(original, target.read_bytes())
        frames = {"frames_total": sum(n for _, _, n in layout),
                  "frames_undamaged": sum(n for _, end, n in layout if end <= first)}
    out = work / f"case{case:05d}" / "out"
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(CASE_TIMEOUT_S)
    start = time.perf_counter()
    try:
        result = CliRunner().invoke(app, ["extract", str(case_dir), str(out), "-q", "--workers", "1",
                                          *(["--salvage"] if salvage else [])])
    except CaseTimeout:
        return {"case": case, "form": form, "kind": kind, "detail": detail, "outcome": "failure", "why": "timeout"}
    finally:
        signal.alarm(0)
    seconds = time.perf_counter() - start
    base = {"case": case, "form": form, "kind": kind, "detail": detail, "seconds": round(seconds, 3), **frames}
    leftovers = [p.name for p in out.iterdir() if p.name.startswith(".")] if out.exists() else []
    if isinstance(result.exception, CaseTimeout):
        return {**base, "outcome": "failure", "why": "timeout"}
    if leftovers:
        return {**base, "outcome": "failure", "why": f"temporary files left: {leftovers}"}
    if result.exit_code == 0:
        try:
            files = sorted(out.glob("*.parquet"))
            rows = sum(read_extracted(f, ["stamp_ns"]).num_rows for f in files)
            summaries = [json.loads(p.read_text()) for p in out.glob("*.summary.json")]
        except Exception as err:
            return {**base, "outcome": "failure", "why": f"output unreadable: {err}"}
        if not files:
            return {**base, "outcome": "failure", "why": "exit 0 without output"}
        damage = sum(sum(s["decoded"].get("bad_messages", {}).values()) + sum(
            v["duplicate_stamps"] + v["out_of_order"] for v in s["alignment"]["streams"].values()) for s in summaries)
        salvaged = any(s.get("salvaged") for s in summaries)
        if frames:
            recovered = sum(s["decoded"]["messages"].get(m, 0) for s in summaries for m in ("mid360", "avia", "radar"))
            base["frames_recovered"] = recovered
            if not frames["frames_undamaged"] <= recovered <= frames["frames_total"]:
                return {**base, "outcome": "failure", "why": f"recovered {recovered} frames, the undamaged chunks "
                                                             f"hold {frames['frames_undamaged']}"}
            if stamps is not None and (kind == "truncate" or form in CHECKSUMMED_FORMS):
                got = [t for f in files for t in read_extracted(f, ["stamp_ns"]).column("stamp_ns").to_pylist()]
                if not set(got) <= set(stamps[form]):
                    return {**base, "outcome": "failure", "why": "a Mid-360 stamp the intact file does not hold"}
                base["checked_not_invented"] = True
        outcome = "salvaged" if salvaged else "partial_recovery" if damage else "extracted"
        return {**base, "outcome": outcome, "rows": rows}
    text = (result.stderr or "") + (result.stdout or "")
    lines = [x for x in text.strip().splitlines() if x.strip()]
    clean = isinstance(result.exception, SystemExit) and len(lines) == 1 and lines[0].startswith("error:")
    partial = [p.name for p in out.glob("*.parquet")] if out.exists() else []
    if not clean:
        why = f"{type(result.exception).__name__}: {result.exception}" if result.exception else ""
        if result.exc_info and not isinstance(result.exception, SystemExit):
            import traceback

            why += " | " + " <- ".join(f"{f.filename.split('/')[-1]}:{f.lineno}" for f in
                                       reversed(traceback.extract_tb(result.exc_info[2])[-4:]))
        why += f" | output: {text[:300]!r}"
        return {**base, "outcome": "failure", "why": why}
    if partial:
        return {**base, "outcome": "failure", "why": f"output written despite the error: {partial}"}
    return {**base, "outcome": "clean_error", "message": lines[0][:200]}


def run_suite(cases: int, seed: int, work: Path, salvage: bool = False) -> dict:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT_BYTES, MEMORY_LIMIT_BYTES))
    inputs = build_inputs(work / "inputs")
    layouts = {form: chunk_layout(form, _target(form, path, random.Random(0))) for form, path in inputs.items()}
    stamps = _reference_stamps(inputs) if salvage else None
    results = []
    for case in range(cases):
        results.append(run_case(inputs, work, case, seed, salvage, layouts, stamps))
        shutil.rmtree(work / f"case{case:05d}", ignore_errors=True)
    counts = Counter(r["outcome"] for r in results)
    by_kind: dict[str, Counter] = {}
    for r in results:
        by_kind.setdefault(f"{r['form']}/{r['kind']}", Counter())[r["outcome"]] += 1
    summary = {"cases": cases, "seed": seed, "salvage": salvage, "counts": dict(counts),
               "failures": [r for r in results if r["outcome"] == "failure"],
               "by_form_and_kind": {k: dict(v) for k, v in sorted(by_kind.items())},
               "max_case_seconds": max((r.get("seconds", 0) for r in results), default=0)}
    if salvage:  # frames in undamaged chunks vs frames recovered (0 for a case that ended in an error)
        frames: dict[str, dict[str, int]] = {}
        for r in results:
            if "frames_undamaged" in r:
                for key in (r["kind"], f"{r['form']}/all", "all"):
                    row = frames.setdefault(key, {"cases": 0, "frames_undamaged": 0, "frames_recovered": 0,
                                                  "cases_short": 0})
                    row["cases"] += 1
                    row["frames_undamaged"] += r["frames_undamaged"]
                    row["frames_recovered"] += r.get("frames_recovered", 0)
                    row["cases_short"] += r.get("frames_recovered", 0) < r["frames_undamaged"]
        summary["frames"] = dict(sorted(frames.items()))
        summary["checked_not_invented"] = {
            "cases": sum(bool(r.get("checked_not_invented")) for r in results),
            "checksummed_cases": sum(bool(r.get("checked_not_invented")) and r["form"] in CHECKSUMMED_FORMS
                                     for r in results)}
    return summary


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--cases", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None, help="write the summary here too")
    parser.add_argument("--salvage", action="store_true",
                        help="extract --salvage, and count frames recovered vs frames in undamaged chunks")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="mutations-"))
    summary = run_suite(args.cases, args.seed, work, args.salvage)
    text = json.dumps(summary, indent=2)
    if args.json:
        args.json.write_text(text + "\n")
    c = summary["counts"]
    print(text)
    line = (f"mutation suite{' (salvage)' if args.salvage else ''}: {summary['cases']} cases, "
            f"{c.get('clean_error', 0)} clean errors, {c.get('partial_recovery', 0)} partial recoveries, "
            f"{c.get('extracted', 0)} extracted, ")
    if args.salvage:
        f = summary["frames"].get("all", {"frames_recovered": 0, "frames_undamaged": 0})
        line += (f"{c.get('salvaged', 0)} salvaged ({f['frames_recovered']} frames recovered, "
                 f"{f['frames_undamaged']} in undamaged chunks), ")
    print(line + f"{c.get('failure', 0)} failures")


if __name__ == "__main__":
    main()
