"""cluster (pipeline/cluster/, stages/cluster.py): the drone is found and kept, distractors rejected, padding."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from benchmarks.quadratic_causal import causal_static_voxels_recomputed, compact_on_a_grid
from pipeline.cluster.background import (
    _compact_components,
    causal_static_voxels,
    foreground_mask,
    static_voxels,
    voxel_keys,
)
from pipeline.cluster.clusters import FrameClusters, cluster_features, cluster_frame
from pipeline.cluster.lstm_filter import ClusterLSTM, PrefixProbabilities, drone_probability, train_filter
from pipeline.cluster.sequence import (
    SequenceTracklets,
    _tracklet_probabilities,
    apply_cluster_filter,
    filter_training_sequences,
    foreground_clusters,
    frames_drone_cluster_kept,
    label_tracklets,
    model_inputs,
    static_background,
)
from pipeline.cluster.tracklets import Tracklet, build_tracklets, tracklet_features
from pipeline.config import (
    BackgroundParams,
    ClusterFilterParams,
    ClusterParams,
    FilterPosition,
    HdbscanParams,
    Preset,
    TrackletParams,
)
from pipeline.dataset import ModelInputs
from pipeline.errors import ConfigError
from pipeline.padding import pad, reduce_points
from pipeline.records import Overflow
from pipeline.synth.config import preset_config
from pipeline.synth.flight import Pattern
from pipeline.synth.world import FlightSim, Source
from stages.formats.cluster_filter import load_cluster_filter, save_cluster_filter
from tests.conftest import HALF_MID360_ROWS


def test_features_are_mean_std_and_extent():
    pts = np.array([[0, 0, 0], [2, 0, 0], [0, 4, 0], [9, 9, 9]], np.float32)
    f = cluster_features(pts, np.array([0, 0, 0, -1]))
    np.testing.assert_allclose(f[0, :3], [2 / 3, 4 / 3, 0], rtol=1e-6)
    np.testing.assert_allclose(f[0, 3:6], pts[:3].std(axis=0), rtol=1e-6)
    np.testing.assert_allclose(f[0, 6:], [2, 4, 0])


def test_tracklets_follow_a_moving_cluster_and_respect_blocks():
    stamps = np.arange(30) * 100_000_000
    centroids = [np.array([[0.5 * f, 0.0, 5.0], [20.0, 20.0, 0.0]]) for f in range(30)]
    centroids[5] = centroids[5][1:]  # the mover is missed once: the gap is bridged
    tracklets = build_tracklets(centroids, stamps, TrackletParams(block_frames=20))
    movers = [t for t in tracklets if centroids[t.frames[0]][t.clusters[0]][0] < 15]
    assert [t.length for t in movers] == [19, 10]  # block 0 (one miss), block 1
    assert all(t.frames[-1] < 20 for t in tracklets if t.block == 0)


def _labelled_sequence(sim: FlightSim, bg: BackgroundParams, hp: HdbscanParams, tp: TrackletParams):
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
    tracklets = build_tracklets(cents, np.array([f.stamp_ns for f in frames]), tp)
    seqs = [tracklet_features(t, feats) for t in tracklets]
    truth = [np.bincount([majority[f][c] for f, c in zip(t.frames, t.clusters, strict=True)]).argmax()
             for t in tracklets]
    hits = np.array([(s == Source.drone).sum() for s in sources])
    found = [any(m == Source.drone for m in majority[f]) for f in range(len(frames))]
    return seqs, np.array(truth), hits, np.array(found)


@pytest.fixture(scope="module")
def labelled():
    world = preset_config(Preset.demo, seed=0, duration_s=25.0)
    # close hovers, so that enough frames carry a drone cluster to measure rates on (at half the
    # Mid-360's rows: the subject is the clustering, not the density)
    world = replace(world, flights=tuple(replace(f, pattern=Pattern.close_hover, window=0.0) for f in world.flights),
                    lidar=replace(world.lidar, mid360_rows=HALF_MID360_ROWS))
    bg, hp, tp = BackgroundParams(), HdbscanParams(), TrackletParams()
    # flights 0-2: the training split's mavic2, mavic3 and phantom4; flight 3: the test split's m300
    return {world.flights[i].drone: _labelled_sequence(FlightSim(world, i), bg, hp, tp) for i in range(4)}


def test_hdbscan_after_background_removal_finds_the_drone(labelled):
    for _name, (_seqs, _truth, hits, found) in labelled.items():
        enough = hits >= 6
        assert enough.sum() > 20
        assert found[enough].mean() >= 0.8  # frames with >= 6 drone returns yield a drone cluster


@pytest.mark.parametrize("position", list(FilterPosition))
def test_lstm_filter_keeps_the_drone_and_rejects_distractors(labelled, position):
    # trained on three drone types, as the cluster stage trains on the training flights; one flight of
    # one type learns where that drone hovered (the features hold the mean xyz), not what a drone is
    train = [labelled[drone] for drone in ("mavic2", "mavic3", "phantom4")]
    seqs = [s for seqs_one, *_ in train for s in seqs_one]
    truth = np.concatenate([truth_one for _, truth_one, *_ in train])
    model = train_filter(seqs, (truth == Source.drone).astype(int),
                         ClusterFilterParams(epochs=30, position=position))
    seqs_t, truth_t, _, _ = labelled["m300"]  # another drone type, as in the paper's split
    kept = drone_probability(model, seqs_t) >= 0.5
    drone = truth_t == Source.drone
    distractor = np.isin(truth_t, [Source.person, Source.car, Source.bird])
    assert drone.sum() >= 5 and distractor.sum() >= 5
    assert kept[drone].mean() >= 0.8  # recall on drone tracklets
    assert (~kept[distractor]).mean() >= 0.8  # person, car and bird tracklets rejected


def test_the_range_and_height_filter_is_blind_to_azimuth_and_survives_its_files(tmp_path):
    """Each tracklet turned half round the vertical (centroid x, y negated; spreads unchanged): the
    range-and-height filter gives the same probabilities bit for bit, the x, y, z one does not;
    saved and loaded again it is the same filter."""
    seq = _tracklet_sequence(3)
    feats = seq.tracklet_features()
    turned = [np.concatenate([-f[:, :2], f[:, 2:]], axis=1) for f in feats]
    labels = np.arange(len(feats)) % 2
    blind = train_filter(feats, labels, ClusterFilterParams(epochs=2, position=FilterPosition.range_height))
    paper = train_filter(feats, labels, ClusterFilterParams(epochs=2, position=FilterPosition.xyz))
    assert np.array_equal(drone_probability(blind, feats), drone_probability(blind, turned))
    assert not np.allclose(drone_probability(paper, feats), drone_probability(paper, turned))
    save_cluster_filter(blind, tmp_path, ClusterFilterParams(epochs=2, position=FilterPosition.range_height), None)
    loaded, params = load_cluster_filter(tmp_path)
    assert params.position is FilterPosition.range_height and loaded.lstm.input_size == 8
    assert np.array_equal(drone_probability(loaded, feats), drone_probability(blind, feats))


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


def _one_frame_inputs(avia: np.ndarray, mid: np.ndarray) -> ModelInputs:
    """model_inputs of one frame: the Avia's points and one kept Mid-360 cluster, a 64-point pad."""
    centroid = mid.mean(axis=0, keepdims=True) if len(mid) else np.zeros((1, 3), np.float32)
    return model_inputs([avia], [mid], [np.zeros(len(mid), np.int64)], [centroid],
                        [np.array([0.9], np.float32)], [np.zeros((0, 3), np.float32)], [None],
                        [np.zeros(0, np.int64)], ClusterParams(lidar_pad=64), Overflow())


