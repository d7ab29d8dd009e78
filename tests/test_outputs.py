"""Output directories: one run at a time (a second one is a one-line BusyError and touches
nothing), and a full disk is a one-line DiskFullError with nothing partial and earlier outputs
intact."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipeline.config import BagFormat, ClusterFilterParams, ClusterParams, Compression, ExtractParams
from pipeline.errors import BusyError, DiskFullError
from pipeline.records import SynthManifest
from stages import cluster, extract, synth, verify
from stages.cli import app
from stages.formats import atomic
from stages.formats.atomic import lock_file, output_lock, write_json
from tests.conftest import tiny_world

HOLD = """
import sys, time
from pathlib import Path
from stages.formats.atomic import output_lock
with output_lock(Path(sys.argv[1]), sys.argv[2]):
    print("held", flush=True)
    time.sleep(60)
"""
FULL = OSError(errno.ENOSPC, "No space left on device")


def _files(d: Path) -> dict[str, bytes]:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _one_error_line(result) -> str:
    lines = [x for x in result.output.strip().splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.output
    return lines[0]


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bags") / "bags"
    synth.run_world(tiny_world(duration_s=3.0), out, fmt=BagFormat.ros1, compression=Compression.bz2, workers=1,
                    flights=["mavic3"], quiet=True)
    (out / "manifest.json").unlink()
    return out


def _holder(out: Path, stage: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(out), stage], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


@pytest.mark.parametrize("command", ["extract", "cluster", "synth"])
def test_a_second_run_into_a_held_output_is_a_one_line_busy_error(bags, tmp_path, monkeypatch, command):
    monkeypatch.chdir(tmp_path)  # default params, not the repository's params.yaml
    out = tmp_path / "out"
    inputs = {"extract": [str(bags)], "cluster": [str(tmp_path / "extracted")], "synth": []}[command]
    if command == "cluster":
        extract.run(ExtractParams(), [bags], tmp_path / "extracted", quiet=True)
    extra = ["--flight", "mavic3", "--duration-s", "2"] if command == "synth" else []
    args = [command, *inputs, str(out), "-q", *extra]
    holder = _holder(out, command)
    try:
        result = CliRunner().invoke(app, args)
        assert result.exit_code == BusyError.exit_code
        line = _one_error_line(result)
        assert str(out) in line and f"pid {holder.pid}" in line and "another run is writing here" in line
        assert not out.exists()  # the second run touched nothing
    finally:
        holder.send_signal(signal.SIGKILL)  # the kernel drops the lock with the process
        holder.wait()
    if command == "cluster":  # cluster is slow; the lock's release is what matters here
        with output_lock(out, "cluster"):
            pass
        return
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert lock_file(out).exists() and not any(p.name.startswith(".") for p in out.iterdir())


def test_two_extracts_at_once_never_mix_their_output(bags, tmp_path):
    reference = tmp_path / "reference"
    extract.run(ExtractParams(), [bags], reference, quiet=True)
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", "from stages.cli import app; app()", "extract", str(bags), str(out), "-q"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
             for _ in range(2)]
    results = [(p.wait(), p.stderr.read() if p.stderr else "") for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes in ([0, 0], [0, BusyError.exit_code]), results
    for code, err in results:
        if code:
            lines = err.strip().splitlines()
            assert len(lines) == 1 and "another run is writing here" in lines[0]
    assert _files(out) == _files(reference)


def test_the_lock_lives_beside_the_output_and_is_released_by_a_crash(tmp_path):
    out = tmp_path / "data" / "extracted"
    assert lock_file(out) == (tmp_path / "data" / ".extracted.lock").resolve()
    assert lock_file(tmp_path / "data" / "." / "extracted") == lock_file(out)
    holder = _holder(out, "extract")
    with pytest.raises(BusyError, match="mmaud-pipe extract, pid"), output_lock(out, "cluster"):
        pass
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    with output_lock(out, "cluster"):
        assert "mmaud-pipe cluster" in lock_file(out).read_text()


def _disk_full_after(n_calls: int):
    """A writer that works `n_calls` times, then finds the disk full."""
    calls = {"n": 0}

    def write(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > n_calls:
            raise FULL
        return original(*args, **kwargs)

    original = pq.ParquetWriter.write_table
    return write


def test_full_disk_during_extract_keeps_the_earlier_extraction(bags, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    extract.run(ExtractParams(), [bags], out, quiet=True)
    before = _files(out)
    monkeypatch.setattr(pq.ParquetWriter, "write_table", _disk_full_after(0))
    result = CliRunner().invoke(app, ["extract", str(bags), str(out), "-q", "--force"])
    assert result.exit_code == DiskFullError.exit_code
    line = _one_error_line(result)
    assert f"{out / '2023-08-24-11-31-05_mavic3.parquet'}: the disk is full" in line
    assert _files(out) == before  # same files, same bytes: no temporaries, the run summary kept


def test_full_disk_while_spilling_is_one_line_naming_the_output(bags, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    import pyarrow as pa

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pa.ipc.RecordBatchFileWriter, "write_batch", full)
    out = tmp_path / "fresh"
    result = CliRunner().invoke(app, ["extract", str(bags), str(out), "-q"])
    assert result.exit_code == DiskFullError.exit_code
    assert f"{out}: the disk is full" in _one_error_line(result)
    assert list(out.iterdir()) == []  # the spill directory went with the error


def test_full_disk_during_cluster_keeps_the_earlier_shards(bags, tmp_path, monkeypatch):
    extracted = tmp_path / "extracted"
    extract.run(ExtractParams(), [bags], extracted, quiet=True)
    params = ClusterParams(workers=1, filter=ClusterFilterParams(epochs=2), splits={"train": ["mavic3"]})
    shards = tmp_path / "shards"
    cluster.run(params, extracted, shards, quiet=True)
    before = _files(shards)
    original = pq.write_table

    def full(table, where, **kwargs):
        if "shards" in str(where):
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(table, where, **kwargs)

    monkeypatch.setattr(pq, "write_table", full)
    with pytest.raises(DiskFullError, match="the disk is full"):
        cluster.run(params, extracted, shards, quiet=True)
    assert _files(shards) == before and verify.run(shards) == []


def test_full_disk_during_synth_keeps_the_earlier_bags(tmp_path, monkeypatch):
    out = tmp_path / "bags"
    synth.run_world(tiny_world(duration_s=2.0), out, fmt=BagFormat.ros1, compression=Compression.none, workers=1,
                    flights=["mavic3"], quiet=True)
    before = _files(out)
    import stages.synth

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(stages.synth, "write_bag", full)
    with pytest.raises(DiskFullError, match=rf"{out}: the disk is full"):
        synth.run_world(tiny_world(duration_s=2.0), out, fmt=BagFormat.ros1, compression=Compression.none,
                        workers=1, flights=["mavic3"], quiet=True)
    assert _files(out) == before


def test_full_disk_on_rename_or_write_of_a_single_file(tmp_path, monkeypatch):
    path = tmp_path / "metrics" / "cluster.json"
    old = SynthManifest(generator="a", preset="demo", seed=0, format="ros1", compression="none", topics={}, types={},
                        class_ids={}, flights=[])
    write_json(path, old)
    before = path.read_bytes()

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", full)
    with pytest.raises(DiskFullError, match=rf"^{path}: the disk is full"):
        write_json(path, old)
    monkeypatch.undo()
    monkeypatch.setattr(Path, "write_bytes", full)
    with pytest.raises(DiskFullError, match=rf"^{path}: the disk is full"):
        write_json(path, old)
    monkeypatch.undo()
    assert path.read_bytes() == before and [p.name for p in path.parent.iterdir()] == ["cluster.json"]


def test_temporaries_of_dead_writers_are_removed_by_the_next_write(tmp_path):
    path = tmp_path / "score.json"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".tmp-score.json.{dead.pid}"
    stale.write_text("{half")
    live = tmp_path / f".tmp-score.json.{os.getppid()}"  # a running process's: not ours to remove
    live.write_text("{in progress")
    time.sleep(0.01)
    atomic.write_bytes_atomic(path, b"{}\n")
    assert not stale.exists() and live.exists() and path.read_bytes() == b"{}\n"


def test_train_score_and_predict_hold_their_outputs_too(small_shards, tmp_path):
    from pipeline.config import PredictParams, ScoreParams, train_variant
    from stages import predict, score
    from stages import train as train_stage

    variant = train_variant({"epochs": 1, "width": 16, "head_hidden": 8, "variants": {"fusion_paper": {}}},
                            "fusion_paper")
    calls = {"train": lambda out: train_stage.run(variant, small_shards, out, quiet=True),
             "score": lambda out: score.run(ScoreParams(), small_shards, tmp_path / "models", out),
             "predict": lambda out: predict.run(PredictParams(method="constant", classifier=None), ScoreParams(),
                                                small_shards, tmp_path / "models", out)}
    for stage, call in calls.items():
        out = tmp_path / stage
        holder = _holder(out, stage)
        try:
            with pytest.raises(BusyError, match="another run is writing here"):
                call(out)
            assert not out.exists()
        finally:
            holder.send_signal(signal.SIGKILL)
            holder.wait()
