"""Data-parallel training (pipeline/learning/distributed.py): how an epoch is dealt to the ranks, that
ranks stay bit-identical, that a process of one trains exactly as one process did before, and
the stage and command around it. Every process group here is gloo on CPU with two ranks."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch
from typer.testing import CliRunner

from pipeline.config import FusionConfig, TemporalConfig, TrainParams, Variant
from pipeline.dataset import ModelInputs, SampleBatch
from pipeline.errors import ConfigError, InputError
from pipeline.learning.distributed import ProcessRank, rank_from_env, rank_slice, spawn
from pipeline.learning.model import FusionNet
from pipeline.learning.train import train
from pipeline.records import FilterRecord, Overflow, SchemaField, ShardManifest
from pipeline.schema import MAX_CLUSTERS, MODEL_CONFIG, SHARD_FORMAT, SHARD_VERSION, shard_schema
from stages import train as train_stage
from stages.cli import app
from stages.formats.models import load_model
from stages.formats.shards import shard_rows, write_manifest, write_shards
from stages.kernels import cpu_vendor
from tests.pinned_training import PINNED_ENV, pinned_digests

LIDAR_PAD, RADAR_PAD = 12, 6
SMALL = FusionConfig(width=32, head_hidden=16, attention="token", uncertainty=True, radar_motion=True, dropout=0.0)


def tiny_batch(n: int, seed: int = 0, radar_every: int = 3) -> SampleBatch:
    """`n` frames around one drone; every frame has ground truth and LiDAR, only every
    `radar_every`-th has radar points (the rest run the radar branch on padding alone)."""
    rng = np.random.default_rng(seed)
    target = rng.normal([10.0, 5.0, 6.0], 3.0, (n, 3)).astype(np.float32)
    lidar_count = rng.integers(1, LIDAR_PAD + 1, n)
    radar_count = np.where(np.arange(n) % radar_every == 0, rng.integers(1, RADAR_PAD + 1, n), 0)
    lidar_mask = np.arange(LIDAR_PAD)[None] < lidar_count[:, None]
    radar_mask = np.arange(RADAR_PAD)[None] < radar_count[:, None]
    lidar = (target[:, None] + rng.normal(0, 0.3, (n, LIDAR_PAD, 3))) * lidar_mask[..., None]
    radar = (target[:, None] + rng.normal(0, 0.8, (n, RADAR_PAD, 3))) * radar_mask[..., None]
    stamps = np.arange(n, dtype=np.int64) * 100_000_000
    return SampleBatch(
        lidar_points=torch.from_numpy(lidar.astype(np.float32)), lidar_mask=torch.from_numpy(lidar_mask),
        lidar_avia_count=torch.zeros(n, dtype=torch.int64),
        radar_points=torch.from_numpy(radar.astype(np.float32)), radar_mask=torch.from_numpy(radar_mask),
        radar_doppler=torch.from_numpy((rng.normal(0, 2, (n, RADAR_PAD)) * radar_mask).astype(np.float32)),
        radar_age_s=torch.from_numpy((rng.uniform(0, 0.5, (n, RADAR_PAD)) * radar_mask).astype(np.float32)),
        radar_doppler_known=torch.ones(n, dtype=torch.bool),
        gt_position_m=torch.from_numpy(target), gt_valid=torch.ones(n, dtype=torch.bool),
        gt_velocity_mps=torch.zeros(n, 3), clusters=torch.zeros(n, MAX_CLUSTERS, 4),
        cluster_count=torch.zeros(n, dtype=torch.int64), stamp_ns=stamps, gt_stamp_ns=stamps.copy(),
        sequence=np.array(["seq"] * n, dtype=object), drone=np.array(["mavic3"] * n, dtype=object),
        class_id=np.zeros(n, np.int16))


def _assert_same_weights(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for name in sa:
        assert torch.equal(sa[name], sb[name]), name


# --- dealing an epoch ---------------------------------------------------------------------------


@pytest.mark.parametrize("samples", [1, 2, 7, 10, 33])
@pytest.mark.parametrize("size", [1, 2, 3, 4])
def test_every_sample_is_dealt_and_every_rank_takes_as_many_steps(samples, size):
    order = torch.randperm(samples, generator=torch.Generator().manual_seed(samples))
    shares = [rank_slice(order, ProcessRank(rank, size, rank)) for rank in range(size)]
    per_rank = -(-samples // size)
    assert [len(s) for s in shares] == [per_rank] * size  # the same steps on every rank: no hung collective
    dealt = torch.stack(shares, dim=1).reshape(-1)  # round-robin, as DistributedSampler deals
    assert set(dealt.tolist()) == set(range(samples))
    padding = per_rank * size - samples
    assert dealt[:samples].tolist() == order.tolist()  # the order itself, then repeats from its start
    assert dealt[samples:].tolist() == order.repeat(size)[:padding].tolist()
    if size == 1:
        assert shares[0] is order  # a process of one: untouched


def test_every_epoch_deals_a_new_order_the_same_on_every_rank_and_every_run():
    """The ranks draw each epoch's permutation from generators seeded alike (the counterpart
    of DistributedSampler.set_epoch): together they cover the epoch, a new epoch deals anew,
    and a rerun deals the same epochs again."""
    def epochs(rank: int, size: int = 2, samples: int = 9) -> list[list[int]]:
        generator = torch.Generator().manual_seed(0)
        return [rank_slice(torch.randperm(samples, generator=generator), ProcessRank(rank, size, rank)).tolist()
                for _ in range(3)]

    rank0, rank1 = epochs(0), epochs(1)
    for a, b in zip(rank0, rank1, strict=True):
        assert len(a) == len(b) == 5 and set(a) | set(b) == set(range(9))
    assert rank0[0] != rank0[1] != rank0[2]
    assert epochs(0) == rank0 and epochs(1) == rank1


def test_the_world_comes_from_torchruns_environment():
    assert rank_from_env({}) == ProcessRank() and not ProcessRank().distributed
    torchrun = {"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "MASTER_ADDR": "h", "MASTER_PORT": "29500"}
    assert rank_from_env(torchrun) == ProcessRank(rank=3, size=4, local_rank=1)
    assert rank_from_env({"RANK": "0", "WORLD_SIZE": "1", "LOCAL_RANK": "0"}) == ProcessRank()  # no rendezvous needed
    for broken in ({"RANK": "0"}, {**torchrun, "RANK": "4"}, {**torchrun, "WORLD_SIZE": "two"},
                   {k: v for k, v in torchrun.items() if k != "MASTER_PORT"}):
        with pytest.raises(ConfigError, match="environment"):
            rank_from_env(broken)


# --- training -----------------------------------------------------------------------------------


# The stages' portable kernels (stages/kernels.py) fix every instruction-set choice but one that
# stays with the vendor: MKL's SGEMM gives other last bits on an Intel Xeon and an AMD EPYC under
# the same settings (stages/kernels.py says what was measured), so the digests are pinned per
# vendor, each measured on such a CPU. `python tests/pinned_training.py` prints them on this one.
# sha256 (first 16 hex digits) of the state dicts that one process trains under PINNED_ENV.
# They were checked against a frozen copy of the loop from before data parallelism (commit 60576bb)
# at commit 34afadc, which these digests replaced; re-pinned once since, when the radar features
# gained the Doppler-known channel (a wider first layer: other initial weights), no other change.
PINNED_WEIGHTS = {
    "GenuineIntel": {"token": "1f54c52145d4bed3", "paper": "d1ae3865de47ae63"},  # Xeon, AVX-512 (2360fe1)
    "AuthenticAMD": {"token": "e4df34f470d2d458", "paper": "e878a71ed19f4e1c"},  # EPYC, AVX2, no AVX-512
}


def test_one_process_trains_to_the_pinned_weights():
    """One process (no process group, or a group of one) trains bit for bit as before data
    parallelism: the same weights, digest for digest, under portable kernels."""
    vendor = cpu_vendor()
    if vendor not in PINNED_WEIGHTS:
        pytest.skip(f"no digest measured on a {vendor or 'unknown'} CPU yet: pin the output of "
                    "`python tests/pinned_training.py` here")
    runs = pinned_digests(PINNED_ENV)
    assert [(attention, digest) for attention, digest, _ in runs] == [
        (a, PINNED_WEIGHTS[vendor][a]) for a in ("token", "token", "paper", "paper")]


@pytest.mark.distributed
def test_two_ranks_end_bit_identical_and_train_as_one_process_with_twice_the_batch():
    """Random turns, the uncertainty head, radar-less steps and a validation set (scored on rank
    0, its RMSE sent to rank 1, which must keep the same epoch). Rank r of step k holds every
    second sample of one process's step k with twice the batch, and its turn angles, so with
    averaged gradients the two agree up to float rounding."""
    params = TrainParams(epochs=3, batch_size=4, augment_yaw=True, threads=1)
    batch, validation = tiny_batch(24), tiny_batch(12, seed=1)
    rank0, rank1 = spawn(train, 2, "cpu", batch, validation, SMALL, params)
    _assert_same_weights(rank0.model, rank1.model)
    assert rank0.curve == rank1.curve and rank0.best_epoch == rank1.best_epoch
    one = train(batch, validation, SMALL, replace(params, batch_size=8))
    for name, value in one.model.state_dict().items():
        torch.testing.assert_close(rank0.model.state_dict()[name], value, rtol=1e-4, atol=1e-5)
    assert [c.train_loss for c in rank0.curve] == pytest.approx([c.train_loss for c in one.curve], rel=1e-4)
    assert rank0.best_epoch == one.best_epoch


@pytest.mark.distributed
def test_a_rank_without_radar_and_one_without_lidar_in_the_same_step():
    """Two samples, two ranks: every step one rank's batch has no radar point and the other's
    no LiDAR point. The skipped branch still runs on padding, so every parameter gets a
    gradient on every rank (else DDP: "Expected to have finished reduction")."""
    batch = tiny_batch(2, radar_every=2)  # sample 0: LiDAR and radar; sample 1: LiDAR only
    batch.lidar_mask[0], batch.lidar_points[0] = False, 0.0  # sample 0: radar only
    params = TrainParams(epochs=3, batch_size=1, threads=1)
    for config in (SMALL, replace(SMALL, attention="paper")):
        rank0, rank1 = spawn(train, 2, "cpu", batch, None, config, params)
        _assert_same_weights(rank0.model, rank1.model)


@pytest.mark.distributed
def test_a_typed_error_in_the_ranks_is_raised_as_itself():
    no_truth = tiny_batch(4)
    no_truth.gt_valid[:] = False
    with pytest.raises(InputError, match="no trainable samples"):
        spawn(train, 2, "cpu", no_truth, None, SMALL, TrainParams(epochs=1, threads=1))


# --- the stage and the command ------------------------------------------------------------------


def _write_shards(batch: SampleBatch, shards_dir: Path, split_of: dict[str, slice]) -> None:
    """`batch` as shards of one sequence per split, with a manifest, as cluster writes them."""
    entries = []
    for split, rows in split_of.items():
        part = batch.select(torch.arange(len(batch))[rows])
        n = len(part)
        carried = pa.table({
            "sequence": pa.array([f"{split}-seq"] * n), "frame_index": pa.array(np.arange(n, dtype=np.int32)),
            "stamp_ns": pa.array(part.stamp_ns), "drone": pa.array(part.drone.tolist(), pa.string()),
            "class_id": pa.array(part.class_id), "gt_valid": pa.array(part.gt_valid.numpy()),
            "gt_stamp_ns": pa.array(part.gt_stamp_ns),
            **{f"gt_{a}_m": pa.array(part.gt_position_m[:, k].double().numpy()) for k, a in enumerate("xyz")},
            **{f"gt_v{a}_mps": pa.array(part.gt_velocity_mps[:, k].double().numpy()) for k, a in enumerate("xyz")},
        })
        inputs = ModelInputs(
            lidar_points=part.lidar_points.numpy(), lidar_count=part.lidar_mask.sum(1).numpy().astype(np.int16),
            lidar_avia_count=part.lidar_avia_count.numpy().astype(np.int16), radar_points=part.radar_points.numpy(),
            radar_doppler=part.radar_doppler.numpy(), radar_age_s=part.radar_age_s.numpy(),
            radar_doppler_known=part.radar_doppler_known.numpy(),
            radar_count=part.radar_mask.sum(1).numpy().astype(np.int16), clusters=part.clusters.numpy(),
            cluster_count=part.cluster_count.numpy().astype(np.int8))
        rows_table = shard_rows(carried, split, inputs, LIDAR_PAD, RADAR_PAD)
        entries += write_shards(rows_table, f"{split}-seq", split, shards_dir, LIDAR_PAD, RADAR_PAD, "test")
    write_manifest(shards_dir, ShardManifest(
        format=SHARD_FORMAT, format_version=SHARD_VERSION,
        schema=[SchemaField(f.name, str(f.type)) for f in shard_schema(LIDAR_PAD, RADAR_PAD)],
        lidar_pad=LIDAR_PAD, radar_pad=RADAR_PAD, max_clusters=MAX_CLUSTERS, params={}, params_hash="test",
        inputs={}, splits={f"{split}-seq": split for split in split_of}, shards=entries, overflow=Overflow(),
        filter=FilterRecord(files={}, metrics={})))


@pytest.mark.distributed
def test_the_train_stage_in_two_processes_writes_one_model_that_records_them(tmp_path):
    shards_dir, model_dir = tmp_path / "shards", tmp_path / "models" / "tiny"
    _write_shards(tiny_batch(28), shards_dir, {"train": slice(0, 20), "val": slice(20, 28)})
    variant = Variant("tiny", SMALL, TrainParams(epochs=2, batch_size=4, threads=1))
    summary = train_stage.run(variant, shards_dir, model_dir, quiet=True, nproc=2)
    assert summary.world_size == 2 and summary.samples == 20 and summary.validation_samples == 8
    assert "in 2 processes" in summary.lines()[0]
    model, record = load_model(model_dir)
    assert record.world_size == 2 and record.best_epoch == summary.best_epoch
    assert json.loads((model_dir / MODEL_CONFIG).read_text())["world_size"] == 2
    assert sorted(p.name for p in model_dir.parent.iterdir() if not p.name.startswith(".")) == ["tiny"]
    assert isinstance(model, FusionNet)


def test_only_the_per_frame_network_trains_in_several_processes(tmp_path, monkeypatch):
    temporal = Variant("temporal_offline", SMALL, TrainParams(), temporal=TemporalConfig())
    with pytest.raises(ConfigError, match="only the per-frame fusion network"):
        train_stage.run(temporal, tmp_path, tmp_path / "model", nproc=2)
    for name, value in {"RANK": "0", "WORLD_SIZE": "2", "LOCAL_RANK": "0", "MASTER_ADDR": "127.0.0.1",
                        "MASTER_PORT": "1"}.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(ConfigError, match="under torchrun"):
        train_stage.run(Variant("tiny", SMALL), tmp_path, tmp_path / "model", nproc=2)
    with pytest.raises(ConfigError, match="only the per-frame fusion network"):
        train_stage.run(temporal, tmp_path, tmp_path / "model")


def test_train_help_lists_nproc():
    result = CliRunner().invoke(app, ["train", "--help"])
    assert result.exit_code == 0 and "--nproc" in result.output
