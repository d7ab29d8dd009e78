"""The causal clustering as first built (quadratic, simple), kept as the baseline of
`bench_causal` part (a): each window's map recomputed from the keys of every past window, its
compact components labelled on a dense grid of the static voxels' box, and every tracklet
prefix's LSTM rerun from its first frame (tests/test_cluster.py holds its own copies of the map
and the grid labelling as the references the new ones are checked against).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.cluster.background import _OFFSETS, _window_keys
from pipeline.cluster.lstm_filter import ClusterLSTM, drone_probability
from pipeline.cluster.sequence import SequenceTracklets
from pipeline.config import BackgroundParams


def compact_on_a_grid(voxels: np.ndarray, max_extent_voxels: float) -> np.ndarray:
    """The compact components as first built: labels on a dense grid of the voxels' box (also
    tests/test_cluster.py's reference for the sparse neighbour graph that replaced it)."""
    from scipy import ndimage

    if max_extent_voxels <= 0 or not len(voxels):
        return np.zeros(len(voxels), bool)
    lo = voxels.min(axis=0)
    grid = np.zeros(tuple(voxels.max(axis=0) - lo + 1), bool)
    local = voxels - lo
    grid[local[:, 0], local[:, 1], local[:, 2]] = True
    labels, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    compact = np.zeros(labels.max() + 1, bool)
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        compact[k] = box is not None and all(s.stop - s.start <= max_extent_voxels for s in box)
    return compact[labels[local[:, 0], local[:, 1], local[:, 2]]]


def _static_of(per_window: list[np.ndarray], params: BackgroundParams) -> np.ndarray:
    if not per_window:
        return np.empty(0, np.int64)
    keys, counts = np.unique(np.concatenate(per_window), return_counts=True)
    # the map's rule as the pipeline has it (d792e47): until static_min_windows, every window so far
    floor = min(params.static_min_windows, len(per_window))
    needed = max(floor, int(np.ceil(params.static_min_fraction * len(per_window))))
    static = keys[counts >= needed]
    if not len(static):
        return static
    v = np.stack([(static >> 42) & 0x1FFFFF, (static >> 21) & 0x1FFFFF, static & 0x1FFFFF], axis=1)
    v = v[~compact_on_a_grid(v, params.compact_m / params.voxel_m)]
    dilated = (v[:, None, :] + _OFFSETS[None, :, :]).reshape(-1, 3)
    return np.unique((dilated[:, 0] << 42) | (dilated[:, 1] << 21) | dilated[:, 2])


def causal_static_voxels_recomputed(frames: list[np.ndarray], params: BackgroundParams) -> list[np.ndarray]:
    """Per frame: the static voxels of the windows finished before the frame's own window, each
    window's map built again from the keys of all the windows before it."""
    per_window = _window_keys(frames, params)
    maps = [_static_of(per_window[:w], params) if w else np.empty(0, np.int64) for w in range(len(per_window))]
    # in the first window, the frames before each frame as one window (none before the first frame)
    first = [_static_of(_window_keys(frames[:f], replace(params, window_frames=max(f, 1))),
                        params) for f in range(min(params.window_frames, len(frames)))]
    return first + [maps[f // params.window_frames] for f in range(len(first), len(frames))]


def prefix_probabilities_rerun(model: ClusterLSTM, seq: SequenceTracklets) -> list[np.ndarray]:
    """Per tracklet, the probability of its prefix ending at each of its frames, every prefix run
    from its first frame, one batch per frame of the prefixes ending there."""
    features = seq.tracklet_features()
    out = [np.zeros(len(f), np.float32) for f in features]
    ending: dict[int, list[tuple[int, int]]] = {}  # frame -> (tracklet, position in it)
    for t, tracklet in enumerate(seq.tracklets):
        for k, f in enumerate(tracklet.frames):
            ending.setdefault(f, []).append((t, k))
    for f in sorted(ending):
        prob = drone_probability(model, [features[t][: k + 1] for t, k in ending[f]])
        for (t, k), p in zip(ending[f], prob, strict=True):
            out[t][k] = p
    return out
