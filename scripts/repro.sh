#!/usr/bin/env bash
# The main job on a fresh machine: set up whatever is missing, then `dvc repro` on the
# embedded synthetic MMAUD world. A second run installs nothing and reruns nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH" DVC_NO_ANALYTICS=1
dvc repro "$@"
