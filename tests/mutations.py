"""Seeded mutation suite over extract: damaged inputs of every form, each case bounded in time.

Every case must end in a valid extraction (possibly of the undamaged part, damage counted)
or a one-line error with a non-zero exit; never a traceback, a hang, or a partial file.
Run in a child with a memory limit (RLIMIT_AS) so unbounded allocation shows up too:

    python -m tests.mutations --cases 300 --seed 0 [--work DIR]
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
BAG_KINDS = ("duplicate", "reorder", "wrong_definition", "oversized_array")


def run_case(inputs: dict[str, Path], work: Path, case: int, seed: int) -> dict:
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
    detail = rewrite_bag(target, kind, rng) if kind in BAG_KINDS else mutate(target, kind, rng)
    out = work / f"case{case:05d}" / "out"
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(CASE_TIMEOUT_S)
    start = time.perf_counter()
    try:
        result = CliRunner().invoke(app, ["extract", str(case_dir), str(out), "-q", "--workers", "1"])
    except CaseTimeout:
        return {"case": case, "form": form, "kind": kind, "detail": detail, "outcome": "failure", "why": "timeout"}
    finally:
        signal.alarm(0)
    seconds = time.perf_counter() - start
    base = {"case": case, "form": form, "kind": kind, "detail": detail, "seconds": round(seconds, 3)}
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
        damage = sum(sum(s.get("bad_messages_skipped", {}).values()) + sum(
            v["duplicate_stamps"] + v["out_of_order"] for v in s["streams"].values()) for s in summaries)
        return {**base, "outcome": "partial_recovery" if damage else "extracted", "rows": rows}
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


def run_suite(cases: int, seed: int, work: Path) -> dict:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT_BYTES, MEMORY_LIMIT_BYTES))
    inputs = build_inputs(work / "inputs")
    results = []
    for case in range(cases):
        results.append(run_case(inputs, work, case, seed))
        shutil.rmtree(work / f"case{case:05d}", ignore_errors=True)
    counts = Counter(r["outcome"] for r in results)
    by_kind: dict[str, Counter] = {}
    for r in results:
        by_kind.setdefault(f"{r['form']}/{r['kind']}", Counter())[r["outcome"]] += 1
    return {"cases": cases, "seed": seed, "counts": dict(counts),
            "failures": [r for r in results if r["outcome"] == "failure"],
            "by_form_and_kind": {k: dict(v) for k, v in sorted(by_kind.items())},
            "max_case_seconds": max((r.get("seconds", 0) for r in results), default=0)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--cases", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--json", type=Path, default=None, help="write the summary here too")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="mutations-"))
    summary = run_suite(args.cases, args.seed, work)
    text = json.dumps(summary, indent=2)
    if args.json:
        args.json.write_text(text + "\n")
    c = summary["counts"]
    print(text)
    print(f"mutation suite: {summary['cases']} cases, {c.get('clean_error', 0)} clean errors, "
          f"{c.get('partial_recovery', 0)} partial recoveries, {c.get('extracted', 0)} extracted, "
          f"{c.get('failure', 0)} failures")


if __name__ == "__main__":
    main()
