"""Fixed-size padding of point sets, in one named, tested place."""

from __future__ import annotations

import numpy as np

from pipeline.errors import InputError


def reduce_points(points: np.ndarray, limit: int) -> np.ndarray:
    """At most `limit` points, deterministically: those nearest the set's median (stable order).

    Keeps the dense core (the drone) and drops stray points first.
    """
    if len(points) <= limit:
        return points
    centre = np.median(points[:, :3], axis=0)
    order = np.argsort(((points[:, :3] - centre) ** 2).sum(axis=1), kind="stable")[:limit]
    return points[np.sort(order)]


def pad(points: np.ndarray, limit: int) -> tuple[np.ndarray, int, bool]:
    """(limit, D) float32 zero-padded copy, the real count, and whether points were dropped."""
    points = np.asarray(points, np.float32)
    if points.ndim != 2:
        raise InputError(f"pad expects (N, D) points, got shape {points.shape}")
    overflow = len(points) > limit
    kept = reduce_points(points, limit)
    out = np.zeros((limit, points.shape[1]), np.float32)
    out[: len(kept)] = kept
    return out, len(kept), overflow


def pad_two(first: np.ndarray, second: np.ndarray, limit: int) -> tuple[np.ndarray, int, int, bool]:
    """Two point sets in one (limit, D) pad, `first` leading: (padded, the real count, how many of
    them are `first`'s, whether points were dropped). Each set is reduced about its own median to
    its share: what the other leaves, and at least half the pad while both overflow it. One
    median over both would keep the larger set's core and drop the other as stray (the Avia's
    drone beside a kept Mid-360 cluster of a person)."""
    first, second = np.asarray(first, np.float32), np.asarray(second, np.float32)
    first_kept = min(len(first), max(limit - len(second), limit // 2))
    a = reduce_points(first, first_kept)
    b = reduce_points(second, limit - len(a))
    out, count, _ = pad(np.concatenate([a, b]), limit)
    return out, count, len(a), len(first) + len(second) > limit


def mask(counts: np.ndarray, limit: int) -> np.ndarray:
    """(B, limit) bool, True for real points."""
    return np.arange(limit)[None, :] < np.asarray(counts)[:, None]
