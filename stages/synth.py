"""synth stage: write the synthetic MMAUD world as bags, as MMAUD ships them.

Per flight a sensor bag (Mid-360, Avia, radar) and a separate ground-truth bag, plus one
`manifest.json` with flights, drone types, class ids, seeds and every file's sha256.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pipeline.errors import ConfigError
from pipeline.rosmsg import normalize_msgtype
from pipeline.synth.config import MessageTypes, Preset, Topics, WorldConfig, preset_config
from pipeline.synth.messages import serialize_frame
from pipeline.synth.world import FlightSim
from stages.io.atomic import atomic_path, clean_stale_temporaries, sha256_file, write_bytes_atomic
from stages.io.bagwrite import BagFormat, Compression, bag_path, write_bag
from stages.progress import Ticker, run_tasks

MANIFEST_NAME = "manifest.json"
GT_SUFFIX = "_gt"
SENSOR_MODALITIES = ("mid360", "avia", "radar")


@dataclass(frozen=True)
class SynthSummary:
    out_dir: Path
    flights: list[dict[str, Any]]

    @property
    def files(self) -> dict[str, str]:
        return {name: digest for f in self.flights for name, digest in f["files"].items()}


def world_from_params(preset: Preset, seed: int, duration_s: float | None,
                      overrides: dict[str, Any] | None) -> WorldConfig:
    """The preset, with topics / message types / class ids from params.yaml's `synth` section."""
    world = preset_config(preset, seed=seed, duration_s=duration_s)
    overrides = overrides or {}
    unknown = set(overrides) - {"topics", "types", "class_ids"}
    if unknown:
        raise ConfigError(f"params synth: unknown keys {sorted(unknown)}; allowed: topics, types, class_ids")
    if "topics" in overrides:
        world = replace(world, topics=Topics(**{**Topics().__dict__, **overrides["topics"]}))
    if "types" in overrides:
        types = {k: normalize_msgtype(v) for k, v in overrides["types"].items()}
        world = replace(world, types=MessageTypes(**{**MessageTypes().__dict__, **types}))
    if "class_ids" in overrides:
        world = replace(world, class_ids={**world.class_ids, **overrides["class_ids"]})
    return world


def _frame_count(world: WorldConfig, index: int) -> int:
    sim = FlightSim(world, index)
    return sum(len(sim.schedule(m)[0]) for m in (*SENSOR_MODALITIES, "gt"))


def write_flight(world: WorldConfig, index: int, out_dir: Path, fmt: BagFormat,
                 compression: Compression, ticker: Ticker) -> dict[str, Any]:
    """Simulate one flight and write its two bags atomically; returns its manifest entry."""
    sim = FlightSim(world, index)
    flight = sim.flight
    serialization = "ros1" if fmt == BagFormat.ros1 else "cdr"
    files: dict[str, str] = {}
    for stem, modalities in ((flight.name, SENSOR_MODALITIES), (flight.name + GT_SUFFIX, ("gt",))):
        topics = {getattr(world.topics, m): getattr(world.types, m) for m in modalities}

        def records(modalities: tuple[str, ...] = modalities):
            for frame in sim.messages(modalities):
                msgtype = getattr(world.types, frame.modality)
                yield (getattr(world.topics, frame.modality), frame.receive_ns,
                       serialize_frame(frame, msgtype, serialization))
                ticker.tick()

        final = bag_path(out_dir, stem, fmt)
        with atomic_path(final) as tmp:
            write_bag(tmp, fmt, compression, topics, records())
        for path in sorted([final] if final.is_file() else final.rglob("*")):
            if path.is_file():
                files[path.relative_to(out_dir).as_posix()] = sha256_file(path)
    ticker.flush()
    return {"name": flight.name, "drone": flight.drone, "class_id": world.class_ids[flight.drone],
            "split": flight.split, "duration_s": flight.duration_s, "seed": world.seed,
            "flight_index": index, "files": files}


def run(out_dir: Path, *, preset: Preset = Preset.demo, seed: int = 0, fmt: BagFormat = BagFormat.ros1,
        compression: Compression = Compression.bz2, workers: int = 2, duration_s: float | None = None,
        flights: list[str] | None = None, overrides: dict[str, Any] | None = None,
        quiet: bool = False) -> SynthSummary:
    world = world_from_params(preset, seed, duration_s, overrides)
    return run_world(world, out_dir, fmt=fmt, compression=compression, workers=workers, flights=flights,
                     quiet=quiet, preset_name=str(preset))


def run_world(world: WorldConfig, out_dir: Path, *, fmt: BagFormat, compression: Compression, workers: int,
              flights: list[str] | None = None, quiet: bool = False, preset_name: str = "custom") -> SynthSummary:
    """Write the flights of `world` (all, or those named by drone or flight name)."""
    if fmt != BagFormat.ros1 and compression != Compression.none:
        raise ConfigError(f"--compression {compression} applies to ROS1 bags only; "
                          f"use --compression none with --format {fmt}")
    seed = world.seed
    indices = [i for i, f in enumerate(world.flights) if not flights or f.drone in flights or f.name in flights]
    if not indices:
        raise ConfigError(f"--flight matches none of {[f.name for f in world.flights]}")
    out_dir.mkdir(parents=True, exist_ok=True)
    clean_stale_temporaries(out_dir)
    jobs = [(world.flights[i].name, _frame_count(world, i), (world, i, out_dir, fmt, compression))
            for i in indices]
    entries = run_tasks(write_flight, jobs, workers=workers, description="synth", unit="msg", quiet=quiet)
    manifest = {
        "generator": "mmaud-pipe synth",
        "preset": preset_name, "seed": seed, "format": str(fmt), "compression": str(compression),
        "topics": world.topics.__dict__, "types": world.types.__dict__, "class_ids": world.class_ids,
        "flights": entries,
    }
    write_bytes_atomic(out_dir / MANIFEST_NAME, (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    return SynthSummary(out_dir, entries)
