#!/usr/bin/env bash
# The tests on a fresh machine: set up whatever is missing, then lint, type-check and test
# (CPU only; the whole suite takes a few minutes on 2 cores). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export PATH="$PWD/.venv/bin:$PATH" DVC_NO_ANALYTICS=1
ruff check pipeline stages tests benchmarks
mypy
# two workers, a test file each at a time (a module's fixtures are built once): `-n 0` runs serially
pytest -n 2 --dist loadfile "$@"
