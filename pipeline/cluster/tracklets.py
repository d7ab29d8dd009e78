"""Tracklets: clusters followed through the frames of a K-frame block, and their ground-truth labels.

A tracklet lives inside one block and only feeds the LSTM cluster filter; the estimated
trajectories are `pipeline.tracking`'s tracks. Association rule: frame by frame, each open
tracklet (last seen at most `max_gap_frames` frames ago) claims the nearest unclaimed cluster
whose centroid is within `gate_m + max_speed_mps * dt` of the tracklet's last centroid; greedy
by distance, so the closest pairs bind first. Unclaimed clusters start new tracklets.
Tracklets never cross blocks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.config import TrackletParams


@dataclass
class Tracklet:
    block: int
    frames: list[int] = field(default_factory=list)  # frame indices in the sequence
    clusters: list[int] = field(default_factory=list)  # cluster index within each frame

    @property
    def length(self) -> int:
        return len(self.frames)


def build_tracklets(centroids: list[np.ndarray], stamps_ns: np.ndarray, params: TrackletParams) -> list[Tracklet]:
    """Tracklets over all frames; centroids[f] is (C_f, 3)."""
    tracklets: list[Tracklet] = []
    for block_start in range(0, len(centroids), params.block_frames):
        block = block_start // params.block_frames
        open_tracklets: list[Tracklet] = []
        for f in range(block_start, min(block_start + params.block_frames, len(centroids))):
            current = centroids[f]
            claimed = np.zeros(len(current), bool)
            alive = [t for t in open_tracklets if f - t.frames[-1] <= params.max_gap_frames + 1]
            pairs = []
            for ti, t in enumerate(alive):
                last = centroids[t.frames[-1]][t.clusters[-1]]
                dt_s = (stamps_ns[f] - stamps_ns[t.frames[-1]]) / 1e9
                gate = params.gate_m + params.max_speed_mps * dt_s
                if len(current):
                    d = np.linalg.norm(current - last, axis=1)
                    pairs += [(float(d[c]), ti, c) for c in np.flatnonzero(d <= gate)]
            used_tracklets: set[int] = set()
            for _dist, ti, c in sorted(pairs):
                if ti in used_tracklets or claimed[c]:
                    continue
                alive[ti].frames.append(f)
                alive[ti].clusters.append(int(c))
                used_tracklets.add(ti)
                claimed[c] = True
            for c in np.flatnonzero(~claimed):
                t = Tracklet(block, [f], [int(c)])
                alive.append(t)
                tracklets.append(t)
            open_tracklets = alive
    return tracklets


def tracklet_features(tracklet: Tracklet, features: list[np.ndarray]) -> np.ndarray:
    """(T, 9) feature sequence of a tracklet."""
    return np.stack([features[f][c] for f, c in zip(tracklet.frames, tracklet.clusters, strict=True)])


def tracklet_label(tracklet: Tracklet, centroids: list[np.ndarray], gt_xyz: np.ndarray, gt_valid: np.ndarray,
                   params: TrackletParams) -> int:
    """1 drone, 0 not, -1 unknown (no ground truth on any of its frames)."""
    d = [np.linalg.norm(centroids[f][c] - gt_xyz[f]) for f, c in zip(tracklet.frames, tracklet.clusters, strict=True)
         if gt_valid[f]]
    if not d:
        return -1
    return int(np.median(d) <= params.label_distance_m)
