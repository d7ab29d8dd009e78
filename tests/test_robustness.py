"""Damaged input never crashes or corrupts; killed runs recover byte-identically."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.align import nearest, order_stream
from pipeline.codec import POINTFIELD_CODES, decode_pointcloud2
from pipeline.config import BagFormat, ClusterParams, Compression, ExtractParams, FilterParams
from pipeline.errors import InputError
from pipeline.rosmsg import typestore
from stages import cluster, extract
from stages.formats.extracted import finished_extraction
from stages.formats.shards import verify
from tests.bagtools import pointcloud2
from tests.conftest import small_world


def test_mutation_suite_has_no_failures(tmp_path):
    """Several hundred seeded damaged inputs of every form, in a child with a memory limit."""
    summary_path = tmp_path / "summary.json"
    result = subprocess.run([sys.executable, "-m", "tests.mutations", "--cases", "280", "--seed", "7",
                             "--work", str(tmp_path / "work"), "--json", str(summary_path)],
                            capture_output=True, text=True, timeout=900, check=False)
    print(result.stdout.splitlines()[-1] if result.stdout else result.stderr[-2000:])
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(summary_path.read_text())
    assert summary["counts"].get("failure", 0) == 0, summary["failures"][:5]
    assert summary["counts"].get("clean_error", 0) > 50 and summary["counts"].get("extracted", 0) > 50
    assert {k.split("/")[0] for k in summary["by_form_and_kind"]} == {
        "ros1-none", "ros1-lz4", "ros1-bz2", "rosbag2-sqlite3", "rosbag2-mcap", "mcap-ros1", "challenge"}


# --- interrupt safety ---------------------------------------------------------------------------

def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "from stages.cli import app; app()", *args]


def _kill_after(cmd: list[str], delay_s: float, cwd: Path) -> None:
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    time.sleep(delay_s)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)  # the stage and its worker processes
    proc.wait()


def _files(d: Path) -> dict[str, bytes]:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def kill_bags(tmp_path_factory) -> Path:
    from stages import synth

    root = tmp_path_factory.mktemp("kill")
    synth.run_world(small_world(duration_s=6.0), root / "bags", fmt=BagFormat.ros1,
                    compression=Compression.bz2, workers=2, quiet=True)
    return root / "bags"


def test_extract_killed_at_random_points_recovers_identically(kill_bags, tmp_path):
    reference = tmp_path / "reference"
    extract.run(ExtractParams(workers=2), [kill_bags], reference, quiet=True)
    rng = random.Random(3)
    for attempt in range(3):
        out = tmp_path / f"killed{attempt}"
        _kill_after(_cli("extract", str(kill_bags), str(out), "-q", "--workers", "2"), rng.uniform(0.5, 3.0), tmp_path)
        if (out / "extract_summary.json").exists():  # it finished before the kill
            assert _files(out) == _files(reference)
        elif out.exists():  # whatever it left, the next stage refuses it
            with pytest.raises(InputError, match="extract did not finish"):
                finished_extraction(out)
        extract.run(ExtractParams(workers=2), [kill_bags], out, quiet=True)
        assert _files(out) == _files(reference)


def test_cluster_killed_at_random_points_recovers_identically(kill_bags, tmp_path):
    extracted = tmp_path / "extracted"
    extract.run(ExtractParams(workers=1), [kill_bags], extracted, quiet=True)
    params = ClusterParams(workers=2, filter=FilterParams(epochs=5))
    reference = tmp_path / "reference"
    cluster.run(params, extracted, reference, quiet=True)
    (tmp_path / "params.yaml").write_text("cluster:\n  workers: 2\n  filter: {epochs: 5}\n")
    rng = random.Random(5)
    for attempt in range(3):
        out = tmp_path / f"killed{attempt}"
        if attempt == 2:  # a finished earlier run in place: a killed rerun must not leave it looking valid
            cluster.run(params, extracted, out, quiet=True)
        _kill_after(_cli("cluster", str(extracted), str(out), "-q", "--params", str(tmp_path / "params.yaml")),
                    rng.uniform(1.0, 4.0), tmp_path)
        if out.exists() and (out / "manifest.json").exists():
            assert verify(out) == [] and _files(out) == _files(reference)
        cluster.run(params, extracted, out, quiet=True)
        assert _files(out) == _files(reference)


# --- property tests -------------------------------------------------------------------------------

DTYPES = sorted(POINTFIELD_CODES)


@st.composite
def layouts(draw):
    extra = draw(st.lists(st.sampled_from(DTYPES), max_size=3))
    coord = draw(st.sampled_from(["f4", "f8"]))
    names = ["x", "y", "z", *[f"extra{i}" for i in range(len(extra))]]
    codes = [coord] * 3 + extra
    order = draw(st.permutations(range(len(names))))
    offsets, pos = {}, 0
    for i in order:
        pos += draw(st.integers(0, 3))  # padding, unaligned allowed
        offsets[names[i]] = pos
        pos += np.dtype(codes[i]).itemsize
    point_step = pos + draw(st.integers(0, 5))
    big = draw(st.booleans())
    return names, codes, offsets, point_step, big


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layout=layouts(), n=st.integers(0, 40), height=st.sampled_from([1, 2]), seed=st.integers(0, 2**16))
def test_random_pointcloud2_layouts_round_trip(layout, n, height, seed):
    names, codes, offsets, point_step, big = layout
    n -= n % height
    order = ">" if big else "<"
    dtype = np.dtype({"names": names, "formats": [order + c for c in codes],
                      "offsets": [offsets[k] for k in names], "itemsize": point_step})
    rng = np.random.default_rng(seed)
    pts = np.zeros(n, dtype)
    xyz = rng.uniform(-50, 50, (n, 3)).astype(np.float32)
    if n:
        xyz[rng.random(n) < 0.2] = 0.0
    for i, axis in enumerate("xyz"):
        pts[axis] = xyz[:, i]
    fields = [(k, offsets[k], POINTFIELD_CODES[c]) for k, c in zip(names, codes, strict=True)]
    msg = pointcloud2(1, pts, fields=fields, point_step=point_step, height=height, bigendian=big,
                      row_pad=int(rng.integers(0, 4)))
    raw = bytes(typestore("ros1").serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    cloud = decode_pointcloud2(typestore("ros1").deserialize_ros1(raw, "sensor_msgs/msg/PointCloud2"))
    np.testing.assert_array_equal(cloud.xyz, xyz[xyz.any(axis=1)])
    assert cloud.rows_zero == int((~xyz.any(axis=1)).sum()) and cloud.rows_total == n


@settings(max_examples=200, deadline=None)
@given(ref=st.lists(st.integers(0, 10**6), max_size=40), cand=st.lists(st.integers(0, 10**6), max_size=40),
       tol=st.integers(0, 10**5))
def test_nearest_is_the_nearest_and_within_tolerance(ref, cand, tol):
    cand_sorted = np.sort(np.array(cand, np.int64))
    match = nearest(np.array(ref, np.int64), cand_sorted, tol)
    for r, i, off in zip(ref, match.index, match.offset_ns, strict=True):
        best = min((abs(c - r) for c in cand), default=None)
        if i < 0:
            assert best is None or best > tol
        else:
            assert abs(off) == best <= tol and cand_sorted[i] - r == off


@settings(max_examples=100, deadline=None)
@given(stamps=st.lists(st.integers(0, 50), max_size=30))
def test_order_stream_keeps_each_stamp_once_sorted(stamps):
    order = order_stream(np.array(stamps, np.int64))
    kept = np.array(stamps, np.int64)[order.keep] if stamps else np.array([], np.int64)
    assert kept.tolist() == sorted(set(stamps))
    assert order.duplicates == len(stamps) - len(set(stamps))