def test_the_avia_points_keep_their_share_of_the_pad_beside_a_larger_kept_cluster():
    """Eight Avia points high above a kept 100-point Mid-360 cluster, a 64-point pad: one median
    over both would drop the Avia points as stray; each set reduced about its own median keeps
    all eight, first and counted, and the cluster's 56 points nearest its own median. With 100
    Avia points too, each gets half the pad."""
    rng = np.random.default_rng(3)
    mid = rng.normal([2.0, 0.0, 0.0], 0.2, (100, 3)).astype(np.float32)
    high = rng.normal([3.0, -2.0, 25.0], 0.2, (8, 3)).astype(np.float32)
    row = _one_frame_inputs(high, mid)
    assert row.lidar_count[0] == 64 and row.lidar_avia_count[0] == 8
    np.testing.assert_array_equal(row.lidar_points[0, :8], high)
    np.testing.assert_array_equal(row.lidar_points[0, 8:64], reduce_points(mid, 56))
    many = rng.normal([3.0, -2.0, 25.0], 0.2, (100, 3)).astype(np.float32)
    both = _one_frame_inputs(many, mid)
    assert both.lidar_count[0] == 64 and both.lidar_avia_count[0] == 32
    np.testing.assert_array_equal(both.lidar_points[0, :32], reduce_points(many, 32))
    alone = _one_frame_inputs(many, mid[:0])
    assert alone.lidar_avia_count[0] == 64  # no Mid-360 cluster kept: the Avia has the whole pad


