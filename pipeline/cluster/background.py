"""Static-background removal for Mid-360 frames: a voxel occupancy map of the sequence.

A voxel is static when its points appear in at least `static_min_fraction` of the time
windows (`window_frames` frames each) of the sequence: the scan is non-repetitive, so walls
fill their voxels in almost every window, while a drone, even one that lingers for a few
seconds, occupies a voxel in few windows. Counting windows rather than frames keeps a
drone that hovers for a part of the sequence out of the background; one that hovers for most
of it (real flights hover 13-47 % of the time, the challenge's val/seq1 for all of its 8.8 s)
fills its voxels in every window, so a static structure no larger than a drone in every axis
(`compact_m`, an airframe drifting about its spot) and touching no other is not background: a
wall, a tree or a roof is larger. Points in a static voxel or its 26 neighbours are removed. A
height crop drops the ground and a range crop drops far sky noise. With `cluster.causal` the map
is built from past windows only (`causal_static_voxels`).
"""

from __future__ import annotations

import numpy as np

from pipeline.config import BackgroundParams

_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], np.int64)
_BIAS = 1 << 20  # voxel indices shifted positive before packing into one int64 key
_FORWARD = _OFFSETS[13 + 1 :]  # the 13 neighbours after a voxel: each 26-neighbour pair once


