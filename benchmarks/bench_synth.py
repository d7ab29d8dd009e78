"""Time the synthetic world's LiDAR frame generation: ms per Mid-360 + Avia frame pair.

    cd CHECKOUT && OMP_NUM_THREADS=1 python /path/to/bench_synth.py [--flight NAME] [--frames N] [--repeats R]

It times the code of the checkout it is started in (the working directory goes first on
sys.path), so a before/after is this one script run alternately in a worktree of the base commit
and in the changed one. Prints the pair time and a digest of every frame's arrays: the same
digest means the same frames.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path.cwd()))

import stages  # noqa: F401  first: the stages' portable kernels before numpy loads
from pipeline.config import SynthParams
from pipeline.synth.world import FlightSim
from stages import synth
from stages.params import load_section


def frame_pairs(sim: FlightSim, frames: int) -> tuple[float, float, str]:
    """Wall and CPU seconds making the first `frames` Mid-360 and Avia frames (CPU time is the
    steadier figure on a shared machine), and a digest of their arrays (not timed)."""
    digest = hashlib.sha256()
    wall_s = cpu_s = 0.0
    for modality in ("mid360", "avia"):
        stream = sim.frames(modality)
        for _ in range(frames):
            start, start_cpu = time.perf_counter(), time.process_time()
            frame = next(stream)
            wall_s += time.perf_counter() - start
            cpu_s += time.process_time() - start_cpu
            for array in (frame.xyz, frame.intensity, frame.source, frame.time_offset_ns):
                digest.update(array.tobytes())
    return wall_s, cpu_s, digest.hexdigest()[:16]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flight", default="2023-08-24-12-20-44_m300")
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    section: SynthParams = load_section(None, "synth")
    world = synth.world_from_params(section)
    index = next(i for i, f in enumerate(world.flights) if args.flight in (f.name, f.drone))
    walls, cpus, digests = [], [], set()
    for _ in range(args.repeats):
        sim = FlightSim(world, index)
        wall_s, cpu_s, digest = frame_pairs(sim, args.frames)
        walls.append(wall_s)
        cpus.append(cpu_s)
        digests.add(digest)

    def per_pair_ms(seconds: list[float]) -> float:
        return sorted(seconds)[len(seconds) // 2] / args.frames * 1e3

    print(f"{Path.cwd().name}: {per_pair_ms(walls):.2f} ms wall, {per_pair_ms(cpus):.2f} ms CPU per frame pair "
          f"(median of {args.repeats}, {args.frames} pairs), digest {','.join(sorted(digests))}")


if __name__ == "__main__":
    main()
