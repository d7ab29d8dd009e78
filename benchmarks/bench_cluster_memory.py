"""cluster's peak memory against the number of sequences: 2 vs 8 (4x) sequences of the same
length, each run in a fresh process (workers=1, so every sequence passes through the one
process measured). Flat means the stage holds one sequence's points at a time.

    python -m benchmarks.bench_cluster_memory [--seconds 20]
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

from benchmarks.common import OUT, child_peak_rss_mb, report
from pipeline.config import BagFormat, Compression, ExtractParams, Preset
from pipeline.synth.config import preset_config
from stages import extract, synth

DRONES = ("mavic3", "m300", "mavic2", "phantom4")


def extracted_sequences(count: int, seconds: float) -> Path:
    """`count` demo-density flights of `seconds` each, extracted; cached under benchmarks/out/."""
    out = OUT / f"memory-{count}x{seconds:g}s"
    if (out / "extracted" / "extract_summary.json").exists():
        return out / "extracted"
    base = preset_config(Preset.demo, seed=0, duration_s=seconds)
    near = min(f.distance_m for f in base.flights)  # every set, even of 2, needs a training flight with drone tracklets
    template = [f for f in base.flights if f.distance_m == near]
    flights = tuple(replace(template[i % len(template)], name=f"2023-08-24-{10 + i:02d}-00-00_{DRONES[i % 4]}",
                            drone=DRONES[i % 4], split="test" if DRONES[i % 4] == "m300" else "train",
                            start_ns=template[0].start_ns + i * 3_600_000_000_000) for i in range(count))
    world = replace(base, flights=flights)
    synth.run_world(world, out / "bags", fmt=BagFormat.ros1, compression=Compression.none, workers=2, quiet=True)
    extract.run(ExtractParams(workers=2), [out / "bags"], out / "extracted", quiet=True)
    return out / "extracted"


def cluster_peak_rss_mb(extracted: Path) -> float:
    shards = Path(tempfile.mkdtemp(dir=OUT)) / "shards"
    code = ("from pathlib import Path; from pipeline.config import ClusterParams, ClusterFilterParams; "
            "from stages import cluster; "
            f"cluster.run(ClusterParams(workers=1, filter=ClusterFilterParams(epochs=5)), Path({str(extracted)!r}), "
            f"Path({str(shards)!r}), quiet=True)")
    return child_peak_rss_mb(code)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    few, many = extracted_sequences(2, args.seconds), extracted_sequences(8, args.seconds)
    rss_few, rss_many = cluster_peak_rss_mb(few), cluster_peak_rss_mb(many)
    report({"sequence_seconds": args.seconds, "peak_rss_mb_2_sequences": round(rss_few, 1),
            "peak_rss_mb_8_sequences": round(rss_many, 1), "ratio_8_vs_2": round(rss_many / rss_few, 3),
            "target_ratio": 1.2}, OUT / "bench_cluster_memory.json")


if __name__ == "__main__":
    main()
