"""extract on full-density synthetic bags, each figure a ratio measured in this run.

(a) extract vs a typical user's script (genuine ROS1 rosbag + sensor_msgs.point_cloud2.read_points
    into numpy), uncompressed and bz2;
(b) extract vs reading + decompressing the bag's raw chunks (the bound), uncompressed and lz4;
(c) bz2 with --workers 2 vs --workers 1, beside what two processes gain on bare stdlib bz2
    decompression of the same chunks (the machine's own parallel ceiling);
(d) peak RSS of extract on a bag 4x longer;
(e) bz2 (the world's mm-quantized Livox points): the compression ratio, stdlib bz2 and
    indexed_bzip2 decode rates, and extract with one worker vs decompressing the chunks with
    stdlib bz2 and doing nothing else (the stdlib bound);
(f) the Ray executor (a local Ray of 2 CPUs) vs local processes, both 2 workers;
(g) peak RSS of extract over 4 bags vs 1 bag;
(h) the serial share: CPU seconds of extract's driver (planning, scheduling, summaries) against
    its tasks' (decoding, aligning, writing) over 4 bz2 bags with 2 workers, one sequence in
    flight and two, and Amdahl's speed-up from it.

    python -m benchmarks.bench_extract [--seconds 30] [--parts a,b,c,d,e,f,g,h]
"""

from __future__ import annotations

import argparse
import bz2
import functools
import json
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rosbags.rosbag1 import Reader

from benchmarks.common import OUT, best_of, child_peak_rss_mb, full_density_bag, report, sensor_bag
from pipeline.config import Executor, ExtractParams
from stages import extract
from stages.formats.bags import chunks as chunk_codec
from stages.formats.bags.chunks import decompress_chunk, fast_bz2_available

PEER = textwrap.dedent("""
    import sys, time, numpy as np, rosbag
    import sensor_msgs.point_cloud2 as pc2
    start = time.perf_counter()
    frames = {}
    for topic, msg, t in rosbag.Bag(sys.argv[1]).read_messages():
        if msg._type == "sensor_msgs/PointCloud2":
            xyz = np.array(list(pc2.read_points(msg, field_names=("x", "y", "z"))), np.float32)
        elif msg._type.endswith("CustomMsg"):
            xyz = np.array([(p.x, p.y, p.z) for p in msg.points], np.float32)
        else:
            xyz = np.array([(p.x, p.y, p.z) for p in msg.points], np.float32)
        frames.setdefault(topic, []).append(xyz[xyz.any(axis=1)] if len(xyz) else xyz)
    print(time.perf_counter() - start)
""")


def run_extract(bag_dir: Path, workers: int, executor: Executor = Executor.local) -> float:
    out = Path(tempfile.mkdtemp(prefix="bench-extract-", dir=OUT))
    try:
        start = time.perf_counter()
        extract.run(ExtractParams(workers=workers, executor=executor), [bag_dir], out, quiet=True, force=True)
        return time.perf_counter() - start
    finally:
        shutil.rmtree(out)


def chunk_records(bag: Path) -> Iterator[tuple[Any, bytes]]:
    """Every chunk of a ROS1 bag (rosbags' chunk record) with its compressed bytes, read as they come."""
    with Reader(bag) as reader, bag.open("rb") as fh:
        for chunk in reader.chunks.values():
            fh.seek(chunk.datapos)
            yield chunk, fh.read(chunk.datasize)


def raw_chunk_bound(bag: Path) -> float:
    """Read every chunk and decompress it (rosbags' decompressor: stdlib bz2 or lz4), nothing
    else: what any ROS1 reader must pay."""
    start = time.perf_counter()
    for chunk, data in chunk_records(bag):
        chunk.decompressor(data)
    return time.perf_counter() - start


@functools.cache  # parts c and e read the same bag
def raw_chunks(bag: Path) -> list[bytes]:
    return [data for _, data in chunk_records(bag)]


def _decompress_all(chunks: list[bytes]) -> int:
    return sum(len(bz2.decompress(c)) for c in chunks)


