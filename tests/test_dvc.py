"""dvc repro end to end, sharing through a remote, and partial reruns (slow: CI runs it)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.conftest import RESTRICTED_ISA, child_env

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _run(args: list[str], cwd: Path, extra_env: dict[str, str] | None = None) -> str:
    env = child_env(extra_env)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["DVC_NO_ANALYTICS"] = "1"
    result = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, check=False)
    assert result.returncode == 0, f"{' '.join(args)} failed:\n{result.stdout}\n{result.stderr}"
    return result.stdout + result.stderr


def _tiny_params(path: Path) -> None:
    params = yaml.safe_load(path.read_text())
    params["synth"]["duration_s"] = 6.0
    # the CPU check reruns everything: none of the short second-day flights (the classifier trains and
    # tests on the long ones; its short-flight patterns then name nothing), 2 min a run instead of 2 min 45 s
    params["synth"]["short_draws"] = 0
    params["cluster"]["filter"]["epochs"] = 5
    params["train"]["epochs"] = 2
    path.write_text(yaml.safe_dump(params, sort_keys=False))


def _lock_outs(repo: Path) -> dict[str, str]:
    lock = yaml.safe_load((repo / "dvc.lock").read_text())
    return {name: [o["md5"] for o in stage.get("outs", [])] for name, stage in lock["stages"].items()}


def _ran(output: str) -> set[str]:
    return {line.split("'")[1] for line in output.splitlines() if line.startswith("Running stage")}


@pytest.fixture(scope="module")
def first_clone(tmp_path_factory) -> Path:
    if shutil.which("git") is None:
        pytest.skip("git not installed")
    root = tmp_path_factory.mktemp("dvc")
    clone = root / "first"
    _run(["git", "clone", "-q", str(REPO), str(clone)], root)
    _run(["git", "config", "user.email", "ci@example.invalid"], clone)
    _run(["git", "config", "user.name", "ci"], clone)
    _tiny_params(clone / "params.yaml")
    _run(["git", "commit", "-qam", "tiny params for the test"], clone)
    out = _run(["dvc", "repro"], clone)
    assert {"synth", "extract", "cluster", "score"} <= _ran(out)
    assert "Data and pipelines are up to date" in _run(["dvc", "repro"], clone)
    _run(["dvc", "remote", "add", "-d", "local", str(root / "remote")], clone)
    _run(["dvc", "push", "--run-cache"], clone)
    _run(["git", "add", "-A"], clone)
    _run(["git", "commit", "-qm", "lock"], clone)
    return clone


def test_an_independent_run_on_a_cpu_without_its_simd_features_writes_the_same_bytes(first_clone, tmp_path):
    """Every stage, synth to score, rerun from scratch in another clone with numpy's SIMD above
    x86-64-v2 and glibc's AVX / FMA libm hidden (torch, MKL, oneDNN and OpenBLAS run their portable
    kernels in both runs: stages/kernels.py): a result that depends on the run (time, order, paths)
    or on the CPU's features differs here."""
    other = tmp_path / "other_cpu"
    _run(["git", "clone", "-q", str(first_clone), str(other)], tmp_path)
    _run(["dvc", "repro", "--force"], other, RESTRICTED_ISA)
    first, again = _lock_outs(first_clone), _lock_outs(other)
    assert first.keys() == again.keys()
    assert [stage for stage in first if first[stage] != again[stage]] == []
    assert (first_clone / "metrics" / "score.json").read_bytes() == (other / "metrics" / "score.json").read_bytes()


def test_second_clone_pulls_and_needs_no_work(first_clone, tmp_path):
    second = tmp_path / "second"
    _run(["git", "clone", "-q", str(first_clone), str(second)], tmp_path)
    _run(["dvc", "pull", "--run-cache"], second)
    status = _run(["dvc", "status"], second)
    assert "up to date" in status.lower(), status
    assert "Data and pipelines are up to date" in _run(["dvc", "repro"], second)
    assert (second / "data" / "shards" / "manifest.json").exists()
    _run(["mmaud-pipe", "verify", "data/shards"], second)
    # one variant's param changes: only that training, score and report rerun (a cluster param
    # reran cluster, cluster_live and every training: the same wiring, 140 s more of CI)
    params = yaml.safe_load((second / "params.yaml").read_text())
    params["train"]["variants"]["radar_only"]["learning_rate"] = 0.002
    (second / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    ran = _ran(_run(["dvc", "repro"], second))
    assert ran == {"train@radar_only", "score", "report"}, ran
