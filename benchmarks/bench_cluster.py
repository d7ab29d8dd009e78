"""cluster: ms per full-density Mid-360 frame, chosen pre-processing + HDBSCAN vs plain HDBSCAN
on the raw frame (one core, same frames, same run); and the shard loader's samples/s vs what
training consumes.

    python benchmarks/bench_cluster.py [--frames 40]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from benchmarks.common import OUT, report
from pipeline.cluster.background import foreground_mask, static_voxels
from pipeline.cluster.clusters import cluster_frame
from pipeline.config import BackgroundParams, FusionConfig, HdbscanParams, Modalities, Preset, TrainParams
from pipeline.learning.train import train, trainable
from pipeline.synth.config import preset_config
from pipeline.synth.world import FlightSim, Source
from stages.formats.shards import batch_from_table


def frames_full_density(n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    world = preset_config(Preset.full, seed=0, duration_s=n / 10 + 1)
    sim = FlightSim(world, 1)
    out, src = [], []
    for k, f in enumerate(sim.frames("mid360")):
        if k >= n:
            break
        keep = f.xyz.any(axis=1)
        out.append(f.xyz[keep])
        src.append(f.source[keep])
    return out, src


def bench_clustering(n_frames: int, raw_frames: int) -> dict:
    frames, sources = frames_full_density(n_frames)
    bg, hp = BackgroundParams(), HdbscanParams()
    cluster_frame(frames[0][:500], hp)  # import / first-call cost out of the timing
    start = time.perf_counter()
    static = static_voxels(frames, bg)
    found = 0
    for pts, src in zip(frames, sources, strict=True):
        keep = foreground_mask(pts, static, bg)
        c = cluster_frame(pts[keep], hp)
        found += any((src[keep][c.labels == k] == Source.drone).mean() > 0.5 for k in range(len(c.features)))
    chosen_ms = (time.perf_counter() - start) / len(frames) * 1e3
    start = time.perf_counter()
    found_raw = 0
    for pts, src in zip(frames[:raw_frames], sources[:raw_frames], strict=True):
        c = cluster_frame(pts, hp)
        found_raw += any((src[c.labels == k] == Source.drone).mean() > 0.5 for k in range(len(c.features)))
    raw_ms = (time.perf_counter() - start) / raw_frames * 1e3
    drone_frames = sum(int((s == Source.drone).sum() >= 3) for s in sources)
    return {"frames": len(frames), "points_per_frame": int(np.mean([len(f) for f in frames])),
            "chosen_ms_per_frame": round(chosen_ms, 2), "plain_hdbscan_ms_per_frame": round(raw_ms, 1),
            "speedup": round(raw_ms / chosen_ms, 1), "frames_with_3plus_drone_hits": drone_frames,
            "drone_cluster_frames_chosen": int(found), f"drone_cluster_frames_plain_first_{raw_frames}": int(found_raw)}


def bench_loader_vs_training() -> dict:
    import pyarrow as pa

    from pipeline.schema import MAX_CLUSTERS, shard_schema

    n, lidar_pad, radar_pad = 4096, 64, 32
    rng = np.random.default_rng(0)

    def fixed(values: np.ndarray, width: int) -> pa.Array:
        buffer = pa.py_buffer(values.astype("<f4").tobytes())
        return pa.FixedSizeBinaryArray.from_buffers(pa.binary(width), n, [None, buffer])

    counts_l = rng.integers(1, 40, n).astype(np.int16)
    counts_r = rng.integers(0, 6, n).astype(np.int16)
    lidar = rng.normal(10, 1, (n, lidar_pad, 3)) * (np.arange(lidar_pad)[None, :, None] < counts_l[:, None, None])
    radar = rng.normal(10, 1, (n, radar_pad, 3)) * (np.arange(radar_pad)[None, :, None] < counts_r[:, None, None])
    schema = shard_schema(lidar_pad, radar_pad)
    cols = {"sequence": pa.array(["s"] * n), "frame_index": pa.array(np.arange(n, dtype=np.int32)),
            "stamp_ns": pa.array(np.arange(n, dtype=np.int64) * 100_000_000), "split": pa.array(["train"] * n),
            "drone": pa.array(["m300"] * n), "class_id": pa.array(np.zeros(n, np.int16)),
            "gt_valid": pa.array(np.ones(n, bool)), "gt_stamp_ns": pa.array(np.arange(n, dtype=np.int64)),
            "gt_x_m": pa.array(np.full(n, 10.0)), "gt_y_m": pa.array(np.full(n, 10.0)),
            "gt_z_m": pa.array(np.full(n, 10.0)), "lidar_count": pa.array(counts_l),
            **{f"gt_v{a}_mps": pa.array(np.zeros(n)) for a in "xyz"},
            "lidar_avia_count": pa.array(np.zeros(n, np.int16)), "lidar_points": fixed(lidar, lidar_pad * 12),
            "radar_count": pa.array(counts_r), "radar_points": fixed(radar, radar_pad * 12),
            "radar_doppler": fixed(np.zeros((n, radar_pad)), radar_pad * 4),
            "radar_doppler_known": pa.array(np.ones(n, bool)),
            "radar_age_s": fixed(np.zeros((n, radar_pad)), radar_pad * 4),
            "cluster_count": pa.array(np.zeros(n, np.int8)), "clusters": fixed(np.zeros((n, MAX_CLUSTERS, 4)), 128)}
    table = pa.table([cols[f.name] for f in schema], schema=schema)
    import pyarrow.parquet as pq

    path = OUT / "bench-loader.parquet"
    OUT.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, row_group_size=64, compression="zstd")
    start = time.perf_counter()
    parquet = pq.ParquetFile(path)
    batches = [batch_from_table(parquet.read_row_group(g), lidar_pad, radar_pad) for g in range(parquet.num_row_groups)]
    load_s = time.perf_counter() - start
    loaded = sum(len(b) for b in batches)
    sample = batches[0]
    from pipeline.dataset import concat

    data = concat(batches[:16])
    start = time.perf_counter()
    train(data, None, FusionConfig(), TrainParams(epochs=2))
    train_s = time.perf_counter() - start
    consumed = 2 * len(trainable(data, Modalities.fusion))
    return {"loader_samples_per_s": round(loaded / load_s), "training_samples_per_s": round(consumed / train_s),
            "ratio": round((loaded / load_s) / (consumed / train_s), 1), "lidar_pad": lidar_pad,
            "batch_writable": bool(sample.lidar_points.numpy().flags.writeable)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--raw-frames", type=int, default=8, help="plain HDBSCAN is slow: time fewer frames")
    args = parser.parse_args()
    torch.set_num_threads(1)
    report({"clustering_one_core": bench_clustering(args.frames, args.raw_frames),
            "loader_vs_training": bench_loader_vs_training()}, OUT / "bench_cluster.json")


if __name__ == "__main__":
    main()