def bz2_in_processes(data: list[bytes], processes: int) -> float:
    """Seconds to decompress every chunk with stdlib bz2, the chunks dealt to `processes`
    fresh processes."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(processes) as pool:
        list(pool.map(abs, range(processes)))  # the processes are up before the clock starts
        start = time.perf_counter()
        list(pool.map(_decompress_all, [data[k::processes] for k in range(processes)]))
        return time.perf_counter() - start


def bz2_rates(bag: Path) -> dict:
    """MB/s of decompressed output, chunk by chunk in one thread: stdlib bz2, and the decoder
    extract uses (`decompress_chunk`: indexed_bzip2 when installed)."""
    chunks = raw_chunks(bag)
    sizes = [len(bz2.decompress(c)) for c in chunks]
    stdlib = best_of(lambda: [bz2.decompress(c) for c in chunks])
    ours = best_of(lambda: [decompress_chunk(c, "bz2", n) for c, n in zip(chunks, sizes, strict=True)])
    return {"chunks": len(chunks), "chunk_kib_compressed": round(sum(map(len, chunks)) / len(chunks) / 1024, 1),
            "stdlib_bz2_mb_per_s": round(sum(sizes) / 1e6 / stdlib, 1),
            "decompress_chunk_mb_per_s": round(sum(sizes) / 1e6 / ours, 1),
            "decoder_speedup": round(stdlib / ours, 2)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=30.0, help="flight length of the benchmark bags")
    parser.add_argument("--parts", default="a,b,c,d,e,f,g,h", help="which claims to measure")
    args = parser.parse_args()
    s, parts = args.seconds, set(args.parts.split(","))
    bags = {c: full_density_bag(s, c) for c in ("none", "lz4", "bz2")}
    results: dict = {"flight_seconds": s, "bag_mb": {c: round(sum(p.stat().st_size for p in d.glob("*.bag")) / 1e6, 1)
                                                    for c, d in bags.items()}}
    # (a) the typical user's script, same bag
    for c in ("none", "bz2") if "a" in parts else ():
        peer = float(subprocess.run(["/usr/bin/python3", "-c", PEER, str(sensor_bag(bags[c]))], capture_output=True,
                                    text=True, check=True).stdout.strip())
        ours = best_of(lambda c=c: run_extract(bags[c], 1), repeats=3 if c == "none" else 1)
        results[f"a_{c}"] = {"rosbag_read_points_s": round(peer, 2), "extract_s": round(ours, 2),
                             "speedup": round(peer / ours, 1)}
    # (b) the raw-chunk bound
    for c in ("none", "lz4") if "b" in parts else ():
        bound = best_of(lambda c=c: raw_chunk_bound(sensor_bag(bags[c])))
        ours = best_of(lambda c=c: run_extract(bags[c], 1), repeats=2)
        results[f"b_{c}"] = {"raw_chunks_s": round(bound, 2), "extract_s": round(ours, 2),
                             "overhead_pct": round(100 * (ours / bound - 1), 1)}
    # (c) bz2 in parallel: interleaved pairs, the median pair ratio (robust to a noisy neighbour)
    if "c" in parts:
        compressed = raw_chunks(sensor_bag(bags["bz2"]))  # read once, outside every timing
        results["c_bz2_parallel_ceiling"] = interleaved(lambda: bz2_in_processes(compressed, 1),
                                                        lambda: bz2_in_processes(compressed, 2))
        results["c_bz2_workers"] = interleaved(lambda: run_extract(bags["bz2"], 1), lambda: run_extract(bags["bz2"], 2))
    # (d) memory: 4x longer bag, same code, fresh processes
    if "d" in parts:
        short, long = full_density_bag(s / 2, "none"), full_density_bag(2 * s, "none")
        rss_short, rss_long = extract_peak_rss_mb(short), extract_peak_rss_mb(long)
        results["d_peak_rss"] = {"short_s": s / 2, "long_s": 2 * s, "short_mb": round(rss_short, 1),
                                 "long_mb": round(rss_long, 1), "ratio": round(rss_long / rss_short, 3)}
    # (e) bz2 against the stdlib bound
    if "e" in parts:
        bag = sensor_bag(bags["bz2"])
        raw_bytes = sensor_bag(bags["none"]).stat().st_size
        # interleaved, best of three each: the noise here only ever adds time
        runs = [(raw_chunk_bound(bag), run_extract(bags["bz2"], 1), run_extract_stdlib_bz2(bags["bz2"]))
                for _ in range(3)]
        bound, ours, ours_stdlib = map(min, zip(*runs, strict=True))
        results["e_bz2"] = {"bag_mb": round(bag.stat().st_size / 1e6, 1), "uncompressed_mb": round(raw_bytes / 1e6, 1),
                            "bz2_ratio": round(raw_bytes / bag.stat().st_size, 2), **bz2_rates(bag),
                            "stdlib_bound_s": round(bound, 2), "extract_s": round(ours, 2),
                            "extract_vs_bound": round(ours / bound, 3),
                            "extract_stdlib_decoder_s": round(ours_stdlib, 2),
                            "extract_stdlib_decoder_vs_bound": round(ours_stdlib / bound, 3),
                            "extract_mb_per_core_s": round(bag.stat().st_size / 1e6 / ours, 1),
                            "fast_bz2": fast_bz2_available()}
    # (f) Ray (a local cluster of 2 CPUs, started once, outside the timing) vs local processes
    if "f" in parts:
        import ray

        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
        run_extract(bags["bz2"], 2, Executor.ray)  # warm the workers' imports
        results["f_ray"] = interleaved(lambda: run_extract(bags["bz2"], 2),
                                       lambda: run_extract(bags["bz2"], 2, Executor.ray))
        ray.shutdown()
    # (g) memory over more bags: the same flight under four names (four sequences)
    if "g" in parts:
        one, four = extract_peak_rss_mb(bags["bz2"]), extract_peak_rss_mb(_four_bags(bags["bz2"]))
        results["g_peak_rss_bags"] = {"one_bag_mb": round(one, 1), "four_bags_mb": round(four, 1),
                                      "ratio": round(four / one, 3)}
    if "h" in parts:
        four = _four_bags(bags["bz2"])
        results["h_serial_share"] = [serial_share(four, n) for n in (1, 2)]
    report(results, OUT / "bench_extract.json")


def _four_bags(bag_dir: Path) -> Path:
    """The same flight under four names (four sequences), made once."""
    many = OUT / f"{bag_dir.name}-x4"
    if not many.exists():
        many.mkdir()
        for p in sorted(bag_dir.glob("*.bag")):
            for copy in range(4):
                shutil.copy(p, many / p.name.replace("mavic3", f"mavic3-{copy}"))
    return many


SERIAL_SHARE = textwrap.dedent("""
    import json, resource, sys, time
    from pathlib import Path
    from pipeline.config import ExtractParams
    from stages import extract
    def cpu(who):
        u = resource.getrusage(who)
        return u.ru_utime + u.ru_stime
    driver0, tasks0, wall0 = cpu(resource.RUSAGE_SELF), cpu(resource.RUSAGE_CHILDREN), time.perf_counter()
    summary = extract.run(ExtractParams(workers=2, sequences_in_flight=int(sys.argv[3])), [Path(sys.argv[1])],
                          Path(sys.argv[2]), quiet=True)
    print(json.dumps({**summary.costs(), "rusage_self_s": cpu(resource.RUSAGE_SELF) - driver0,
                      "rusage_children_s": cpu(resource.RUSAGE_CHILDREN) - tasks0,
                      "wall_s": time.perf_counter() - wall0, "torch_loaded": "torch" in sys.modules}))
