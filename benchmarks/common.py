"""Shared helpers for the benchmarks: bag generation, timing, peak memory of a child process."""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from pipeline.config import BagFormat, Compression, Preset, SynthParams
from stages import synth

OUT = Path(__file__).resolve().parent / "out"


def full_density_bag(duration_s: float, compression: str, fmt: str = "ros1") -> Path:
    """One full-density flight (mavic3) of `duration_s`; cached under benchmarks/out/."""
    directory = OUT / f"full-{fmt}-{compression}-{duration_s:g}s"
    if not (directory / "manifest.json").exists():
        world = synth.world_from_params(SynthParams(preset=Preset.full, duration_s=duration_s))
        synth.run_world(world, directory, fmt=BagFormat(fmt), compression=Compression(compression), workers=1,
                        flights=["mavic3"], quiet=True)
    return directory


def sensor_bag(directory: Path) -> Path:
    return next(p for p in sorted(directory.iterdir()) if p.suffix == ".bag" and not p.stem.endswith("_gt"))


def best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def child_peak_rss_mb(code: str) -> float:
    """Run `code` in a fresh interpreter; its peak RSS (MB) from getrusage."""
    probe = f"{code}\nimport resource, json; print(json.dumps(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1]) / 1024


def report(results: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))


__all__ = ["OUT", "best_of", "child_peak_rss_mb", "full_density_bag", "report", "resource", "sensor_bag"]
