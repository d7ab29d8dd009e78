"""The UG2+ challenge layout (stages/formats/challenge.py) written from the world: it reads back
through extract to the frames of the bag form of the same flight, and what the files lack
(Doppler, intensity, point times) is null after extract and flagged in the shards."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.config import (
    CHALLENGE_CLASS_IDS,
    BagFormat,
    ClusterFilterParams,
    ClusterParams,
    Compression,
    ExtractParams,
    Preset,
    SynthFormat,
)
from pipeline.synth.config import preset_config
from pipeline.synth.flight import Pattern
from stages import cluster, extract, synth
from stages.formats.challenge import microseconds
from stages.formats.shards import load_split
from stages.formats.world_truth import read_world_truth, truth_file


def _world():
    """Two short challenge sequences near the rig (train with truth, val without), sparse rows."""
    world = preset_config(Preset.challenge, duration_s=3.0)
    flights = tuple(replace(f, pattern=Pattern.close_hover, window=0.0) for f in world.flights
                    if f.name in ("train-seq0003", "val-seq0001"))
    lidar = replace(world.lidar, mid360_rows=96 * 20, avia_rows=1200)
    return replace(world, flights=flights, lidar=lidar, gt=replace(world.gt, start_delay_s=0.5, end_early_s=0.3,
                                                                   gap_s=0.5))


@pytest.fixture(scope="module")
def both_forms(tmp_path_factory):
    root = tmp_path_factory.mktemp("challenge")
    world = _world()
    synth.run_world(world, root / "folders", fmt=SynthFormat.challenge, compression=Compression.none, workers=1,
                    quiet=True)
    synth.run_world(world, root / "bags", fmt=BagFormat.ros1, compression=Compression.none, workers=1, quiet=True)
    params = ExtractParams(class_ids=dict(CHALLENGE_CLASS_IDS))
    extract.run(params, [root / "folders"], root / "from_folders", quiet=True)
    extract.run(params, [root / "bags"], root / "from_bags", quiet=True)
    return root


def test_the_layout_is_the_releases(both_forms):
    train, val = both_forms / "folders" / "train" / "seq0003", both_forms / "folders" / "val" / "seq0001"
    assert sorted(p.name for p in train.iterdir()) == ["class", "ground_truth", "lidar_360", "livox_avia",
                                                       "radar_enhance_pcl"]
    assert sorted(p.name for p in val.iterdir()) == ["lidar_360", "livox_avia", "radar_enhance_pcl"]
    lidar = sorted((train / "lidar_360").glob("*.npy"))
    first = np.load(lidar[0])
    assert first.dtype == np.float64 and first.shape == (96 * 20, 3) and (~first.any(axis=1)).any()  # zero rows kept
    assert all(len(p.stem.split(".")[1]) == 6 for p in lidar)  # seconds.microseconds
    radar = [np.load(p) for p in sorted((train / "radar_enhance_pcl").glob("*.npy"))]
    assert any(r.shape == (0,) for r in radar) and all(r.shape == (0,) or r.shape[1] == 3 for r in radar)
    gt = np.load(sorted((train / "ground_truth").glob("*.npy"))[0])
    cls = np.load(sorted((train / "class").glob("*.npy"))[0])
    assert gt.shape == (3,) and gt.dtype == np.float64 and cls.dtype == np.int64
    assert cls.tolist() == [CHALLENGE_CLASS_IDS["phantom4"]]


def test_challenge_folders_read_back_to_the_frames_of_the_bags(both_forms):
    for name in ("train-seq0003", "val-seq0001"):
        folder = pq.read_table(both_forms / "from_folders" / f"{name}.parquet").to_pylist()
        bag = pq.read_table(both_forms / "from_bags" / f"{name}.parquet").to_pylist()
        assert len(folder) == len(bag) > 20
        for a, b in zip(folder, bag, strict=True):
            assert a["stamp_ns"] == microseconds(b["stamp_ns"])
            for modality in ("mid360", "avia", "radar"):
                assert a[f"{modality}_valid"] == b[f"{modality}_valid"]
                np.testing.assert_array_equal(a[f"{modality}_xyz"], b[f"{modality}_xyz"])
            # the files carry xyz only: what they lack is null, never zeros
            assert a["radar_doppler"] is None and a["mid360_intensity"] is None and a["mid360_time_offset_ns"] is None
            assert b["radar_valid"] is False or b["radar_doppler"] is not None
            if name.startswith("train") and a["gt_valid"] and b["gt_valid"]:
                np.testing.assert_allclose([a["gt_x_m"], a["gt_y_m"], a["gt_z_m"]],
                                           [b["gt_x_m"], b["gt_y_m"], b["gt_z_m"]], atol=2e-3)
        assert name.startswith("train") or not any(r["gt_valid"] for r in folder)
        stamps, position, _, _ = read_world_truth(truth_file(both_forms / "folders" / "world_truth", name))
        assert stamps.tolist() == [r["stamp_ns"] for r in folder]  # the truth at every frame, as extract sees it
        assert np.isfinite(position).all()


def test_a_challenge_frames_doppler_is_null_in_the_shards(both_forms, tmp_path):
    params = ClusterParams(workers=1, splits={"train": ["train-*"], "val": ["val-*"]},
                           filter=ClusterFilterParams(epochs=5))
    cluster.run(params, both_forms / "from_folders", tmp_path / "folders", quiet=True)
    cluster.run(params, both_forms / "from_bags", tmp_path / "bags", quiet=True)
    folders, bags = load_split(tmp_path / "folders", "train"), load_split(tmp_path / "bags", "train")
    assert not folders.radar_doppler_known.any() and (folders.radar_doppler == 0).all()
    assert bags.radar_doppler_known.all()
