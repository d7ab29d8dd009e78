#!/usr/bin/env bash
# The models `dvc repro` trained, scored on a second, independent draw of the synthetic world:
# another seed gives the same flight plan with new trajectories, scenes, birds and noise, so
# every flight is new to them. Trajectories on its test split as `score` does; the drone-type
# classifier on all 29 flights (`--classifier-flights '*'`), a test set three times the size of
# the demo's own; the estimators' settings as `tune` chose them on the demo's own training flights. Writes metrics/replica-seed<SEED>/score.{json,md}; bags and shards go to WORK_DIR.
# Usage: bash scripts/replicate.sh [SEED (default 1)] [WORK_DIR (default data/replica-seed<SEED>)]
set -euo pipefail
cd "$(dirname "$0")/.."
seed="${1:-1}"
work="${2:-data/replica-seed$seed}"
if [ ! -d data/models ] || [ ! -d data/shards/filter ]; then
  echo "scripts/replicate.sh: data/models or data/shards/filter is missing; run 'bash scripts/repro.sh' first" >&2
  exit 2
fi
export PATH="$PWD/.venv/bin:$PATH"
if [ "$seed" = "$(python -c 'import yaml; print(yaml.safe_load(open("params.yaml"))["synth"]["seed"])' 2>/dev/null)" ]; then
  echo "scripts/replicate.sh: seed $seed is the demo's own (params synth.seed); pick another" >&2
  exit 2
fi
metrics="metrics/replica-seed$seed"
mkdir -p "$work" "$metrics"
mmaud-pipe synth "$work/raw" --seed "$seed" --quiet
mmaud-pipe extract "$work/raw" "$work/extracted" --quiet
mmaud-pipe cluster "$work/extracted" "$work/shards" --filter data/shards/filter --quiet
mmaud-pipe score "$work/shards" data/models "$work/score" --classifier-flights '*' \
  --world-truth "$work/raw/world_truth" --tuned data/tuned/score.json \
  --metrics "$metrics/score.json" --report "$metrics/score.md" --plots-dir "$work/plots" > /dev/null
sed -n '/^## Drone-type classification/,/^Flights/p' "$metrics/score.md"
