"""synth stage: write the synthetic MMAUD world as MMAUD ships it.

Per flight a sensor bag (Mid-360, Avia, radar) and a separate ground-truth bag, or (format
`challenge`) a UG2+ challenge sequence folder of .npy frames; one `manifest.json` with flights,
drone types, class ids, seeds and every file's sha256; and, in the truth directory, the world's
exact truth at every Mid-360 frame (for scoring only). Everything is written into staging
directories and moved into place only once all is written, so a killed or failed run never
leaves a flight without its ground truth for `extract`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from pipeline.config import BagFormat, Compression, SynthFormat, SynthParams
from pipeline.errors import ConfigError
from pipeline.recording.rosmsg import Serialization, normalize_msgtype
from pipeline.records import FlightRecord, SynthManifest
from pipeline.schema import CLOUD_MODALITIES, GT_BAG_SUFFIX, SYNTH_MANIFEST
from pipeline.synth.config import (
    DRONE_TYPES,
    REAL_V1_DYNAMICS,
    MessageTypes,
    SceneConfig,
    Topics,
    WorldConfig,
    preset_config,
)
from pipeline.synth.messages import serialize_frame
from pipeline.synth.stats import whole_flight_statistics
from pipeline.synth.world import FlightSim, Source
from stages.executors import run_tasks
from stages.formats import challenge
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
from stages.formats.world_truth import truth_file, write_world_truth
from stages.progress import Task, Ticker

TRUTH_DIR = "world_truth"  # the truth directory's default place, inside the output


def world_from_params(params: SynthParams) -> WorldConfig:
    """The preset, with topics / message types / class ids overridden from params."""
    world = preset_config(params.preset, seed=params.seed, duration_s=params.duration_s,
                          short_draws=params.short_draws)
    if params.topics:
        world = replace(world, topics=Topics(**{**Topics().__dict__, **params.topics}))
    if params.types:
        types = {k: normalize_msgtype(v) for k, v in params.types.items()}
        world = replace(world, types=MessageTypes(**{**MessageTypes().__dict__, **types}))
    if params.class_ids:
        world = replace(world, class_ids={**world.class_ids, **params.class_ids})
    return world


def dynamics_report(params: SynthParams, flights_per_type: int = 5) -> list[str]:
    """Whole synthetic rooftop flights of every type beside MMAUD's real V1 figures (MMAUD.md),
    computed the same way (10 Hz truth, 5-sample moving average, central differences)."""
    names = [f.name for f in fields(next(iter(REAL_V1_DYNAMICS.values())))]
    lines = [f"Whole rooftop flights ({flights_per_type} per type, seed {params.seed}) beside one real V1 "
             "flight per type (MMAUD.md); speed m/s, acceleration m/s^2, range and height m, hover share:",
             "| type | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for drone in DRONE_TYPES:
        ours = whole_flight_statistics(DRONE_TYPES[drone].dynamics, SceneConfig().ground_z_m, params.seed,
                                       flights_per_type)
        real = REAL_V1_DYNAMICS[drone]
        lines.append(f"| {drone} world | " + " | ".join(f"{getattr(ours, n):.2f}" for n in names) + " |")
        lines.append(f"| {drone} real | " + " | ".join(f"{getattr(real, n):.2f}" for n in names) + " |")
    return lines


SEEN_MIN_POINTS = 3  # a LiDAR "sees" the drone on a frame with at least this many returns on it


@dataclass(frozen=True)
class VisibilityJob:
    world: WorldConfig
    index: int


def _drone_points_per_frame(job: VisibilityJob, ticker: Ticker) -> dict[str, np.ndarray]:
    """Per LiDAR, the returns on the drone in each frame, by the world's own per-row source codes."""
    sim = FlightSim(job.world, job.index)
    counts = {}
    for modality in ("mid360", "avia"):
        per_frame = []
        for frame in sim.frames(modality):
            per_frame.append(int((frame.source == Source.drone).sum()))
            ticker.tick()
        counts[modality] = np.asarray(per_frame)
    ticker.flush()
    return counts


