"""Which topic feeds which modality: named in params, else detected by message type."""

from __future__ import annotations

from collections.abc import Mapping

from pipeline.errors import TopicError
from pipeline.recording.rosmsg import GROUND_TRUTH_TYPES, LIVOX_CUSTOM_TYPES, POINTCLOUD, POINTCLOUD2
from pipeline.schema import MODALITIES

ACCEPTED_TYPES: dict[str, tuple[str, ...]] = {
    "mid360": (POINTCLOUD2, *LIVOX_CUSTOM_TYPES),
    "avia": (POINTCLOUD2, *LIVOX_CUSTOM_TYPES),
    "radar": (POINTCLOUD, POINTCLOUD2),
    "gt": GROUND_TRUTH_TYPES,
}
# Name hints that break ties when several topics carry an acceptable type.
NAME_HINTS: dict[str, tuple[str, ...]] = {
    "mid360": ("mid360", "mid_360", "lidar_360", "livox/lidar"),
    "avia": ("avia",),
    "radar": ("radar", "oculii", "eagle"),
    "gt": ("leica", "ground_truth", "groundtruth", "gt"),
}


def resolve_topics(available: Mapping[str, str], named: Mapping[str, str | None],
                   required: tuple[str, ...], where: str) -> dict[str, str]:
    """Map modality -> topic. `available` is topic -> msgtype over all bags of a sequence.

    A named topic must exist with an accepted type. An unnamed modality is detected: the
    single topic of an accepted type, or among several the single one whose name hints at
    it. A required modality that stays unresolved is an error that lists the topics.
    """
    listing = ", ".join(f"{t} [{m}]" for t, m in sorted(available.items())) or "no topics"
    resolved: dict[str, str] = {}
    for modality in MODALITIES:
        topic = named.get(modality)
        if topic:
            if topic not in available:
                if modality in required:
                    raise TopicError(f"{where}: topic {topic!r} for {modality} is not in the bag(s); "
                                     f"they hold: {listing}. Set it with --topic {modality}=TOPIC")
                continue
            if available[topic] not in ACCEPTED_TYPES[modality]:
                raise TopicError(f"{where}: topic {topic} for {modality} has type {available[topic]}, "
                                 f"expected one of {', '.join(ACCEPTED_TYPES[modality])}")
            resolved[modality] = topic
    taken = set(resolved.values())
    for modality in MODALITIES:
        if modality in resolved or named.get(modality):
            continue
        candidates = [t for t, m in available.items() if m in ACCEPTED_TYPES[modality] and t not in taken]
        if len(candidates) > 1:
            hinted = [t for t in candidates if any(h in t.lower() for h in NAME_HINTS[modality])]
            candidates = hinted if len(hinted) == 1 else candidates
        if len(candidates) == 1:
            resolved[modality] = candidates[0]
            taken.add(candidates[0])
        elif modality in required:
            problem = "is ambiguous between " + ", ".join(sorted(candidates)) if candidates else "has no topic"
            raise TopicError(f"{where}: modality {modality} {problem}; the bag(s) hold: {listing}. "
                             f"Name it with --topic {modality}=TOPIC")
    return resolved
