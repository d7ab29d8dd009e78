"""Radar quirks: the vendor's "enhanced" point cloud repeats past points for about a second
(MMAUD.md). A repeated point is an exact copy (position and Doppler) of one an earlier scan
returned, so its age is known: the time since its first appearance in the stream."""

from __future__ import annotations

import numpy as np


def repeat_ages_ns(stamps_ns: np.ndarray, frames: list[np.ndarray], window_ns: int) -> list[np.ndarray]:
    """Per frame, the age of each point: its frame's stamp minus the stamp of the first frame
    that held an identical point (x, y, z, Doppler), when that is at most `window_ns` earlier;
    0 for a fresh point (and for a coincidental copy older than the window).

    `stamps_ns` ascending; `frames[i]` is (k_i, 4) float32 [x, y, z, doppler]."""
    counts = np.array([len(f) for f in frames], np.int64)
    if counts.sum() == 0 or window_ns <= 0:
        return [np.zeros(int(c), np.int64) for c in counts]
    points = np.ascontiguousarray(np.concatenate([np.asarray(f, np.float32).reshape(-1, 4) for f in frames]))
    point_stamp = np.repeat(np.asarray(stamps_ns, np.int64), counts)
    keys = points.view(np.dtype((np.void, 16))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    age = point_stamp - point_stamp[first][inverse.ravel()]
    age[age > window_ns] = 0
    return np.split(age, np.cumsum(counts)[:-1])


def stream_repeat_ages_ns(stamps_ns: np.ndarray, frames: list[np.ndarray], window_ns: int) -> list[np.ndarray]:
    """`repeat_ages_ns` of a radar stream as decoded (arrival order), by stream row: the frames
    are taken in stamp order (stable) and each row gets its own points' ages back."""
    if not frames:
        return []
    order = np.argsort(np.asarray(stamps_ns, np.int64), kind="stable")
    ages = repeat_ages_ns(np.asarray(stamps_ns, np.int64)[order], [frames[int(r)] for r in order], window_ns)
    by_row: list[np.ndarray] = [np.zeros(0, np.int64)] * len(frames)
    for r, age in zip(order, ages, strict=True):
        by_row[int(r)] = age
    return by_row