def visibility_report(params: SynthParams, split: str = "test", quiet: bool = False) -> list[str]:
    """Per flight of `split`, the share of frames on which each LiDAR puts at least
    `SEEN_MIN_POINTS` returns on the drone, and pooled over them: what the world lets a method
    see (the world's statistic, not a method's)."""
    world = world_from_params(params)
    indices = [i for i, f in enumerate(world.flights) if f.split == split]
    tasks = [Task(world.flights[i].name, sum(len(FlightSim(world, i).schedule(m)[0]) for m in ("mid360", "avia")),
                  VisibilityJob(world, i)) for i in indices]
    counts = run_tasks(_drone_points_per_frame, tasks, workers=params.workers, description="visibility",
                       unit="frame", quiet=quiet)
    lines = [f"LiDAR frames with >= {SEEN_MIN_POINTS} returns on the drone, {split} flights "
             f"(Mid-360 {world.lidar.mid360_rows} rows, Avia {world.lidar.avia_rows}; either: the Mid-360 frame or "
             "the Avia frame nearest it):",
             "| flight | Mid-360 | Avia | either | Mid-360 points on the drone, median where seen |",
             "|---|---:|---:|---:|---:|"]
    pooled: dict[str, list[np.ndarray]] = {"mid360": [], "avia": [], "either": []}
    for index, count in zip(indices, counts, strict=True):
        sim = FlightSim(world, index)
        seen = {"mid360": count["mid360"] >= SEEN_MIN_POINTS, "avia": count["avia"] >= SEEN_MIN_POINTS}
        nearest = _nearest(sim.schedule("avia")[0], sim.schedule("mid360")[0])
        seen["either"] = seen["mid360"] | seen["avia"][nearest]
        for key in pooled:
            pooled[key].append(seen[key])
        on_drone = count["mid360"][seen["mid360"]]
        median = f"{np.median(on_drone):.0f}" if len(on_drone) else "-"
        lines.append(f"| {world.flights[index].name} | {seen['mid360'].mean():.2f} | {seen['avia'].mean():.2f} | "
                     f"{seen['either'].mean():.2f} | {median} |")
    if indices:
        share = {k: np.concatenate(v).mean() for k, v in pooled.items()}
        lines.append(f"| **pooled** | **{share['mid360']:.2f}** | **{share['avia']:.2f}** | "
                     f"**{share['either']:.2f}** | |")
    return lines


def _nearest(times_s: np.ndarray, at_s: np.ndarray) -> np.ndarray:
    """Index of the element of sorted `times_s` nearest each of `at_s`."""
    right = np.clip(np.searchsorted(times_s, at_s), 1, len(times_s) - 1)
    return right - (np.abs(times_s[right - 1] - at_s) <= np.abs(times_s[right] - at_s))


@dataclass(frozen=True)
class FlightJob:
    world: WorldConfig
    index: int
    out_dir: Path
    truth_dir: Path
    fmt: SynthFormat
    compression: Compression


def _frame_count(world: WorldConfig, index: int) -> int:
    sim = FlightSim(world, index)
    return sum(len(sim.schedule(m)[0]) for m in (*CLOUD_MODALITIES, "gt"))


def write_flight(job: FlightJob, ticker: Ticker) -> FlightRecord:
    """Simulate one flight and write it into `job.out_dir` (a staging directory), and its world
    truth into `job.truth_dir`; returns its manifest entry."""
    world = job.world
    sim = FlightSim(world, job.index)
    flight = sim.flight
    if job.fmt == SynthFormat.challenge:
        files = _write_challenge(sim, job.out_dir, ticker)
    else:
        files = _write_bags(sim, job.out_dir, BagFormat(job.fmt.value), job.compression, ticker)
    stamps = sim.schedule("mid360")[1]
    if job.fmt == SynthFormat.challenge:
        stamps = challenge.microseconds(stamps)  # as the file names keep them
    position, velocity = sim.truth_at(stamps)
    write_world_truth(truth_file(job.truth_dir, flight.name), flight.name, world.seed, stamps, position, velocity)
    ticker.flush()
    return FlightRecord(name=flight.name, drone=flight.drone, class_id=world.class_ids.get(flight.drone, -1),
                        split=flight.split, duration_s=flight.duration_s, seed=world.seed, flight_index=job.index,
                        files=files, truth_sha256=sha256_file(truth_file(job.truth_dir, flight.name)))


def _write_bags(sim: FlightSim, out_dir: Path, fmt: BagFormat, compression: Compression, ticker: Ticker
                ) -> dict[str, str]:
    """The flight's sensor bag and its ground-truth bag; relative path -> sha256."""
    world, flight = sim.world, sim.flight
    serialization: Serialization = "ros1" if fmt == BagFormat.ros1 else "cdr"
    files: dict[str, str] = {}
    for stem, modalities in ((flight.name, CLOUD_MODALITIES), (flight.name + GT_BAG_SUFFIX, ("gt",))):
        topics = {getattr(world.topics, m): getattr(world.types, m) for m in modalities}

        def records(modalities: tuple[str, ...] = modalities) -> Iterator[tuple[str, int, bytes]]:
            for frame in sim.messages(modalities):
                msgtype = getattr(world.types, frame.modality)
                yield (getattr(world.topics, frame.modality), frame.receive_ns,
                       serialize_frame(frame, msgtype, serialization))
                ticker.tick()

        final = bag_path(out_dir, stem, fmt)
        write_bag(final, fmt, compression, topics, records())  # rosbag2 names its files after `final`
        for path in sorted([final] if final.is_file() else final.rglob("*")):
            if path.is_file():
                files[path.relative_to(out_dir).as_posix()] = sha256_file(path)
    return files