def test_the_frames_whose_drone_cluster_the_filter_keeps_are_counted_beside_those_found():
    """Three frames: the drone's cluster (within label_distance_m of the truth) kept, dropped, then
    no cluster near the truth at all; a frame without truth counts in neither."""
    params = ClusterParams()
    drone, clutter = np.array([10.0, 0.0, 2.0]), np.array([-20.0, 5.0, 3.0])
    centroids = [np.array([clutter, drone + 0.2]), np.array([drone - 0.3]), np.array([clutter]), np.array([drone])]
    clusters = [FrameClusters(np.zeros(0, np.int64), np.zeros((len(c), 9), np.float32), c.astype(np.float32))
                for c in centroids]
    gt = np.tile(drone, (4, 1))
    seq = label_tracklets("s", None, np.arange(4, dtype=np.int64) * 100_000_000, clusters, gt,
                          np.array([True, True, True, False]), 0, 0, 0, params)
    assert seq.drone_cluster.tolist() == [1, 0, -1, -1] and seq.stats.frames_drone_cluster_found == 2
    keep = [np.array([0.9, 0.8], np.float32), np.array([0.1], np.float32), np.array([1.0], np.float32),
            np.array([1.0], np.float32)]
    assert frames_drone_cluster_kept(seq, keep, 0.5) == 1
    assert frames_drone_cluster_kept(seq, keep, 0.05) == 2


def test_the_filter_also_trains_on_the_flights_it_names_and_never_on_a_test_flight():
    splits = {"a_mavic3": "train", "day2-09_m300": "types", "day2-13_m300": "types", "day1_m300": "test"}
    assert filter_training_sequences(splits, ClusterFilterParams()) == {"a_mavic3"}
    assert filter_training_sequences(splits, ClusterFilterParams(also_train_on=("day2-09*",))) == \
        {"a_mavic3", "day2-09_m300"}
    with pytest.raises(ConfigError, match="test flight day1_m300"):
        filter_training_sequences(splits, ClusterFilterParams(also_train_on=("*_m300",)))


def test_flights_of_another_split_the_filter_trained_on_are_scored_apart_from_its_held_out_ones():
    params = ClusterParams(filter=ClusterFilterParams(also_train_on=("near*",)))
    drone = np.array([3.0, 0.0, 1.0])
    centroids = [np.array([drone]) for _ in range(3)]
    clusters = [FrameClusters(np.zeros(0, np.int64), np.zeros((1, 9), np.float32), c.astype(np.float32))
                for c in centroids]
    stamps = np.arange(3, dtype=np.int64) * 100_000_000
    seqs = [label_tracklets(name, None, stamps, clusters, np.tile(drone, (3, 1)), np.ones(3, bool), 0, 0, 0, params)
            for name in ("near", "far")]
    torch.manual_seed(0)
    metrics = apply_cluster_filter(ClusterLSTM(8, 1), seqs, {"near": "types", "far": "types"}, params).metrics
    assert sorted(metrics) == ["types", "types_trained_on"]
    assert metrics["types"].positives == metrics["types_trained_on"].positives == 1


# --- causal clustering (cluster.causal) -------------------------------------------------------------

def _clustered(frames: list[np.ndarray], stamps: np.ndarray, params: ClusterParams):
    """Per frame: foreground points, clusters and keep probabilities, as the cluster stage makes them."""
    static = static_background(frames, params)
    foreground, clusters = zip(*foreground_clusters(frames, static, params), strict=True)
    gt = np.zeros((len(frames), 3))
    seq = label_tracklets("s", None, stamps, list(clusters), gt, np.zeros(len(frames), bool), 0, 0, 0, params)
    torch.manual_seed(0)
    model = ClusterLSTM(8, 1)  # untrained: any fixed function of the features will do
    keep = apply_cluster_filter(model, [seq], {"s": "test"}, params).keep_probability["s"]
    return foreground, keep


