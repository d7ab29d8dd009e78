"""Where the demo's time goes: every dvc stage rerun alone, in pipeline order, wall and CPU.

Each stage runs as `dvc repro --force --single-item STAGE` in the given checkout, so it reads
what the stage before it wrote and nothing else runs beside it. CPU is the user + system time
of the stage's processes (getrusage of the children), so CPU / wall near 2 says a stage kept both
cores busy. Run on a quiet machine; the table names the CPU it ran on.

    python -m benchmarks.bench_stages --repo /path/to/clone --out benchmarks/out/stages.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path


def cpu_model() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def stage_names(repo: Path, env: dict[str, str]) -> list[str]:
    """The stages in dvc.yaml's order (written in pipeline order; `foreach` expanded by dvc)."""
    listing = subprocess.run(["dvc", "stage", "list", "--name-only"], cwd=repo, env=env,
                             capture_output=True, text=True, check=True)
    return [line.strip() for line in listing.stdout.splitlines() if line.strip()]


def time_stage(repo: Path, stage: str, env: dict[str, str]) -> dict[str, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(["dvc", "repro", "--force", "--single-item", stage], cwd=repo, env=env,
                   check=True, stdout=subprocess.DEVNULL)
    wall_s = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": round(wall_s, 1), "cpu_s": round(cpu_s, 1)}


def markdown(results: dict) -> str:
    lines = [f"{results['cpu']}, {results['cores']} cores", "",
             "| stage | wall (s) | CPU (s) | CPU / wall |", "|---|---:|---:|---:|"]
    for stage, row in results["stages"].items():
        ratio = row["cpu_s"] / row["wall_s"] if row["wall_s"] else float("nan")
        lines.append(f"| {stage} | {row['wall_s']:.1f} | {row['cpu_s']:.1f} | {ratio:.2f} |")
    lines.append(f"| **all** | **{results['total_wall_s']:.1f}** | **{results['total_cpu_s']:.1f}** | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repo", type=Path, default=Path.cwd(), help="a checkout with its venv on PATH")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out" / "stages.json")
    parser.add_argument("--stages", default="", help="comma-separated subset (default: every stage)")
    args = parser.parse_args(argv)
    repo = args.repo.resolve()
    # The checkout's own code, whichever editable install the venv points at.
    env = {**os.environ, "PYTHONPATH": str(repo), "DVC_NO_ANALYTICS": "1"}
    stages = [s for s in args.stages.split(",") if s] or stage_names(repo, env)
    results: dict = {"cpu": cpu_model(), "cores": os.cpu_count(), "repo": str(repo), "stages": {}}
    for stage in stages:
        results["stages"][stage] = time_stage(repo, stage, env)
        print(f"{stage}: {results['stages'][stage]}", file=sys.stderr, flush=True)
    results["total_wall_s"] = round(sum(r["wall_s"] for r in results["stages"].values()), 1)
    results["total_cpu_s"] = round(sum(r["cpu_s"] for r in results["stages"].values()), 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(markdown(results))


if __name__ == "__main__":
    main()
