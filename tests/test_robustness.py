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

from pipeline.config import BagFormat, ClusterFilterParams, ClusterParams, Compression, ExtractParams
from pipeline.errors import InputError
from pipeline.recording.align import nearest, order_stream
from pipeline.recording.codec import POINTFIELD_CODES, decode_pointcloud2
from pipeline.recording.rosmsg import typestore
from stages import cluster, extract, verify
from stages.formats.extracted import finished_extraction
from tests.bagtools import pointcloud2
from tests.conftest import small_world

pytestmark = pytest.mark.long  # kill-and-recover loops of child runs: minutes in all


def _mutation_suite(tmp_path, cases: int, *options: str) -> dict:
    """tests.mutations in a child (seed 7); its summary, after checking no case failed."""
    summary_path = tmp_path / "summary.json"
    result = subprocess.run([sys.executable, "-m", "tests.mutations", "--cases", str(cases), "--seed", "7", *options,
                             "--work", str(tmp_path / "work"), "--json", str(summary_path)],
                            capture_output=True, text=True, timeout=900, check=False)
    print(result.stdout.splitlines()[-1] if result.stdout else result.stderr[-2000:])
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(summary_path.read_text())
    assert summary["counts"].get("failure", 0) == 0, summary["failures"][:5]
    return summary


def test_mutation_suite_has_no_failures(tmp_path):
    """Several hundred seeded damaged inputs of every form, in a child with a memory limit."""
    summary = _mutation_suite(tmp_path, 280)
    assert summary["counts"].get("clean_error", 0) > 50 and summary["counts"].get("extracted", 0) > 50
    assert {k.split("/")[0] for k in summary["by_form_and_kind"]} == {
        "ros1-none", "ros1-lz4", "ros1-bz2", "rosbag2-sqlite3", "rosbag2-mcap", "mcap-ros1", "challenge"}


def test_mutation_suite_in_salvage_mode_has_no_failures_and_keeps_every_undamaged_chunk(tmp_path):
    """The same damage with `extract --salvage`: still no traceback or hang, never fewer frames
    than the chunks before the first damaged byte hold, after a cut exactly those, and no frame
    the intact file does not hold (after a cut in any form; after any byte damage where chunks
    carry a checksum)."""
    summary = _mutation_suite(tmp_path, 140, "--salvage")
    assert summary["counts"].get("salvaged", 0) >= 5 and summary["counts"].get("clean_error", 0) > 10
    cuts = summary["frames"]["truncate"]
    assert cuts["cases"] >= 10 and cuts["frames_recovered"] == cuts["frames_undamaged"] > 0
    assert summary["checked_not_invented"]["checksummed_cases"] >= 10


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
    for _ in range(200):  # until the workers are gone too (and with them the output lock)
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)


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
    params = ClusterParams(workers=2, filter=ClusterFilterParams(epochs=5))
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
            assert verify.run(out) == [] and _files(out) == _files(reference)
        cluster.run(params, extracted, out, quiet=True)
        assert _files(out) == _files(reference)


def _visible(d: Path) -> dict[str, bytes]:
    """What a reader of `d` sees: files outside hidden temporaries (`.tmp-*`)."""
    return {k: v for k, v in _files(d).items() if not any(part.startswith(".") for part in k.split("/"))}


def test_synth_killed_at_random_points_recovers_identically(tmp_path):
    """Bags (and the world truth) go to staging directories and move into place only once all are
    written, so a killed run leaves extract no flight without its ground-truth bag; a rerun gives
    the same bytes."""
    from stages import synth
    from stages.params import load_section

    params_file = tmp_path / "params.yaml"
    params_file.write_text("synth:\n  duration_s: 2.0\n  workers: 1\n  compression: bz2\n")
    names = ["2023-08-24-11-31-05_mavic3", "2023-08-24-12-20-44_m300"]  # two flights, four bags
    flights = [arg for name in names for arg in ("--flight", name)]
    reference = tmp_path / "reference"
    synth.run(load_section(params_file, "synth"), reference, flights=names, quiet=True)
    assert len(_files(reference)) == 7  # four bags, the manifest, two world-truth files
    rng = random.Random(7)
    for attempt in range(3):
        out = tmp_path / f"killed{attempt}"
        if attempt == 2:  # an earlier finished run in place stays whole under a killed rerun
            synth.run(load_section(params_file, "synth"), out, flights=names, quiet=True)
        _kill_after(_cli("synth", str(out), "-q", "--params", str(params_file), *flights), rng.uniform(0.8, 3.0),
                    tmp_path)
        seen = _visible(out) if out.exists() else {}
        assert seen in ({}, _files(reference)), "extract would read a partial set of bags"
        assert attempt != 2 or seen == _files(reference)
        synth.run(load_section(params_file, "synth"), out, flights=names, quiet=True)
        assert _files(out) == _files(reference)  # no staging or temporaries left either