def test_causal_clustering_never_reads_a_later_frame():
    """Frames after t replaced by others: with cluster.causal every output up to frame t is the
    same, bit for bit; the paper's whole-sequence map and whole-block tracklets do change."""
    world = preset_config(Preset.demo, seed=0, duration_s=12.0)
    sim = FlightSim(replace(world, lidar=replace(world.lidar, mid360_rows=HALF_MID360_ROWS)), 3)
    frames = [f.xyz[f.xyz.any(axis=1)] for f in sim.frames("mid360")]
    stamps = np.arange(len(frames), dtype=np.int64) * 100_000_000
    t = 75  # mid-window, mid-block
    rng = np.random.default_rng(1)
    other = frames[: t + 1] + [f + rng.normal(0, 2.0, f.shape) for f in frames[t + 1 :]]
    for causal in (True, False):
        params = ClusterParams(causal=causal, background=BackgroundParams(window_frames=10))
        (fg_a, keep_a), (fg_b, keep_b) = _clustered(frames, stamps, params), _clustered(other, stamps, params)
        same = all(np.array_equal(fg_a[f], fg_b[f]) and np.array_equal(keep_a[f], keep_b[f]) for f in range(t + 1))
        assert same == causal, f"causal={causal}"


def test_the_causal_background_is_learned_from_past_windows_only():
    wall = np.array([[10.0 + 0.2 * i, 0.0, 1.0] for i in range(50)])  # 10 m: larger than a drone
    frames = [wall.copy() for _ in range(100)]
    params = BackgroundParams(window_frames=10, static_min_windows=3)
    maps = causal_static_voxels(frames, params)
    assert len(maps[0]) == 0  # the first frame has no past
    assert all(len(m) > 0 for m in maps[1:])
    kept = [foreground_mask(f, m, params).sum() for f, m in zip(frames, maps, strict=True)]
    assert kept[0] == 50 and kept[1:] == [0] * 99  # the wall is clutter until the map has it: one frame
    one_window = replace(params, static_min_windows=1)
    np.testing.assert_array_equal(maps[5], static_voxels(frames[:5], one_window))  # the frames so far: one window
    np.testing.assert_array_equal(maps[-1], static_voxels(frames[:90], params))  # the windows before the last


def test_before_static_min_windows_the_causal_map_holds_what_every_window_so_far_held():
    """A wall seen from the start and a drone hovering 3 m beside it: from the second frame on
    the wall is background; the drone (compact, touching nothing) never is. A bird that crossed
    the first window only is not background in the second."""
    wall = np.array([[10.0 + 0.2 * i, 0.0, 1.0] for i in range(50)])
    drone = np.array([[10.0, 3.0, 1.0], [10.2, 3.0, 1.1], [10.1, 3.2, 1.0]])
    bird = np.array([[5.0, -4.0, 3.0]])
    frames = [np.concatenate([wall, drone, bird if f < 10 else np.zeros((0, 3))]) for f in range(40)]
    params = BackgroundParams(window_frames=10, static_min_windows=3)
    maps = causal_static_voxels(frames, params)
    kept = [foreground_mask(f, m, params) for f, m in zip(frames, maps, strict=True)]
    assert kept[0].sum() == 54  # no map before the second frame
    for k in kept[1:]:
        assert not k[:50].any() and k[50:53].all()  # the wall goes, the drone stays
    bird_voxels = voxel_keys(bird, params.voxel_m)
    assert all(k[53] for k in kept[:10])  # the bird in the first window: compact, never the map's
    assert not np.isin(bird_voxels, maps[19]).any() and not np.isin(bird_voxels, maps[39]).any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_sparse_compact_components_equal_the_dense_grid_ones(seed):
    """Walls, drone-sized blobs, diagonal chains (26-connected only through a corner) and lone
    voxels: the neighbour-pair graph finds the same compact voxels as labels on a dense grid."""
    rng = np.random.default_rng(seed)
    base = np.array([1 << 20] * 3)
    parts = [base + rng.integers(0, 60, (300, 3)),  # scattered: many lone voxels and small clumps
             base + np.stack([np.arange(40), np.zeros(40, int), np.zeros(40, int)], axis=1) + [0, 70, 0],  # a wall
             base + np.stack([np.arange(8)] * 3, axis=1) + [70, 0, 0],  # a corner-to-corner chain, extent 8
             base + rng.integers(0, 4, (30, 3)) + [0, 0, 70]]  # a drone-sized blob
    voxels = np.unique(np.concatenate(parts), axis=0)
    voxels = voxels[rng.permutation(len(voxels))]
    for extent in (0.0, 1.0, 3.0, 5.0, 8.0, 100.0):
        got = _compact_components(voxels, extent)
        want = np.zeros(len(voxels), bool) if extent <= 0 else compact_on_a_grid(voxels, extent)
        assert np.array_equal(got, want), extent
    assert 0 < _compact_components(voxels, 5.0).sum() < len(voxels)


