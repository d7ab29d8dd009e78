"""Radar quirks: the vendor's "enhanced" point cloud repeats past points for about a second,
jittered rather than copied exactly, and a stationary cluster can sit near the rig for seconds
(MMAUD.md). A point is taken for a repeat of an earlier one when it lies within a match radius
of a point seen at most a window before; chains of repeats keep the first appearance, so the
age says how long returns have been showing at that spot."""

from __future__ import annotations

import numpy as np


def repeat_ages_ns(stamps_ns: np.ndarray, frames: list[np.ndarray], window_ns: int, match_m: float
                   ) -> list[np.ndarray]:
    """Per frame, the age of each point: its frame's stamp minus the first appearance of the
    point it repeats (a point of a frame at most `window_ns` earlier within `match_m`; with
    `match_m` 0 an identical point), 0 for a fresh one.

    `stamps_ns` ascending; `frames[i]` is (k_i, 3) float32 xyz."""
    stamps = np.asarray(stamps_ns, np.int64)
    ages: list[np.ndarray] = []
    recent: list[tuple[int, np.ndarray, np.ndarray]] = []  # (stamp, points, first appearance) of past frames
    limit = match_m * match_m
    for stamp, frame in zip(stamps, frames, strict=True):
        points = np.asarray(frame, np.float64).reshape(-1, 3)
        first = np.full(len(points), int(stamp), np.int64)
        recent = [r for r in recent if stamp - r[0] <= window_ns] if window_ns > 0 else []
        past = np.concatenate([r[1] for r in recent]) if recent else np.zeros((0, 3))
        if len(points) and len(past):
            past_first = np.concatenate([r[2] for r in recent])
            d = points[:, None, :] - past[None, :, :]
            d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
            near = d2 <= limit
            matched = np.where(near, past_first[None, :], np.iinfo(np.int64).max).min(axis=1)
            first = np.minimum(first, matched)
        ages.append(int(stamp) - first)
        recent.append((int(stamp), points, first))
    return ages


def stream_repeat_ages_ns(stamps_ns: np.ndarray, frames: list[np.ndarray], window_ns: int, match_m: float
                          ) -> list[np.ndarray]:
    """`repeat_ages_ns` of a radar stream as decoded (arrival order), by stream row: the frames
    are taken in stamp order (stable) and each row gets its own points' ages back."""
    if not frames:
        return []
    order = np.argsort(np.asarray(stamps_ns, np.int64), kind="stable")
    ages = repeat_ages_ns(np.asarray(stamps_ns, np.int64)[order], [frames[int(r)] for r in order], window_ns,
                          match_m)
    by_row: list[np.ndarray] = [np.zeros(0, np.int64)] * len(frames)
    for r, age in zip(order, ages, strict=True):
        by_row[int(r)] = age
    return by_row
