"""cluster (pipeline/cluster/, stages/cluster.py): the drone is found and kept, distractors rejected, padding."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.cluster.background import foreground_mask, static_voxels
from pipeline.cluster.clusters import cluster_features, cluster_frame
from pipeline.cluster.lstm_filter import drone_probability, train_filter
from pipeline.cluster.tracks import build_tracks, track_features
from pipeline.config import BackgroundParams, ClusterFilterParams, HdbscanParams, Preset, TrackParams
from pipeline.padding import pad, reduce_points
from pipeline.synth.config import preset_config
from pipeline.synth.flight import Pattern
from pipeline.synth.world import FlightSim, Source


def test_features_are_mean_std_and_extent():
    pts = np.array([[0, 0, 0], [2, 0, 0], [0, 4, 0], [9, 9, 9]], np.float32)
    f = cluster_features(pts, np.array([0, 0, 0, -1]))
    np.testing.assert_allclose(f[0, :3], [2 / 3, 4 / 3, 0], rtol=1e-6)
    np.testing.assert_allclose(f[0, 3:6], pts[:3].std(axis=0), rtol=1e-6)
    np.testing.assert_allclose(f[0, 6:], [2, 4, 0])


def test_tracks_follow_a_moving_cluster_and_respect_blocks():
    stamps = np.arange(30) * 100_000_000
    centroids = [np.array([[0.5 * f, 0.0, 5.0], [20.0, 20.0, 0.0]]) for f in range(30)]
    centroids[5] = centroids[5][1:]  # the mover is missed once: the gap is bridged
    tracks = build_tracks(centroids, stamps, TrackParams(block_frames=20))
    movers = [t for t in tracks if centroids[t.frames[0]][t.clusters[0]][0] < 15]
    assert [t.length for t in movers] == [19, 10]  # block 0 (one miss), block 1
    assert all(t.frames[-1] < 20 for t in tracks if t.block == 0)


def _labelled_sequence(sim: FlightSim, bg: BackgroundParams, hp: HdbscanParams, tp: TrackParams):
    frames = list(sim.frames("mid360"))
    real = [f.xyz[f.xyz.any(axis=1)] for f in frames]
    sources = [f.source[f.xyz.any(axis=1)] for f in frames]
    static = static_voxels(real, bg)
    feats, cents, majority = [], [], []
    for pts, src in zip(real, sources, strict=True):
        keep = foreground_mask(pts, static, bg)
        c = cluster_frame(pts[keep], hp)
        feats.append(c.features)
        cents.append(c.centroids)
        majority.append([np.bincount(src[keep][c.labels == k], minlength=12).argmax() for k in range(len(c.features))])
    tracks = build_tracks(cents, np.array([f.stamp_ns for f in frames]), tp)
    seqs = [track_features(t, feats) for t in tracks]
    truth = [np.bincount([majority[f][c] for f, c in zip(t.frames, t.clusters, strict=True)]).argmax()
             for t in tracks]
    hits = np.array([(s == Source.drone).sum() for s in sources])
    found = [any(m == Source.drone for m in majority[f]) for f in range(len(frames))]
    return seqs, np.array(truth), hits, np.array(found)


@pytest.fixture(scope="module")
def labelled():
    world = preset_config(Preset.demo, seed=0, duration_s=25.0)
    # close hovers, so that enough frames carry a drone cluster to measure rates on
    world = replace(world, flights=tuple(replace(f, pattern=Pattern.close_hover, window=0.0) for f in world.flights))
    bg, hp, tp = BackgroundParams(), HdbscanParams(), TrackParams()
    return {name: _labelled_sequence(FlightSim(world, i), bg, hp, tp) for i, name in ((1, "mavic3"), (3, "m300"))}


def test_hdbscan_after_background_removal_finds_the_drone(labelled):
    for _name, (_seqs, _truth, hits, found) in labelled.items():
        enough = hits >= 6
        assert enough.sum() > 20
        assert found[enough].mean() >= 0.8  # frames with >= 6 drone returns yield a drone cluster


def test_lstm_filter_keeps_the_drone_and_rejects_distractors(labelled):
    seqs, truth, _, _ = labelled["mavic3"]
    model = train_filter(seqs, (truth == Source.drone).astype(int), ClusterFilterParams(epochs=30))
    seqs_t, truth_t, _, _ = labelled["m300"]  # another drone type, as in the paper's split
    kept = drone_probability(model, seqs_t) >= 0.5
    drone = truth_t == Source.drone
    distractor = np.isin(truth_t, [Source.person, Source.car, Source.bird])
    assert drone.sum() >= 5 and distractor.sum() >= 5
    assert kept[drone].mean() >= 0.8  # recall on drone tracks
    assert (~kept[distractor]).mean() >= 0.8  # person, car and bird tracks rejected


def test_padding_is_zero_and_reduction_is_deterministic():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(10, 3)).astype(np.float32)
    out, count, overflow = pad(pts, 16)
    assert count == 10 and not overflow and (out[10:] == 0).all()
    np.testing.assert_array_equal(out[:10], pts)
    big = np.concatenate([rng.normal(0, 0.1, (20, 3)), rng.normal(0, 50, (5, 3))]).astype(np.float32)
    out, count, overflow = pad(big, 20)
    assert count == 20 and overflow
    np.testing.assert_array_equal(out, reduce_points(big, 20))
    assert np.abs(out).max() < 1.0  # the stray far points were dropped first










