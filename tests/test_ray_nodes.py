"""A Ray cluster of two nodes on this machine (one CPU each, one shared workspace): extract and
cluster give the bytes of a local run; a task whose worker dies is run again, and one that
always dies is reported in one line."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

from pipeline.config import ClusterFilterParams, ClusterParams, Executor, ExtractParams
from pipeline.errors import ConfigError
from stages import cluster, executors, extract
from stages.progress import Task, Ticker

ray = pytest.importorskip("ray")
cluster_utils = pytest.importorskip("ray.cluster_utils")
pytestmark = pytest.mark.ray


@pytest.fixture(scope="module")
def two_nodes():
    nodes = cluster_utils.Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    nodes.add_node(num_cpus=1)
    nodes.wait_for_nodes()
    ray.init(address=nodes.address, log_to_driver=False, configure_logging=False)
    # this module's jobs travel by value: a Ray worker cannot import the test module itself
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield nodes
    ray.shutdown()
    nodes.shutdown()


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def node_of(seconds: float, ticker: Ticker) -> str:
    time.sleep(seconds)
    return str(ray.get_runtime_context().get_node_id())


def dies_once(marker: str, ticker: Ticker) -> str:
    """Kills its own worker process the first time (as a lost node would), then succeeds."""
    if not os.path.exists(marker):
        Path(marker).touch()
        os._exit(1)
    return "second try"


def always_dies(_: str, ticker: Ticker) -> str:
    os._exit(1)


def _on_ray(fn, jobs: list) -> list:
    return executors.run_tasks(fn, [Task(f"job{i}", 1, job) for i, job in enumerate(jobs)], workers=2,
                               description="t", unit="x", quiet=True, executor=Executor.ray)


def test_the_cluster_has_two_nodes_and_tasks_run_on_both(two_nodes):
    assert sum(node["Alive"] for node in ray.nodes()) == 2
    assert len(set(_on_ray(node_of, [1.0, 1.0]))) == 2  # one CPU per node: the two ran side by side


def test_extract_and_cluster_on_two_nodes_give_the_bytes_of_a_local_run(two_nodes, small_extracted, small_shards,
                                                                      tmp_path):
    bags = small_extracted.parent / "bags"
    extract.run(ExtractParams(workers=2, executor=Executor.ray), [bags], tmp_path / "extracted", quiet=True)
    assert _files(tmp_path / "extracted") == _files(small_extracted)
    cluster.run(ClusterParams(workers=1, filter=ClusterFilterParams(epochs=20), executor=Executor.ray),
                tmp_path / "extracted", tmp_path / "shards", quiet=True)
    assert _files(tmp_path / "shards") == _files(small_shards)


def test_a_task_whose_worker_dies_is_run_again(two_nodes, tmp_path):
    assert _on_ray(dies_once, [str(tmp_path / "tried")]) == ["second try"]


def test_a_task_that_always_dies_is_one_line_after_its_retries(two_nodes):
    with pytest.raises(ConfigError, match=r"^job0: the Ray task failed \(\w+: [^\n]*\)$"):
        _on_ray(always_dies, ["x"])