TRAIN_PARAMS = "train:\n  epochs: 10\n  width: 32\n  head_hidden: 16\n  threads: 1\n  variants: {fusion_paper: {}}\n"


def _train_reference(shards: Path, models: Path, params_file: Path) -> None:
    from pipeline.config import train_variant
    from stages import train as train_stage
    from stages.params import section_values

    train_stage.run(train_variant(section_values(params_file, "train"), "fusion_paper"), shards,
                    models / "fusion_paper", quiet=True)


def test_train_killed_at_random_points_recovers_identically(small_shards, tmp_path):
    """The model directory is written whole: after a kill it is absent, the earlier one, or
    complete, and `score` never lists a half-written one; a rerun gives the same bytes."""
    from stages.formats.models import is_model_dir

    params_file = tmp_path / "params.yaml"
    params_file.write_text(TRAIN_PARAMS)
    reference = tmp_path / "reference"
    _train_reference(small_shards, reference, params_file)
    rng = random.Random(11)
    for attempt in range(3):
        models = tmp_path / f"killed{attempt}"
        models.mkdir()
        if attempt == 2:
            _train_reference(small_shards, models, params_file)
        _kill_after(_cli("train", str(small_shards), str(models / "fusion_paper"), "--variant", "fusion_paper", "-q",
                         "--params", str(params_file)), rng.uniform(0.5, 4.5), tmp_path)
        listed = [p.name for p in models.iterdir() if is_model_dir(p)]  # what score would load
        assert listed in ([], ["fusion_paper"])
        if listed:
            assert _files(models / "fusion_paper") == _files(reference / "fusion_paper")
        _train_reference(small_shards, models, params_file)
        assert _files(models) == _files(reference)  # and the killed run's temporary directory is gone


def test_score_killed_at_random_points_recovers_identically(small_shards, tmp_path):
    """Every score output (metrics, report, predictions, submission, plots) is written whole, so
    a killed run leaves each absent or complete; a rerun gives the same bytes and no temporaries."""
    from stages import score
    from stages.params import load_section

    models = tmp_path / "models"
    params_file = tmp_path / "params.yaml"
    params_file.write_text(TRAIN_PARAMS + "score:\n  bootstrap: {replicates: 50}\n")
    _train_reference(small_shards, models, params_file)

    def outputs(root: Path) -> list[str]:
        return [str(small_shards), str(models), str(root / "out"), "--metrics", str(root / "metrics" / "score.json"),
                "--report", str(root / "metrics" / "score.md"), "--plots-dir", str(root / "plots")]

    def in_process(root: Path) -> None:
        score.run(load_section(params_file, "score"), small_shards, models, root / "out",
                  metrics_path=root / "metrics" / "score.json", report_path=root / "metrics" / "score.md",
                  plots_dir=root / "plots")

    reference = tmp_path / "reference"
    in_process(reference)
    expected = _files(reference)
    assert "metrics/score.json" in expected and any(k.startswith("plots/") for k in expected)
    rng = random.Random(13)
    for attempt in range(2):
        root = tmp_path / f"killed{attempt}"
        _kill_after(_cli("score", *outputs(root), "--params", str(params_file)), rng.uniform(1.0, 5.0), tmp_path)
        left = _visible(root) if root.exists() else {}
        assert all(left[k] == expected[k] for k in left), "a score output is partial"
        in_process(root)
        assert _files(root) == expected  # no temporaries left beside any output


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