def _write_challenge(sim: FlightSim, out_dir: Path, ticker: Ticker) -> dict[str, str]:
    """The flight as a challenge sequence `<split>/<seqNNNN>/`: every cloud frame with its zero
    rows and xyz only; ground truth and class only for the training split (as released)."""
    flight = sim.flight
    split, _, name = flight.name.partition("-")
    if split not in ("train", "val") or not name:
        raise ConfigError(f"flight {flight.name!r}: a challenge sequence is named <train|val>-<seqNNNN>; use "
                          "--preset challenge")
    sequence = out_dir / split / name
    with_truth = split == "train"
    for frame in sim.messages():
        if frame.modality == "gt":
            if with_truth:
                challenge.write_frame(sequence, "gt", frame.stamp_ns, frame.xyz[0].astype(np.float64))
                challenge.write_class(sequence, frame.stamp_ns, sim.world.class_ids.get(flight.drone, -1))
        else:
            challenge.write_frame(sequence, frame.modality, frame.stamp_ns, frame.xyz)
        ticker.tick()
    return {p.relative_to(out_dir).as_posix(): sha256_file(p) for p in sorted(sequence.rglob("*.npy"))}


def run(params: SynthParams, out_dir: Path, *, flights: list[str] | None = None, quiet: bool = False,
        truth_dir: Path | None = None) -> SynthManifest:
    return run_world(world_from_params(params), out_dir, fmt=params.format, compression=params.compression,
                     workers=params.workers, flights=flights, quiet=quiet, preset_name=str(params.preset),
                     truth_dir=truth_dir)


def run_world(world: WorldConfig, out_dir: Path, *, fmt: SynthFormat | BagFormat, compression: Compression,
              workers: int, flights: list[str] | None = None, quiet: bool = False, preset_name: str = "custom",
              truth_dir: Path | None = None) -> SynthManifest:
    """Write the flights of `world` (all, or those named by drone or flight name) into `out_dir`,
    their world truth into `truth_dir` (default `out_dir/world_truth`). Holds `out_dir` for the
    whole run: a second run into it is a BusyError."""
    fmt = SynthFormat(fmt.value)
    if fmt != SynthFormat.ros1 and compression != Compression.none:
        raise ConfigError(f"--compression {compression} applies to ROS1 bags only; "
                          f"use --compression none with --format {fmt}")
    indices = [i for i, f in enumerate(world.flights) if not flights or f.drone in flights or f.name in flights]
    if not indices:
        raise ConfigError(f"--flight matches none of {[f.name for f in world.flights]}")
    truth_dir = truth_dir if truth_dir is not None else out_dir / TRUTH_DIR
    with output_lock(out_dir, "synth"), disk_full_as_error(out_dir):
        out_dir.mkdir(parents=True, exist_ok=True)
        truth_dir.parent.mkdir(parents=True, exist_ok=True)
        clean_stale_temporaries(out_dir)
        staged = out_dir / f"{TMP_PREFIX}synth.{os.getpid()}"
        staged_truth = truth_dir.parent / f"{TMP_PREFIX}{truth_dir.name}.{os.getpid()}"
        remove(staged_truth)
        staged.mkdir()
        staged_truth.mkdir()
        try:
            tasks = [Task(world.flights[i].name, _frame_count(world, i),
                          FlightJob(world, i, staged, staged_truth, fmt, compression)) for i in indices]
            entries = run_tasks(write_flight, tasks, workers=workers, description="synth", unit="msg", quiet=quiet)
            manifest = SynthManifest(
                generator="mmaud-pipe synth", preset=preset_name, seed=world.seed, format=str(fmt),
                compression=str(compression), topics=dict(world.topics.__dict__), types=dict(world.types.__dict__),
                class_ids=world.class_ids, flights=entries)
            # Renames only from here (a full disk stopped us earlier, with the old files intact);
            # the manifest goes first and comes back last.
            with atomic_path(out_dir / SYNTH_MANIFEST,
                             lambda: _move_into_place(staged, out_dir, staged_truth, truth_dir)) as tmp:
                tmp.write_bytes(manifest.to_json().encode())
        finally:
            remove(staged)
            remove(staged_truth)
    return manifest


def _move_into_place(staged: Path, out_dir: Path, staged_truth: Path, truth_dir: Path) -> None:
    remove(out_dir / SYNTH_MANIFEST)
    for path in sorted(staged.iterdir()):  # bag files, rosbag2 directories, challenge split folders
        target = out_dir / path.name
        if target.is_dir():
            remove(target)
        os.replace(path, target)
    remove(truth_dir)
    os.replace(staged_truth, truth_dir)
