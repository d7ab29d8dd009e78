"""Fusion model on CPU: training samples/s and inference ms per frame at batch 1 and 32.

    python benchmarks/bench_model.py
"""

from __future__ import annotations

import time

import numpy as np
import torch

from benchmarks.common import OUT, report
from pipeline.config import FusionConfig
from pipeline.learning.model import FusionNet
from pipeline.learning.train import trim


def batch(b: int, lidar_pad: int = 64, radar_pad: int = 32, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    lidar = torch.randn(b, lidar_pad, 3, generator=g) + 10
    radar = torch.randn(b, radar_pad, 3, generator=g) + 10
    lm = torch.arange(lidar_pad)[None] < torch.randint(1, 40, (b, 1), generator=g)
    rm = torch.arange(radar_pad)[None] < torch.randint(0, 6, (b, 1), generator=g)
    return lidar, lm, radar, rm


def main() -> None:
    torch.set_num_threads(2)
    results = {"threads": 2}
    for attention in ("paper", "token"):
        model = FusionNet(FusionConfig(attention=attention))
        optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
        target = torch.full((32, 3), 10.0)
        steps = 40
        data = [batch(32, seed=i) for i in range(steps)]
        start = time.perf_counter()
        model.train()
        for args in data:
            loss = torch.nn.functional.smooth_l1_loss(model(*trim(*args)), target)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        train_sps = steps * 32 / (time.perf_counter() - start)
        model.eval()
        out = {"train_samples_per_s": round(train_sps)}
        with torch.no_grad():
            for b in (1, 32):
                frames = [batch(b, seed=100 + i) for i in range(50)]
                model(*trim(*frames[0]))
                start = time.perf_counter()
                for args in frames:
                    model(*trim(*args))
                per_batch = (time.perf_counter() - start) / len(frames)
                out[f"inference_ms_per_frame_batch{b}"] = round(per_batch / b * 1e3, 3)
        results[attention] = out
    results["realtime_budget_ms_at_10hz"] = 100.0
    report(results, OUT / "bench_model.json")


if __name__ == "__main__":
    np.random.seed(0)
    main()
