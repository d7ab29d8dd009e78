"""The live rows (issue 34, item 3): the test flights clustered causally with the offline stage's
filter (`cluster --causal --split test --filter`), and the causal trackers over them scored as
`<estimator>:live`, causal end to end."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.config import ClusterParams, ScoreParams
from pipeline.dataset import sequences_of, truth_mean
from pipeline.errors import ConfigError, InputError
from pipeline.evaluation.classical import classical_methods
from pipeline.evaluation.live import live_methods, live_test_frames, without_unmapped_clusters
from pipeline.evaluation.methods import LIVE_TRACKERS, Estimator, Form, MethodName
from pipeline.evaluation.scoring import score
from stages import cluster
from stages.formats.shards import load_split, read_manifest


@pytest.fixture(scope="module")
def live_shards(small_extracted, small_shards, tmp_path_factory):
    out = tmp_path_factory.mktemp("live") / "shards_live"
    summary = cluster.run(ClusterParams(workers=1, causal=True), small_extracted, out, quiet=True,
                          filter_dir=small_shards / "filter", only_splits=("test",))
    return out, summary


def test_the_live_shards_hold_the_test_flights_only_clustered_causally(live_shards, small_shards):
    out, summary = live_shards
    manifest = read_manifest(out)
    assert set(manifest.splits.values()) == {"test"} and {s.split for s in summary.sequences.values()} == {"test"}
    assert manifest.params["causal"] is True and not read_manifest(small_shards).params["causal"]
    assert manifest.filter.trained is False  # the offline stage's filter, applied
    live, offline = load_split(out, "test"), load_split(small_shards, "test")
    assert np.array_equal(live.sequence, offline.sequence) and np.array_equal(live.stamp_ns, offline.stamp_ns)


def test_a_split_that_params_do_not_name_is_a_config_error(small_extracted, small_shards, tmp_path):
    with pytest.raises(ConfigError, match="--split 'tst'"):
        cluster.run(ClusterParams(workers=1), small_extracted, tmp_path / "s", quiet=True,
                    filter_dir=small_shards / "filter", only_splits=("tst",))


def test_the_live_rows_are_causal_end_to_end_and_refuse_other_frames(live_shards, small_shards):
    live, batch = load_split(live_shards[0], "test"), load_split(small_shards, "test")
    prior = truth_mean(batch.gt_position_m.numpy(), batch.gt_valid.numpy())
    params = ScoreParams(bootstrap=ScoreParams().bootstrap.__class__(replicates=20))
    methods = live_methods(live_test_frames(live, batch, 0), prior, params)
    assert [m.name for m in methods] == [MethodName(t.estimator, Form.live) for t in LIVE_TRACKERS]
    offline = live_methods(batch, prior, params)  # the same builders over the offline shards
    assert any(not np.array_equal(a.position_m, b.position_m) for a, b in zip(methods, offline, strict=True))
    as_offline = [replace(m, clusters_causal=False, name=MethodName(m.name.estimator, Form.tracker)) for m in offline]
    constant = classical_methods(batch, sequences_of(batch), prior, params, MethodName(Estimator.constant))
    results = score(batch, methods + as_offline + constant, sequences_of(batch), params).methods
    for m in methods:
        assert results[str(m.name)].causal and results[str(m.name)].estimator_causal, m.name
    for m in as_offline:  # over the offline shards the same trackers are causal estimators only
        assert not results[str(m.name)].causal and results[str(m.name)].estimator_causal, m.name
    with pytest.raises(InputError, match="other test frames"):
        live_test_frames(live.select(np.arange(len(live) - 1)), batch, 0)


def test_the_live_rows_read_no_kept_cluster_before_the_causal_map_exists():
    """The causal clustering has no background map in a flight's first window: its kept clusters
    there are the unmasked static scene. Far static structure, the likelier cluster, kept only in
    the first 10 frames (the map's window), the drone from frame 5 on: the live rows never follow
    the structure, and before the drone's own first cluster after the window they hold the prior."""
    from tests.test_oracle import CLUTTER_M, DRONE_M, hover_with_clutter

    n, window = 40, 10
    live = hover_with_clutter(n)
    live.cluster_count[window:] = 1  # the map has learnt the structure: only the drone's cluster is kept ...
    live.clusters[window:, 0] = live.clusters[window:, 1]
    live.cluster_count[:5] = 1  # ... and before frame 5 only the structure is there
    unmapped = without_unmapped_clusters(live, window)
    assert unmapped.cluster_count[:window].tolist() == [0] * window
    assert np.array_equal(unmapped.cluster_count[window:], live.cluster_count[window:])
    assert not unmapped.lidar_mask[:window].any()  # no Avia points here, and no cluster points
    prior = np.zeros(3)
    params = ScoreParams(bootstrap=ScoreParams().bootstrap.__class__(replicates=20))
    truth = np.tile(DRONE_M, (n, 1))
    for m in live_methods(live_test_frames(live, live, window), prior, params):
        error_m = np.linalg.norm(m.position_m - truth, axis=1)
        clutter_m = np.linalg.norm(m.position_m - CLUTTER_M, axis=1)
        assert clutter_m.min() > 1.0, m.name  # never on the structure
        np.testing.assert_allclose(m.position_m[:window], np.tile(prior, (window, 1)), err_msg=str(m.name))
        assert error_m[window + 10:].max() < 0.3, (m.name, error_m)
    followed = live_methods(live_test_frames(live, live, 0), prior, params)  # reading them: the structure is followed
    assert any(np.linalg.norm(m.position_m[:window] - CLUTTER_M, axis=1).min() < 0.5 for m in followed)


def test_score_reads_the_frames_without_a_causal_map_from_the_live_shards(live_shards):
    """The live shards' manifest says the background map was on: the first frame had no past."""
    from stages.score import _causal_test_split

    live, map_frames = _causal_test_split(live_shards[0], "test")
    assert ClusterParams().background.enabled and map_frames == 1 and len(live)


def test_a_causal_map_exists_from_every_flights_second_frame():
    """Static structure seen in frame 0 is the map's from frame 1 on: the only frame without a map
    is the first, the one the live rows read no kept cluster in."""
    from pipeline.cluster.background import causal_static_voxels, crop, unmapped_frames, voxel_keys

    params = ClusterParams().background
    wall = np.stack(np.meshgrid(np.arange(20.0, 30.0, 0.1), [5.0], np.arange(0.0, 4.0, 0.1)), -1).reshape(-1, 3)
    frames = [wall.astype(np.float32)] * (params.window_frames + 5)
    maps = causal_static_voxels(frames, params)
    wall_keys = np.unique(voxel_keys(wall[crop(wall, params)], params.voxel_m))
    assert unmapped_frames(params) == 1 and not len(maps[0])
    assert all(np.isin(wall_keys, m).all() for m in maps[1:])
