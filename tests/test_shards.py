"""The shards (stages/formats/shards.py): exact round trips, deterministic bytes, verify (stages/verify.py),
clear errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from pipeline.config import ClusterFilterParams, ClusterParams
from pipeline.errors import FormatError
from stages import cluster, verify
from stages.cli import app
from stages.formats.shards import load_split, read_manifest


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_shards_round_trip_to_tensors_exactly(small_shards, small_extracted):
    manifest = read_manifest(small_shards)
    batch = load_split(small_shards, "test")
    assert batch.lidar_points.shape[1:] == (manifest.lidar_pad, 3)
    assert (batch.lidar_points[~batch.lidar_mask] == 0).all() and (batch.radar_points[~batch.radar_mask] == 0).all()
    batch.lidar_points[0, 0, 0] = 1.0  # writable (copied out of Arrow's read-only buffers)
    path = small_shards / next(e.path for e in manifest.shards if e.split == "test")
    table = pq.read_table(path)
    extracted = pq.read_table(small_extracted / f"{table['sequence'][0].as_py()}.parquet")
    row = 3
    radar = np.asarray(extracted["radar_xyz"][row].as_py(), np.float32).reshape(-1, 3)
    fresh = load_split(small_shards, "test")
    assert fresh.radar_mask[row].sum() == len(radar)
    np.testing.assert_array_equal(fresh.radar_points[row, : len(radar)].numpy(), radar)
    gt_valid = extracted["gt_valid"].to_numpy(zero_copy_only=False)
    assert fresh.gt_valid.numpy().tolist() == gt_valid.tolist()
    assert torch.equal(fresh.gt_position_m[torch.from_numpy(gt_valid)],
                       torch.tensor(np.stack([extracted[f"gt_{a}_m"].to_numpy(zero_copy_only=False)[gt_valid]
                                              for a in "xyz"], 1), dtype=torch.float32))


def test_shard_dataset_batches_through_a_dataloader(small_shards):
    from pipeline.dataset import ShardDataset

    batch = load_split(small_shards, "train")
    loader = torch.utils.data.DataLoader(ShardDataset(batch), batch_size=32, shuffle=False)
    first = next(iter(loader))
    assert first["lidar_points"].shape == (32, *batch.lidar_points.shape[1:])
    assert first["lidar_mask"].dtype == torch.bool
    assert torch.equal(first["lidar_points"], batch.lidar_points[:32])
    assert torch.equal(first["gt_position_m"], batch.gt_position_m[:32])
    assert sum(len(b["gt_position_m"]) for b in loader) == len(batch)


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
    assert "tracks" in manifest["params"] and "tracklets" not in manifest["params"]  # the format's key, bytes kept


def test_verify_passes_and_names_each_difference(small_shards, tmp_path):
    assert verify.run(small_shards) == []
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
    assert any("missing" in p and gone.name in p for p in verify.run(missing))
    extra = _copy(small_shards, tmp_path / "extra")
    shutil.copy(sorted(extra.rglob("*.parquet"))[0], extra / "test" / "stray-00000.parquet")
    assert any("extra shard" in p and "stray" in p for p in verify.run(extra))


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
