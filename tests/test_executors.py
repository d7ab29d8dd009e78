"""Executors: Ray core tasks give the same bytes as local processes; errors come back whole."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from rosbags.rosbag1 import Reader

from pipeline.config import ClusterFilterParams, ClusterParams, Executor, ExtractParams
from pipeline.errors import ConfigError, DamagedError
from stages import cluster, executors, extract

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.ray

RAY = {"executor": Executor.ray}


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray of 2 CPUs for the whole module (start and stop take ~4 s each)."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_extract_on_ray_gives_the_bytes_of_local_processes(ray_cluster, tiny_bags, tmp_path):
    params = ExtractParams(workers=2)  # two chunk-aligned slices per bag: two Ray tasks
    extract.run(params, [tiny_bags["ros1-bz2"]], tmp_path / "local", quiet=True)
    extract.run(replace(params, **RAY), [tiny_bags["ros1-bz2"]], tmp_path / "ray", quiet=True)
    local, on_ray = _files(tmp_path / "local"), _files(tmp_path / "ray")
    assert any(name.endswith(".parquet") for name in local)
    assert local == on_ray


def test_cluster_on_ray_gives_the_bytes_of_local_processes(ray_cluster, small_extracted, small_shards, tmp_path):
    params = ClusterParams(workers=1, filter=ClusterFilterParams(epochs=20), executor=Executor.ray)
    cluster.run(params, small_extracted, tmp_path / "ray", quiet=True)
    assert _files(small_shards) == _files(tmp_path / "ray")
    manifest = json.loads((tmp_path / "ray" / "manifest.json").read_text())
    assert manifest["params"]["executor"] is None and manifest["params"]["workers"] is None


def test_a_tasks_own_error_comes_back_from_ray_as_itself(ray_cluster, tiny_bags, tmp_path):
    """The index is intact, chunk 2's bz2 data is not: the Ray task decoding it fails with the
    same one-line DamagedError a local run gives."""
    folder = tmp_path / "in"
    folder.mkdir()
    (src,) = [p for p in tiny_bags["ros1-bz2"].glob("*.bag") if "_gt" not in p.name]
    with Reader(src) as reader:
        chunk = reader.chunks[sorted(reader.chunks)[1]]
    data = bytearray(src.read_bytes())
    data[chunk.datapos + chunk.datasize // 2] ^= 0xFF
    (folder / src.name).write_bytes(bytes(data))
    with pytest.raises(DamagedError, match=rf"{src.name}: .*--salvage") as local:
        extract.run(ExtractParams(), [folder], tmp_path / "local", quiet=True)
    with pytest.raises(DamagedError, match=rf"{src.name}: .*--salvage") as on_ray:
        extract.run(ExtractParams(**RAY), [folder], tmp_path / "ray", quiet=True)
    assert str(on_ray.value) == str(local.value)
    assert not list((tmp_path / "ray").glob("*.parquet"))


def test_an_unreachable_cluster_is_a_one_line_config_error_in_seconds():
    with socket.socket() as probe:  # a port nothing listens at
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(ConfigError, match=rf"cannot reach the Ray cluster at '127.0.0.1:{port}'.*ray start --head"):
        executors.check_reachable(f"127.0.0.1:{port}")
    with pytest.raises(ConfigError, match=rf"cannot reach the Ray cluster at 'ray://127.0.0.1:{port}'"):
        executors.check_reachable(f"ray://127.0.0.1:{port}")
    with pytest.raises(ConfigError, match="expected HOST:PORT"):
        executors.check_reachable("headnode")


def test_without_ray_installed_the_error_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ConfigError, match=r"pip install 'mmaud-pipe\[ray\]'"):
        executors.ray_session(None)


def test_nothing_forks_once_torch_is_imported():
    probe = ("import sys; from stages.executors import start_method_for; a = start_method_for('fork'); "
             "import torch; print(a, start_method_for('fork'), start_method_for('spawn'))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["fork", "forkserver", "spawn"]


CHATTY_AND_FAILING = """
import sys, time
from pipeline.errors import InputError
from stages import executors
from stages.progress import Task

def job(name, ticker):
    if name == "fail":
        time.sleep(0.5)
        raise InputError("job fail: a typed error")
    end = time.monotonic() + 3.0  # still running when the other job fails, ticking far more than a pipe holds
    while time.monotonic() < end:
        ticker.tick(25)
    return 1

assert "torch" not in sys.modules  # so the workers fork, and find `job` in __main__
try:
    executors.run_tasks(job, [Task("chatty", 1, "chatty"), Task("fail", 1, "fail")], workers=2, description="t",
                        unit="x", quiet=True, start_method="fork")
except InputError as err:
    print("raised:", err)
"""


def test_a_failing_job_beside_a_chatty_one_is_raised_without_hanging():
    """The other job keeps sending progress after the first has failed: its worker must still
    exit (a full progress pipe once left the worker and the parent waiting for each other)."""
    try:
        out = subprocess.run([sys.executable, "-c", CHATTY_AND_FAILING], capture_output=True, text=True,
                             timeout=120, check=True)
    except subprocess.TimeoutExpired:
        pytest.fail("run_tasks hung after a job failed")
    assert out.stdout.strip() == "raised: job fail: a typed error"
