"""Which sequences the inputs hold: bags grouped by name, and challenge folders."""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from pipeline.config import ExtractParams
from pipeline.errors import InputError
from pipeline.records import InputFile
from stages.formats import challenge

BAG_SUFFIXES = (".bag", ".mcap", ".db3")


class InputKind(StrEnum):
    bags = "bags"
    challenge = "challenge"


@dataclass(frozen=True)
class SequenceInput:
    name: str
    kind: InputKind
    paths: tuple[Path, ...]


def discover(inputs: list[Path], params: ExtractParams) -> list[SequenceInput]:
    """Bag files / rosbag2 directories grouped into sequences by name, and challenge folders."""
    bags: list[Path] = []
    sequences: list[SequenceInput] = []
    for path in inputs:
        if not path.exists():
            raise InputError(f"{path}: no such file or directory")
        if path.is_dir() and not (path / "metadata.yaml").exists():
            found = challenge.find_sequences(path)
            sequences += [SequenceInput(safe_name(challenge.sequence_name(s)), InputKind.challenge, (s,))
                          for s in found]
            children = sorted(p for p in path.iterdir()
                              if p.suffix.lower() in BAG_SUFFIXES or (p / "metadata.yaml").exists())
            bags += [p for p in children if not p.name.startswith(".")]
            if not found and not children:
                raise InputError(f"{path}: holds no bags (.bag, .mcap, .db3, rosbag2 directories) "
                                 "and no challenge sequences (<seq>/lidar_360/*.npy)")
        else:
            bags.append(path)
    pattern = re.compile(params.group_pattern)
    groups: dict[str, list[Path]] = {}
    for bag in bags:
        stem = bag.name[: -len(bag.suffix)] if bag.suffix.lower() in BAG_SUFFIXES else bag.name
        match = pattern.match(stem)
        key = match.group("sequence") if match else stem
        groups.setdefault(safe_name(key), []).append(bag)
    sequences += [SequenceInput(name, InputKind.bags, tuple(sorted(paths))) for name, paths in sorted(groups.items())]
    names = Counter(s.name for s in sequences)
    if dup := [n for n, c in names.items() if c > 1]:
        raise InputError(f"two inputs map to the same sequence name {dup[0]!r}; pass them in separate runs")
    return sorted(sequences, key=lambda s: s.name)


def safe_name(name: str) -> str:
    """Sequence names come from files: keep them inside the output directory."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]", "_", name).lstrip(".")
    if not cleaned:
        raise InputError(f"cannot make a file name of sequence {name!r}")
    return cleaned


def sequence_drone(seq: SequenceInput, params: ExtractParams) -> tuple[str | None, int]:
    """Drone type and class id: from the challenge `class/` folder, else from the name."""
    if seq.kind == InputKind.challenge:
        cid = challenge.class_id(seq.paths[0])
        names = {v: k for k, v in params.class_ids.items()}
        return (names.get(cid) if cid is not None else None), (-1 if cid is None else cid)
    match = re.search(params.drone_pattern, seq.name)
    drone = match.group(1).lower() if match else None
    return drone, params.class_ids.get(drone, -1) if drone else -1


def input_fingerprint(seq: SequenceInput) -> list[InputFile]:
    """Names and sizes of a sequence's files: a rerun skips the sequence when they are unchanged."""
    files = []
    for path in seq.paths:
        for f in sorted([path] if path.is_file() else (p for p in path.rglob("*") if p.is_file())):
            files.append(InputFile(name=f.relative_to(path.parent).as_posix(), size_bytes=f.stat().st_size))
    return files
