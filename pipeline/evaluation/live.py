"""The live rows: the causal trackers (`methods.LIVE_TRACKERS`) over the causally clustered
shards (`cluster --causal`, the demo's data/shards_live), each as `<estimator>:live`, scored
beside the main shards' methods on the same test frames: causal end to end (`yes`).

The causal clustering has no background map for each flight's first frame (no past:
`pipeline.cluster.background.unmapped_frames`); that frame is clustered whole, and the filter
keeps static structure as drone-like clusters (30-45 m away, LSTM probability ~1). As a background
subtractor does during its initialisation, the live rows read no kept Mid-360 cluster before the
map exists (`without_unmapped_clusters`): radar and Avia only there. From the second frame on the
map is the frames before it taken as one window, then the finished windows' running counts.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from pipeline.config import ScoreParams
from pipeline.dataset import SampleBatch, sequences_of
from pipeline.errors import InputError
from pipeline.evaluation.classical import classical_methods
from pipeline.evaluation.methods import LIVE_TRACKERS, Form, Method, MethodName


def check_same_frames(live: SampleBatch, batch: SampleBatch) -> None:
    """An InputError unless `live` (the causal shards' test split) holds exactly `batch`'s frames
    (same flights, same stamps, same order): the live rows are scored on `batch`'s truth."""
    if not (np.array_equal(live.sequence, batch.sequence) and np.array_equal(live.stamp_ns, batch.stamp_ns)):
        raise InputError(f"the causal shards hold other test frames ({len(live)}) than the shards ({len(batch)}); "
                         "cluster both from the same extract output, the causal ones with `mmaud-pipe cluster "
                         "--causal --split test --filter <shards>/filter`")


def live_test_frames(live: SampleBatch, batch: SampleBatch, map_frames: int) -> SampleBatch:
    """What every live row reads: `live` (the causal shards' test split), checked to hold exactly
    `batch`'s frames (`check_same_frames`), without the kept clusters of each flight's first
    `map_frames` frames (`without_unmapped_clusters`)."""
    check_same_frames(live, batch)
    return without_unmapped_clusters(live, map_frames)


def without_unmapped_clusters(live: SampleBatch, map_frames: int) -> SampleBatch:
    """`live` without the kept Mid-360 clusters (their centroids and points) of each flight's
    first `map_frames` frames, the frames the causal clustering had no background map for."""
    count = live.cluster_count.clone()
    mask = live.lidar_mask.clone()
    slots = np.arange(mask.shape[1])
    for idx in sequences_of(live).values():
        first = idx[np.argsort(live.stamp_ns[idx], kind="stable")[:map_frames]]
        count[first] = 0
        avia = live.lidar_avia_count[first].numpy()
        mask[first] &= torch.from_numpy(slots[None, :] < avia[:, None])
    return replace(live, cluster_count=count, lidar_mask=mask)


def as_live(m: Method) -> Method:
    """A causal tracker's method over the causal shards, named and labelled as a live row."""
    return replace(m, name=MethodName(m.name.estimator, Form.live), clusters_causal=True,
                   description=f"{m.description}; over the causally clustered shards")


def live_methods(live: SampleBatch, prior_m: np.ndarray, params: ScoreParams) -> list[Method]:
    """`<estimator>:live` of each of `LIVE_TRACKERS`, built by the same builders with the same
    settings over `live` (`live_test_frames`: the causal shards' test split, in the test frames'
    order, the frames without a map blanked)."""
    sequences = sequences_of(live)
    out = []
    for wanted in LIVE_TRACKERS:
        for m in classical_methods(live, sequences, prior_m, params, wanted):
            out.append(as_live(m))
    return out
