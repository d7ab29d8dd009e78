"""The pinned training loop of tests/test_distributed.py: the weight digests of a few epochs on
tiny batches, trained in a child process under given kernel settings.

As a script it prints them on this CPU, under PINNED_ENV and under each candidate setting given,
so that two machines can be compared in a minute:
    .venv/bin/python tests/pinned_training.py MKL_CBWR=SSE2 MKL_CBWR=AVX2,OMP_NUM_THREADS=1
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from stages.kernels import PORTABLE_KERNELS, cpu_vendor  # noqa: E402  after the path, before torch

PINNED_ENV = {**PORTABLE_KERNELS, "OMP_NUM_THREADS": "1"}
_RUN = """
import hashlib, sys
from dataclasses import replace
sys.path.insert(0, sys.argv[1])
from tests.test_distributed import SMALL, tiny_batch
from pipeline.config import TrainParams
from pipeline.learning.distributed import ProcessRank
from pipeline.learning.train import train
params = TrainParams(epochs=3, batch_size=7, augment_yaw=True, threads=1)
for config in (SMALL, replace(SMALL, attention="paper", uncertainty=False, dropout=0.1)):
    for process in (None, ProcessRank()):
        extra = {} if process is None else {"process": process}
        run = train(tiny_batch(30), tiny_batch(12, seed=1), config, params, **extra)
        h = hashlib.sha256()
        for name, value in sorted(run.model.state_dict().items()):
            h.update(name.encode())
            h.update(value.detach().contiguous().numpy().tobytes())
        print(config.attention, h.hexdigest()[:16], run.best_epoch)
"""


def pinned_digests(env: dict[str, str]) -> list[tuple[str, str, str]]:
    """(attention, first 16 hex digits of the weights' sha256, best epoch) for the token and the
    paper network, each trained without and with a process group of one, under `env`."""
    out = subprocess.run([sys.executable, "-c", _RUN, str(REPO)], capture_output=True, text=True,
                         env={**os.environ, **env}, check=True)
    rows = (line.split() for line in out.stdout.splitlines())
    return [(attention, digest, epoch) for attention, digest, epoch in rows]


def main(settings: list[str]) -> None:
    print(f"CPU vendor: {cpu_vendor() or 'unknown'}")
    for setting in ["", *settings]:
        extra = dict(pair.split("=", 1) for pair in setting.split(",") if pair)
        runs = pinned_digests({**PINNED_ENV, **extra})
        digests = {attention: digest for attention, digest, _ in runs}
        print(f"{setting or 'PINNED_ENV':40s} token {digests['token']}  paper {digests['paper']}")


if __name__ == "__main__":
    main(sys.argv[1:])