""")


def serial_share(bag_dir: Path, sequences_in_flight: int = 2) -> dict:
    """extract (2 local workers) in a fresh process: the driver's and the tasks' CPU seconds
    as extract counts them (each task times itself), beside getrusage's view (RUSAGE_SELF: the
    driver; RUSAGE_CHILDREN: the forked workers, once the pool closes), the driver's share
    of all CPU, and Amdahl's speed-up on N cores, 1 / (s + (1 - s) / N), taking the driver's
    work as the serial part."""
    out = Path(tempfile.mkdtemp(dir=OUT))
    try:
        got = json.loads(subprocess.run([sys.executable, "-c", SERIAL_SHARE, str(bag_dir), str(out / "x"),
                                         str(sequences_in_flight)], capture_output=True, text=True,
                                        check=True).stdout.strip().splitlines()[-1])
    finally:
        shutil.rmtree(out, ignore_errors=True)
    if got["torch_loaded"]:
        raise RuntimeError("torch was imported: the workers are forkserver children, not counted here")
    share = got["driver_cpu_s"] / (got["driver_cpu_s"] + got["task_cpu_s"])
    sequences = [p for p in bag_dir.glob("*.bag") if not p.stem.endswith("_gt")]
    return {"sequences": len(sequences), "sequences_in_flight": sequences_in_flight,
            **{k: round(v, 2) for k, v in got.items() if k not in ("torch_loaded", "driver_share")},
            "serial_share": round(share, 4),
            **{f"amdahl_speedup_{n}_cores": round(1 / (share + (1 - share) / n), 1) for n in (16, 64, 256)}}


def run_extract_stdlib_bz2(bag_dir: Path) -> float:
    """`run_extract` with one worker as it runs where indexed_bzip2 is not installed (workers=1
    decodes in this process)."""
    saved, chunk_codec.indexed_bzip2 = chunk_codec.indexed_bzip2, None
    try:
        return run_extract(bag_dir, 1)
    finally:
        chunk_codec.indexed_bzip2 = saved


def extract_peak_rss_mb(bag_dir: Path) -> float:
    """Peak RSS of a fresh process extracting `bag_dir` with one worker (its output removed after)."""
    out = Path(tempfile.mkdtemp(dir=OUT))
    try:
        return child_peak_rss_mb("from pathlib import Path; from pipeline.config import ExtractParams; "
                                 "from stages import extract; "
                                 f"extract.run(ExtractParams(workers=1), [Path({str(bag_dir)!r})], Path({str(out)!r}), "
                                 "quiet=True)")
    finally:
        shutil.rmtree(out, ignore_errors=True)


def interleaved(baseline, candidate, pairs: int = 3) -> dict:
    """Interleaved (baseline, candidate) runs; the median of baseline / candidate over the pairs."""
    runs = [(baseline(), candidate()) for _ in range(pairs)]
    ratios = sorted(a / b for a, b in runs)
    return {"pairs_s": [[round(a, 2), round(b, 2)] for a, b in runs],
            "median_speedup": round(ratios[len(ratios) // 2], 2)}


if __name__ == "__main__":
    main()