def test_the_running_window_counts_give_the_recomputed_causal_maps():
    """The incremental map (counts merged once per finished window) equals, frame by frame, the map
    rebuilt from every past window: a wall, a drone that hovers then leaves, a walker, noise."""
    rng = np.random.default_rng(3)
    wall = np.array([[10.0 + 0.2 * i, 0.0, 1.0] for i in range(50)])
    frames = []
    for f in range(130):
        drone = np.array([[5.0, 5.0, 3.0]]) if f < 70 else np.array([[5.0 + 0.3 * (f - 70), 5.0, 3.0]])
        walker = np.array([[-8.0 + 0.1 * f, 2.0, 0.0]])
        noise = rng.uniform(-30, 30, (20, 3))
        frames.append(np.concatenate([wall + rng.normal(0, 0.05, wall.shape), drone, walker, noise]))
    for params in (BackgroundParams(window_frames=10, static_min_windows=3),
                   BackgroundParams(window_frames=7, static_min_windows=1, static_min_fraction=0.3, compact_m=0.0)):
        incremental, recomputed = causal_static_voxels(frames, params), causal_static_voxels_recomputed(frames, params)
        assert len(incremental) == len(recomputed) == len(frames)
        assert any(len(m) for m in incremental)
        for a, b in zip(incremental, recomputed, strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)


def _tracklet_sequence(seed: int) -> SequenceTracklets:
    """Random 9-D features on 40 frames, tracklets of 1 to 15 frames starting anywhere, gaps in some."""
    rng = np.random.default_rng(seed)
    tracklets, per_frame = [], [0] * 40
    for _ in range(25):
        start = int(rng.integers(0, 38))
        frames = sorted({start, *rng.integers(start, min(start + 20, 40), int(rng.integers(0, 15))).tolist()})
        tracklets.append(Tracklet(0, frames, [0] * len(frames)))
        for f in frames:
            tracklets[-1].clusters[frames.index(f)] = per_frame[f]
            per_frame[f] += 1
    features = [rng.normal(0, 2, (n, 9)).astype(np.float32) for n in per_frame]
    return SequenceTracklets("s", None, features, [np.zeros((n, 3)) for n in per_frame], tracklets,
                             np.full(len(tracklets), -1), None,  # type: ignore[arg-type]
                             np.full(len(per_frame), -1))


@pytest.mark.parametrize("layers", [1, 2])
def test_the_stepped_lstm_gives_every_prefix_probability(layers):
    """Each tracklet's LSTM state stepped once per frame gives, at every frame, the probability
    of the prefix ending there as the whole prefix rerun from its first frame does (1e-5)."""
    torch.manual_seed(layers)
    model = ClusterLSTM(16, layers)
    model.feature_mean.copy_(torch.linspace(-1, 1, 9))
    model.feature_std.copy_(torch.linspace(0.5, 2, 9))
    seq = _tracklet_sequence(layers)
    stepped = _tracklet_probabilities(model, seq, causal=True)
    for t, feats in enumerate(seq.tracklet_features()):
        rerun = drone_probability(model, [feats[: k + 1] for k in range(len(feats))])
        assert np.abs(stepped[t] - rerun).max() < 1e-5
    assert np.ptp(np.concatenate(stepped)) > 0.01  # the probabilities do differ between prefixes


def test_a_stepped_probability_never_depends_on_a_later_frame():
    """The same tracklets with every feature after frame 20 replaced: the probabilities of the
    frames up to 20 are the same, bit for bit, and the state of a finished tracklet is dropped."""
    torch.manual_seed(0)
    model = ClusterLSTM(8, 1)
    seq = _tracklet_sequence(5)
    rng = np.random.default_rng(9)
    later = [f if k <= 20 else rng.normal(0, 5, f.shape).astype(np.float32) for k, f in enumerate(seq.features)]
    a = _tracklet_probabilities(model, seq, causal=True)
    b = _tracklet_probabilities(model, replace(seq, features=later), causal=True)
    for t, tracklet in enumerate(seq.tracklets):
        early = np.array(tracklet.frames) <= 20
        assert np.array_equal(a[t][early], b[t][early])
        assert tracklet.frames[-1] <= 20 or not np.array_equal(a[t], b[t])
    prefixes = PrefixProbabilities(model)
    prefixes.step([0, 1], np.zeros((2, 9), np.float32), [False, True])
    assert list(prefixes.state) == [0]
