"""Fixed-size padding of point sets, in one named, tested place."""

from __future__ import annotations

import numpy as np

from pipeline.errors import InputError


def reduced_indices(points: np.ndarray, limit: int) -> np.ndarray:
    """The rows `reduce_points` keeps, ascending: all of them, or the `limit` nearest the set's
    median (ties by row)."""
    if len(points) <= limit:
        return np.arange(len(points))
    centre = np.median(points[:, :3], axis=0)
    return np.sort(np.argsort(((points[:, :3] - centre) ** 2).sum(axis=1), kind="stable")[:limit])


def reduce_points(points: np.ndarray, limit: int) -> np.ndarray:
    """At most `limit` points, deterministically: those nearest the set's median, in their order.

    Keeps the dense core (the drone) and drops stray points first.
    """
    return points if len(points) <= limit else points[reduced_indices(points, limit)]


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


def mask(counts: np.ndarray, limit: int) -> np.ndarray:
    """(B, limit) bool, True for real points."""
    return np.arange(limit)[None, :] < np.asarray(counts)[:, None]
