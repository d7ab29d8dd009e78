"""synth stage: write the synthetic MMAUD world as bags, as MMAUD ships them.

Per flight a sensor bag (Mid-360, Avia, radar) and a separate ground-truth bag, plus one
`manifest.json` with flights, drone types, class ids, seeds and every file's sha256. Every
bag is written into a staging directory and moved into place only once all are written, so
a killed or failed run never leaves a flight without its ground-truth bag for `extract`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

from pipeline.config import BagFormat, Compression, SynthParams
from pipeline.errors import ConfigError
from pipeline.recording.rosmsg import Serialization, normalize_msgtype
from pipeline.records import FlightRecord, SynthManifest
from pipeline.schema import CLOUD_MODALITIES, GT_BAG_SUFFIX, SYNTH_MANIFEST
from pipeline.synth.config import MessageTypes, Topics, WorldConfig, preset_config
from pipeline.synth.messages import serialize_frame
from pipeline.synth.world import FlightSim
from stages.executors import run_tasks
from stages.formats.atomic import (
    TMP_PREFIX,
    atomic_path,
    clean_stale_temporaries,
    disk_full_as_error,
    output_lock,
    remove,
    sha256_file,
)
from stages.formats.bags import bag_path, write_bag
from stages.progress import Task, Ticker


def world_from_params(params: SynthParams) -> WorldConfig:
    """The preset, with topics / message types / class ids overridden from params."""
    world = preset_config(params.preset, seed=params.seed, duration_s=params.duration_s)
    if params.topics:
        world = replace(world, topics=Topics(**{**Topics().__dict__, **params.topics}))
    if params.types:
        types = {k: normalize_msgtype(v) for k, v in params.types.items()}
        world = replace(world, types=MessageTypes(**{**MessageTypes().__dict__, **types}))
    if params.class_ids:
        world = replace(world, class_ids={**world.class_ids, **params.class_ids})
    return world


@dataclass(frozen=True)
class FlightJob:
    world: WorldConfig
    index: int
    out_dir: Path
    fmt: BagFormat
    compression: Compression


def _frame_count(world: WorldConfig, index: int) -> int:
    sim = FlightSim(world, index)
    return sum(len(sim.schedule(m)[0]) for m in (*CLOUD_MODALITIES, "gt"))


def write_flight(job: FlightJob, ticker: Ticker) -> FlightRecord:
    """Simulate one flight and write its two bags into `job.out_dir` (the staging directory);
    returns its manifest entry."""
    world = job.world
    sim = FlightSim(world, job.index)
    flight = sim.flight
    serialization: Serialization = "ros1" if job.fmt == BagFormat.ros1 else "cdr"
    files: dict[str, str] = {}
    for stem, modalities in ((flight.name, CLOUD_MODALITIES), (flight.name + GT_BAG_SUFFIX, ("gt",))):
        topics = {getattr(world.topics, m): getattr(world.types, m) for m in modalities}

        def records(modalities: tuple[str, ...] = modalities) -> Iterator[tuple[str, int, bytes]]:
            for frame in sim.messages(modalities):
                msgtype = getattr(world.types, frame.modality)
                yield (getattr(world.topics, frame.modality), frame.receive_ns,
                       serialize_frame(frame, msgtype, serialization))
                ticker.tick()

        final = bag_path(job.out_dir, stem, job.fmt)
        write_bag(final, job.fmt, job.compression, topics, records())  # rosbag2 names its files after `final`
        for path in sorted([final] if final.is_file() else final.rglob("*")):
            if path.is_file():
                files[path.relative_to(job.out_dir).as_posix()] = sha256_file(path)
    ticker.flush()
    return FlightRecord(name=flight.name, drone=flight.drone, class_id=world.class_ids[flight.drone],
                        split=flight.split, duration_s=flight.duration_s, seed=world.seed, flight_index=job.index,
                        files=files)


def run(params: SynthParams, out_dir: Path, *, flights: list[str] | None = None, quiet: bool = False
        ) -> SynthManifest:
    return run_world(world_from_params(params), out_dir, fmt=params.format, compression=params.compression,
                     workers=params.workers, flights=flights, quiet=quiet, preset_name=str(params.preset))


def run_world(world: WorldConfig, out_dir: Path, *, fmt: BagFormat, compression: Compression, workers: int,
              flights: list[str] | None = None, quiet: bool = False, preset_name: str = "custom") -> SynthManifest:
    """Write the flights of `world` (all, or those named by drone or flight name). Holds
    `out_dir` for the whole run: a second run into it is a BusyError."""
    if fmt != BagFormat.ros1 and compression != Compression.none:
        raise ConfigError(f"--compression {compression} applies to ROS1 bags only; "
                          f"use --compression none with --format {fmt}")
    indices = [i for i, f in enumerate(world.flights) if not flights or f.drone in flights or f.name in flights]
    if not indices:
        raise ConfigError(f"--flight matches none of {[f.name for f in world.flights]}")
    with output_lock(out_dir, "synth"), disk_full_as_error(out_dir):
        out_dir.mkdir(parents=True, exist_ok=True)
        clean_stale_temporaries(out_dir)
        staged = out_dir / f"{TMP_PREFIX}synth.{os.getpid()}"
        staged.mkdir()
        try:
            tasks = [Task(world.flights[i].name, _frame_count(world, i),
                          FlightJob(world, i, staged, fmt, compression)) for i in indices]
            entries = run_tasks(write_flight, tasks, workers=workers, description="synth", unit="msg", quiet=quiet)
            manifest = SynthManifest(
                generator="mmaud-pipe synth", preset=preset_name, seed=world.seed, format=str(fmt),
                compression=str(compression), topics=dict(world.topics.__dict__), types=dict(world.types.__dict__),
                class_ids=world.class_ids, flights=entries)
            # Renames only from here (a full disk stopped us earlier, with the old files intact);
            # the manifest goes first and comes back last.
            with atomic_path(out_dir / SYNTH_MANIFEST, lambda: _move_into_place(staged, out_dir)) as tmp:
                tmp.write_bytes(manifest.to_json().encode())
        finally:
            remove(staged)
    return manifest


def _move_into_place(staged: Path, out_dir: Path) -> None:
    remove(out_dir / SYNTH_MANIFEST)
    for path in sorted(staged.iterdir()):  # bag files and rosbag2 directories
        target = out_dir / path.name
        if target.is_dir():
            remove(target)
        os.replace(path, target)
