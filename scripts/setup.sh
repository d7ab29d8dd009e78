#!/usr/bin/env bash
# Sets up whatever is missing, and nothing else (a second run says so and returns at once):
#   .venv with the project (editable), torch==2.13.0 (CPU), DVC and the dev tools;
#   Debian's genuine ROS1 rosbag for the system python (interop tests, benchmark peer) and Chromium.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null || PYTHON=python3

# Debian packages: the genuine ROS1 rosbag (interop tests, benchmark peer) and Chromium (the
# HTML report's browser test)
debs=()
/usr/bin/python3 -c 'import rosbag, sensor_msgs.point_cloud2' 2>/dev/null \
  || debs+=(python3-rosbag python3-sensor-msgs python3-geometry-msgs python3-numpy)
command -v chromium >/dev/null || debs+=(chromium)
if [ ${#debs[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${debs[@]}" >/dev/null
  else
    echo "setup: not root, skipping Debian's ${debs[*]} (the tests that need them will be skipped)" >&2
  fi
fi

# The venv is current when it was built from this exact pyproject.toml and this script.
stamp="$VENV/.mmaud-pipe-setup"
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ -x "$VENV/bin/python" ] && [ "$(cat "$stamp" 2>/dev/null)" = "$want" ] \
    && "$VENV/bin/python" -c 'import pipeline, stages, torch, dvc' 2>/dev/null; then
  echo "setup: $VENV is up to date, nothing to install"
  exit 0
fi
"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
"$VENV/bin/python" -m pip install -q -e ".[dev]"
echo "$want" > "$stamp"
echo "setup: ready ($VENV)"
