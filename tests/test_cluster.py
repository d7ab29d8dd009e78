"""cluster: the drone is found and kept, distractors rejected; shards exact, padded, verified."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from pipeline.cluster.background import foreground_mask, static_voxels
from pipeline.cluster.clusters import cluster_features, cluster_frame
from pipeline.cluster.lstm_filter import drone_probability, train_filter
from pipeline.cluster.tracks import build_tracks, track_features
from pipeline.config import BackgroundParams, ClusterFilterParams, ClusterParams, HdbscanParams, Preset, TrackParams
from pipeline.errors import FormatError
from pipeline.padding import pad, reduce_points
from pipeline.synth.config import preset_config
from pipeline.synth.world import FlightSim, Source
from stages import cluster
from stages.cli import app
from stages.formats.shards import load_split, read_manifest, verify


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
    # close flights, so that enough frames carry a drone cluster to measure rates on
    world = replace(world, flights=tuple(replace(f, distance_m=(3.0, 12.0), height_m=(2.0, 8.0))
                                         for f in world.flights))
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


def test_shards_round_trip_to_tensors_exactly(small_shards, small_extracted):
    manifest = read_manifest(small_shards)
    batch = load_split(small_shards, "test")
    assert batch.lidar.shape[1:] == (manifest.lidar_pad, 3)
    assert (batch.lidar[~batch.lidar_mask] == 0).all() and (batch.radar[~batch.radar_mask] == 0).all()
    batch.lidar[0, 0, 0] = 1.0  # writable (copied out of Arrow's read-only buffers)
    path = small_shards / next(e.path for e in manifest.shards if e.split == "test")
    table = pq.read_table(path)
    extracted = pq.read_table(small_extracted / f"{table['sequence'][0].as_py()}.parquet")
    row = 3
    radar = np.asarray(extracted["radar_xyz"][row].as_py(), np.float32).reshape(-1, 3)
    fresh = load_split(small_shards, "test")
    assert fresh.radar_mask[row].sum() == len(radar)
    np.testing.assert_array_equal(fresh.radar[row, : len(radar)].numpy(), radar)
    gt_valid = extracted["gt_valid"].to_numpy(zero_copy_only=False)
    assert fresh.gt_valid.numpy().tolist() == gt_valid.tolist()
    assert torch.equal(fresh.target[torch.from_numpy(gt_valid)],
                       torch.tensor(np.stack([extracted[f"gt_{a}_m"].to_numpy(zero_copy_only=False)[gt_valid]
                                              for a in "xyz"], 1), dtype=torch.float32))


def test_shard_dataset_batches_through_a_dataloader(small_shards):
    from pipeline.dataset import ShardDataset

    batch = load_split(small_shards, "train")
    loader = torch.utils.data.DataLoader(ShardDataset(batch), batch_size=32, shuffle=False)
    first = next(iter(loader))
    assert first["lidar"].shape == (32, *batch.lidar.shape[1:]) and first["lidar_mask"].dtype == torch.bool
    assert torch.equal(first["lidar"], batch.lidar[:32]) and torch.equal(first["target"], batch.target[:32])
    assert sum(len(b["target"]) for b in loader) == len(batch)


def test_two_runs_give_identical_shards_and_manifest(small_extracted, small_shards, tmp_path):
    again = tmp_path / "again"
    cluster.run(ClusterParams(workers=2, filter=ClusterFilterParams(epochs=20)), small_extracted, again,
                quiet=True)
    a = {p.relative_to(small_shards): p.read_bytes() for p in sorted(small_shards.rglob("*")) if p.is_file()}
    b = {p.relative_to(again): p.read_bytes() for p in sorted(again.rglob("*")) if p.is_file()}
    assert a.keys() == b.keys() and a == b
    manifest = json.loads((small_shards / "manifest.json").read_text())
    assert set(manifest["splits"].values()) == {"train", "test"}
    assert manifest["filter"]["metrics"]["test"]["tracks"] > 0


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_verify_passes_and_names_each_difference(small_shards, tmp_path):
    assert verify(small_shards) == []
    runner = CliRunner()
    assert runner.invoke(app, ["verify", str(small_shards)]).exit_code == 0
    flipped = _copy(small_shards, tmp_path / "flipped")
    shard = sorted(flipped.rglob("*.parquet"))[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    result = runner.invoke(app, ["verify", str(flipped)])
    assert result.exit_code == FormatError.exit_code and shard.name in result.stderr and "sha256" in result.stderr
    missing = _copy(small_shards, tmp_path / "missing")
    gone = sorted(missing.rglob("*.parquet"))[0]
    gone.unlink()
    assert any("missing" in p and gone.name in p for p in verify(missing))
    extra = _copy(small_shards, tmp_path / "extra")
    shutil.copy(sorted(extra.rglob("*.parquet"))[0], extra / "test" / "stray-00000.parquet")
    assert any("extra shard" in p and "stray" in p for p in verify(extra))


def test_wrong_version_and_corrupt_shards_give_clear_errors(small_shards, tmp_path):
    old = _copy(small_shards, tmp_path / "old")
    manifest = json.loads((old / "manifest.json").read_text())
    manifest["format_version"] = 0
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(FormatError, match=r"version 0.*mmaud-pipe cluster"):
        load_split(old, "test")
    broken = _copy(small_shards, tmp_path / "broken")
    shard = sorted((broken / "test").glob("*.parquet"))[0]
    shard.write_bytes(shard.read_bytes()[:200])
    with pytest.raises(FormatError, match=shard.name):
        load_split(broken, "test")
