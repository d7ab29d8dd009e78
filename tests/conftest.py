"""Shared fixtures: tiny synthetic worlds and bags with known answers."""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest

import stages  # noqa: F401  first: the stages' portable kernels (stages/kernels.py) before numpy and torch load
from pipeline.config import BagFormat, ClusterFilterParams, ClusterParams, Compression, ExtractParams, Preset
from pipeline.synth.config import preset_config
from pipeline.synth.flight import Pattern
from stages.kernels import PORTABLE_KERNELS

SYSTEM_PYTHON = "/usr/bin/python3"

# numpy's SIMD dispatch above its x86-64-v2 baseline, and glibc's AVX / FMA variants of libm: the
# instructions another x86-64 CPU may lack. A result that changes under them depends on the CPU.
RESTRICTED_ISA = {"NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",
                  "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX512F,-AVX"}


def genuine_rosbag_available() -> bool:
    if not Path(SYSTEM_PYTHON).exists():
        return False
    probe = subprocess.run([SYSTEM_PYTHON, "-c", "import rosbag, sensor_msgs.point_cloud2"],
                           capture_output=True, check=False)
    return probe.returncode == 0


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """A child process's environment: this one's without the portable-kernel variables (the
    child's own `import stages` sets them again, so `extra` can restrict or lift them), plus `extra`."""
    return {**{k: v for k, v in os.environ.items() if k not in PORTABLE_KERNELS}, **(extra or {})}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The slow tests first, then the long files (stable otherwise): under pytest-xdist
    (scripts/test.sh) one worker starts the long dvc runs and the other the long files, instead of
    meeting them last."""
    items.sort(key=lambda item: (item.get_closest_marker("slow") is None, item.get_closest_marker("long") is None))


def pytest_xdist_make_scheduler(config: pytest.Config, log: object) -> object:
    """xdist's `--dist loadfile` in this file's order (xdist would put the files with the most tests
    first, the two long dvc tests near the end), topping a worker up when one of its tests is left
    rather than two: the worker on the dvc tests (minutes each) takes no other file to wait behind
    them while the other worker runs the rest (BENCHMARKS.md, "The test suite's two workers")."""
    if config.getoption("dist") != "loadfile":
        return None  # xdist's own scheduler
    config.option.loadscopereorder = False
    from xdist.scheduler import LoadFileScheduling

    class OneAheadFileScheduling(LoadFileScheduling):
        def _reschedule(self, node) -> None:  # type: ignore[no-untyped-def]
            if self._pending_of(self.assigned_work.get(node, {})) > 1:
                return  # its next test is queued: it can run, and the other worker takes the files
            super()._reschedule(node)

    return OneAheadFileScheduling(config, log)


needs_rosbag = pytest.mark.skipif(not genuine_rosbag_available(),
                                  reason="Debian python3-rosbag not installed (scripts/setup.sh installs it)")


def _one_flight_per_type(world):
    """The demo's first four flights (mavic2, mavic3, phantom4 for training, m300 for testing),
    each a close hover 2-3 m from the rig: the drone forms Mid-360 clusters in a few seconds."""
    return replace(world, flights=tuple(replace(f, pattern=Pattern.close_hover, window=0.0)
                                        for f in world.flights[:4]))


def tiny_world(seed: int = 0, duration_s: float = 6.0):
    """The demo world, shorter and sparser, for fast tests (2 s GT gap kept)."""
    world = _one_flight_per_type(preset_config(Preset.demo, seed=seed, duration_s=duration_s))
    lidar = replace(world.lidar, mid360_rows=96 * 20, avia_rows=1200)
    gt = replace(world.gt, start_delay_s=0.8, end_early_s=0.6, gap_s=1.0)
    return replace(world, lidar=lidar, gt=gt)


@pytest.fixture(scope="session")
def tiny_bags(tmp_path_factory) -> dict[str, Path]:
    """Tiny synthetic bags of one flight (mavic3) in every format; key -> directory."""
    from stages import synth

    root = tmp_path_factory.mktemp("bags")
    out = {}
    for key, fmt, comp in (("ros1-none", "ros1", "none"), ("ros1-lz4", "ros1", "lz4"), ("ros1-bz2", "ros1", "bz2"),
                           ("rosbag2-mcap", "rosbag2-mcap", "none"), ("rosbag2-sqlite3", "rosbag2-sqlite3", "none")):
        out[key] = root / key
        synth.run_world(tiny_world(), out[key], fmt=BagFormat(fmt), compression=Compression(comp),
                        workers=1, flights=["mavic3"], quiet=True)
    return out


@pytest.fixture
def clean_dir(tmp_path) -> Path:
    d = tmp_path / "out"
    if d.exists():
        shutil.rmtree(d)
    return d


HALF_MID360_ROWS = 96 * 104  # half the sensor's rows: enough for Mid-360 drone clusters, and a fast suite


def small_world(seed: int = 0, duration_s: float = 8.0):
    """The demo's distances at half the Mid-360's rows (the drone still forms Mid-360 clusters),
    short flights: for the stages' mechanics; the real density has its own tests (test_synth, test_dvc)."""
    world = _one_flight_per_type(preset_config(Preset.demo, seed=seed, duration_s=duration_s))
    gt = replace(world.gt, start_delay_s=0.8, end_early_s=0.6, gap_s=1.0)
    return replace(world, lidar=replace(world.lidar, mid360_rows=HALF_MID360_ROWS, avia_rows=1200), gt=gt)


@pytest.fixture(scope="session")
def small_extracted(tmp_path_factory) -> Path:
    """Extracted Parquet of the four short demo flights."""
    from stages import extract, synth

    root = tmp_path_factory.mktemp("small")
    synth.run_world(small_world(), root / "bags", fmt=BagFormat.ros1, compression=Compression.none,
                    workers=2, quiet=True)
    extract.run(ExtractParams(workers=1), [root / "bags"], root / "extracted", quiet=True)
    return root / "extracted"


@pytest.fixture(scope="session")
def small_shards(small_extracted, tmp_path_factory) -> Path:
    from stages import cluster

    out = tmp_path_factory.mktemp("shards") / "shards"
    cluster.run(ClusterParams(workers=1, filter=ClusterFilterParams(epochs=20)), small_extracted, out,
                quiet=True)
    return out
