"""extract on full-density synthetic bags, each figure a ratio measured in this run.

(a) extract vs a typical user's script (genuine ROS1 rosbag + sensor_msgs.point_cloud2.read_points
    into numpy), uncompressed and bz2;
(b) extract vs reading + decompressing the bag's raw chunks (the bound), uncompressed and lz4;
(c) bz2 with --workers 2 vs --workers 1;
(d) peak RSS of extract on a bag 4x longer.

    python benchmarks/bench_extract.py [--seconds 30]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
import textwrap
import time
from pathlib import Path

from rosbags.rosbag1 import Reader

from benchmarks.common import OUT, best_of, child_peak_rss_mb, full_density_bag, report, sensor_bag
from pipeline.config import ExtractParams
from stages import extract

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


def run_extract(bag_dir: Path, workers: int) -> float:
    out = Path(tempfile.mkdtemp(prefix="bench-extract-", dir=OUT))
    try:
        start = time.perf_counter()
        extract.run(ExtractParams(workers=workers), [bag_dir], out, quiet=True, force=True)
        return time.perf_counter() - start
    finally:
        shutil.rmtree(out)


def raw_chunk_bound(bag: Path) -> float:
    """Read every chunk and decompress it, nothing else: what any ROS1 reader must pay."""
    start = time.perf_counter()
    with Reader(bag) as reader, bag.open("rb") as fh:
        for chunk in reader.chunks.values():
            fh.seek(chunk.datapos)
            chunk.decompressor(fh.read(chunk.datasize))
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=30.0, help="flight length of the benchmark bags")
    args = parser.parse_args()
    s = args.seconds
    bags = {c: full_density_bag(s, c) for c in ("none", "lz4", "bz2")}
    results: dict = {"flight_seconds": s, "bag_mb": {c: round(sum(p.stat().st_size for p in d.glob("*.bag")) / 1e6, 1)
                                                    for c, d in bags.items()}}
    # (a) the typical user's script, same bag
    for c in ("none", "bz2"):
        peer = float(subprocess.run(["/usr/bin/python3", "-c", PEER, str(sensor_bag(bags[c]))], capture_output=True,
                                    text=True, check=True).stdout.strip())
        ours = best_of(lambda c=c: run_extract(bags[c], 1), repeats=3 if c == "none" else 1)
        results[f"a_{c}"] = {"rosbag_read_points_s": round(peer, 2), "extract_s": round(ours, 2),
                             "speedup": round(peer / ours, 1)}
    # (b) the raw-chunk bound
    for c in ("none", "lz4"):
        bound = best_of(lambda c=c: raw_chunk_bound(sensor_bag(bags[c])))
        ours = best_of(lambda c=c: run_extract(bags[c], 1), repeats=2)
        results[f"b_{c}"] = {"raw_chunks_s": round(bound, 2), "extract_s": round(ours, 2),
                             "overhead_pct": round(100 * (ours / bound - 1), 1)}
    # (c) bz2 in parallel: interleaved pairs, the median pair ratio (robust to a noisy neighbour)
    pairs = [(run_extract(bags["bz2"], 1), run_extract(bags["bz2"], 2)) for _ in range(3)]
    ratios = sorted(one / two for one, two in pairs)
    results["c_bz2_workers"] = {"pairs_s": [[round(a, 2), round(b, 2)] for a, b in pairs],
                                "median_speedup": round(ratios[1], 2)}
    # (d) memory: 4x longer bag, same code, fresh processes
    short, long = full_density_bag(s / 2, "none"), full_density_bag(2 * s, "none")
    code = ("from pathlib import Path; import tempfile; from stages import extract; "
            "extract.run(ExtractParams(workers=1), [Path({!r})], Path(tempfile.mkdtemp(dir={!r})), quiet=True)")
    rss_short = child_peak_rss_mb(code.format(str(short), str(OUT)))
    rss_long = child_peak_rss_mb(code.format(str(long), str(OUT)))
    results["d_peak_rss"] = {"short_s": s / 2, "long_s": 2 * s, "short_mb": round(rss_short, 1),
                             "long_mb": round(rss_long, 1), "ratio": round(rss_long / rss_short, 3)}
    report(results, OUT / "bench_extract.json")


if __name__ == "__main__":
    main()
