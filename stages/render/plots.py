"""PNG plots of results (matplotlib, no display); each function returns the PNG bytes."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from pipeline.records import EpochRecord


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})  # no version/time in the file
    plt.close(fig)
    return buf.getvalue()


def training_curve(curve: list[EpochRecord], title: str) -> bytes:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    epochs = [c.epoch for c in curve]
    ax.plot(epochs, [c.train_loss for c in curve], label="train loss")
    ax2 = ax.twinx()
    ax2.plot(epochs, [c.val_rmse_m for c in curve], color="tab:orange", label="validation RMSE (m)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax2.set_ylabel("RMSE (m)")
    ax.set_title(title)
    fig.legend(loc="upper right")
    fig.tight_layout()
    return _png(fig)


def trajectories(t_s: np.ndarray, truth: np.ndarray, valid: np.ndarray, tracks: dict[str, np.ndarray],
                 title: str) -> bytes:
    """Top view (x-y) and height over time: ground truth vs each method."""
    fig, (top, height) = plt.subplots(1, 2, figsize=(12, 4.5))
    top.plot(truth[valid, 0], truth[valid, 1], "k.", ms=3, label="ground truth")
    height.plot(t_s[valid], truth[valid, 2], "k.", ms=3, label="ground truth")
    for name, pos in tracks.items():
        top.plot(pos[:, 0], pos[:, 1], "-", lw=1, label=name)
        height.plot(t_s, pos[:, 2], "-", lw=1, label=name)
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_aspect("equal", adjustable="datalim")
    top.set_title(f"{title}: top view")
    height.set_xlabel("time (s)")
    height.set_ylabel("z (m)")
    height.set_title("height over time")
    top.legend(fontsize=8)
    fig.tight_layout()
    return _png(fig)


def errors_over_time(t_s: np.ndarray, valid: np.ndarray, errors: dict[str, np.ndarray], title: str) -> bytes:
    fig, ax = plt.subplots(figsize=(10, 3.5))
    for name, err in errors.items():
        ax.plot(t_s[valid], err[valid], lw=1, label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("3-D position error (m)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _png(fig)