def voxel_keys(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    return _pack(np.floor(xyz / voxel_m).astype(np.int64) + _BIAS)


def crop(xyz: np.ndarray, params: BackgroundParams) -> np.ndarray:
    """Mask of points above the ground margin and inside the range limit."""
    above = xyz[:, 2] > params.ground_z_m + params.ground_margin_m
    near = (xyz**2).sum(axis=1) <= params.max_range_m**2
    return above & near


def _window_keys(frames: list[np.ndarray], params: BackgroundParams) -> list[np.ndarray]:
    """Per window of `window_frames` frames: the unique keys of its cropped points."""
    return [np.unique(np.concatenate([voxel_keys(f[crop(f, params)], params.voxel_m)
                                      for f in frames[w : w + params.window_frames]]))
            for w in range(0, len(frames), params.window_frames)]


def _static_of(per_window: list[np.ndarray], params: BackgroundParams) -> np.ndarray:
    """Sorted keys of the voxels static over `per_window`, dilated by one voxel in every direction."""
    if not per_window:
        return np.empty(0, np.int64)
    keys, counts = np.unique(np.concatenate(per_window), return_counts=True)
    return _static_of_counts(keys, counts, len(per_window), params)


def _static_of_counts(keys: np.ndarray, counts: np.ndarray, windows: int, params: BackgroundParams,
                      min_windows: int | None = None) -> np.ndarray:
    """Sorted keys of the voxels static given each voxel's window count over `windows` windows
    (in at least `min_windows`, default `static_min_windows`, and the fraction's share of them),
    dilated by one voxel in every direction."""
    floor = params.static_min_windows if min_windows is None else min_windows
    needed = max(floor, int(np.ceil(params.static_min_fraction * windows)))
    static = keys[counts >= needed]
    if not len(static):
        return static
    parts = [(static >> 42) & 0x1FFFFF, (static >> 21) & 0x1FFFFF, static & 0x1FFFFF]
    v = np.stack(parts, axis=1)
    v = v[~_compact_components(v, params.compact_m / params.voxel_m)]
    return np.unique(_pack((v[:, None, :] + _OFFSETS[None, :, :]).reshape(-1, 3)))


class WindowCounts:
    """Running per-voxel window counts, as a live system keeps them: each finished window's unique
    keys are merged in once (`add`), so the map after window w costs one merge, not a pass over
    windows 0..w."""

    def __init__(self) -> None:
        self.keys = np.empty(0, np.int64)  # sorted, unique
        self.counts = np.empty(0, np.int64)  # windows in which each key had a point
        self.windows = 0

    def add(self, window_keys: np.ndarray) -> None:
        """Count one finished window; `window_keys` sorted and unique (as `np.unique` gives them)."""
        pos = np.searchsorted(self.keys, window_keys)
        seen = pos < len(self.keys)
        seen[seen] = self.keys[pos[seen]] == window_keys[seen]
        self.counts[pos[seen]] += 1
        fresh = window_keys[~seen]
        if len(fresh):
            at = pos[~seen]
            self.keys = np.insert(self.keys, at, fresh)
            self.counts = np.insert(self.counts, at, 1)
        self.windows += 1

    def static(self, params: BackgroundParams) -> np.ndarray:
        """Sorted keys of the voxels static over the windows counted so far, dilated by one voxel;
        before `static_min_windows` windows exist, those in every window so far."""
        if not self.windows:
            return np.empty(0, np.int64)
        return _static_of_counts(self.keys, self.counts, self.windows, params,
                                 min(params.static_min_windows, self.windows))


def static_voxels(frames: list[np.ndarray], params: BackgroundParams) -> np.ndarray:
    """Sorted keys of the sequence's static voxels (every window of it), dilated by one voxel."""
    return _static_of(_window_keys(frames, params), params) if frames else np.empty(0, np.int64)


def causal_static_voxels(frames: list[np.ndarray], params: BackgroundParams) -> list[np.ndarray]:
    """Per frame: the static voxels of the past only, as a live system has them. Until
    `static_min_windows` windows are finished a voxel is static when it had points in every one
    of them, and until the first window is finished the frames so far count as that window (a
    live system cannot wait for its first map: a frame without one is clustered whole, ~4,100
    foreground points and ~150 clusters at real density, ~90 ms); the compact rule keeps a drone
    that hovered there. No setting: the first frame is the only one without a past. From the
    second window on, the map of the windows finished before the frame's own, from running
    window counts (`WindowCounts`): one merge and one map per finished window."""
    counts = WindowCounts()
    maps = []
    for w, keys in enumerate(_window_keys(frames, params)):
        maps.append(counts.static(params) if w else np.empty(0, np.int64))
        counts.add(keys)
    first = _first_window_maps(frames[: params.window_frames], params)
    return first + [maps[f // params.window_frames] for f in range(len(first), len(frames))]


def unmapped_frames(params: BackgroundParams) -> int:
    """The frames at a sequence's start that `causal_static_voxels` has no map for: the first,
    which has no past (0 where the background map is off: no frame has one, none waits for one)."""
    return 1 if params.enabled else 0


def _first_window_maps(frames: list[np.ndarray], params: BackgroundParams) -> list[np.ndarray]:
    """Per frame of the first window: the map of the frames before it taken as one window
    (`WindowCounts.static`'s rule for one window); none for the first frame."""
    maps, seen = [], np.empty(0, np.int64)
    for f in frames:
        maps.append(_static_of_counts(seen, np.ones(len(seen), np.int64), 1, params, 1))
        seen = np.union1d(seen, voxel_keys(f[crop(f, params)], params.voxel_m))
    return maps


def _compact_components(voxels: np.ndarray, max_extent_voxels: float) -> np.ndarray:
    """(V,) whether each voxel (unique integer coordinates, each in [1, 2**21 - 2]) belongs to a
    26-connected component whose extent is at most `max_extent_voxels` in every axis. The
    components come from the voxels' own neighbour pairs (a sparse graph), not a dense grid of
    their bounding box: a static map spans ~10^6 grid cells for ~10^4 voxels, and the causal
    clustering builds one map per window."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if max_extent_voxels <= 0 or not len(voxels):
        return np.zeros(len(voxels), bool)
    n = len(voxels)
    keys = _pack(voxels)
    order = np.argsort(keys, kind="stable")
    ordered = keys[order]
    rows, cols = [], []
    for offset in _FORWARD:
        neighbour = _pack(voxels + offset)
        pos = np.searchsorted(ordered, neighbour).clip(0, n - 1)
        hit = ordered[pos] == neighbour
        rows.append(np.flatnonzero(hit))
        cols.append(order[pos[hit]])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(n, n)).tocsr()
    count, labels = connected_components(graph, directed=False)
    lo = np.full((count, 3), np.iinfo(np.int64).max, np.int64)
    hi = np.full((count, 3), np.iinfo(np.int64).min, np.int64)
    np.minimum.at(lo, labels, voxels)
    np.maximum.at(hi, labels, voxels)
    compact: np.ndarray = np.all(hi - lo + 1 <= max_extent_voxels, axis=1)
    return compact[labels]


def _pack(voxels: np.ndarray) -> np.ndarray:
    """(V, 3) non-negative integer voxel coordinates -> one int64 key each (21 bits an axis)."""
    return (voxels[:, 0] << 42) | (voxels[:, 1] << 21) | voxels[:, 2]


def foreground_mask(xyz: np.ndarray, static_keys: np.ndarray, params: BackgroundParams) -> np.ndarray:
    """Points that survive the crops and are not in (or next to) a static voxel."""
    keep = crop(xyz, params)
    if not params.enabled or not len(static_keys):
        return keep
    keys = voxel_keys(xyz, params.voxel_m)
    pos = np.searchsorted(static_keys, keys).clip(0, len(static_keys) - 1)
    return keep & (static_keys[pos] != keys)
